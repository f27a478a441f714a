"""diffphong: a differentiable Phong renderer of analytic spheres and planes in JAX."""

from ._camera import camera_frame as camera_frame
from ._camera import generate_rays as generate_rays
from ._geometry import Hit as Hit
from ._geometry import intersect as intersect
from ._render import RenderOutput as RenderOutput
from ._render import radiance as radiance
from ._render import render as render
from ._render import render_aux as render_aux
from ._render import render_nojit as render_nojit
from ._render import render_planes as render_planes
from ._scene import Camera as Camera
from ._scene import Lights as Lights
from ._scene import Materials as Materials
from ._scene import Planes as Planes
from ._scene import RenderOptions as RenderOptions
from ._scene import Scene as Scene
from ._scene import Spheres as Spheres
from ._shading import shade as shade

__version__ = "0.1.1"

from ._colour import srgb_decode as srgb_decode  # noqa: E402
from ._colour import srgb_decode_jax as srgb_decode_jax  # noqa: E402
from ._colour import srgb_encode as srgb_encode  # noqa: E402
from ._colour import srgb_encode_jax as srgb_encode_jax  # noqa: E402
from ._image_io import ImageIOError as ImageIOError  # noqa: E402
from ._image_io import load_image as load_image  # noqa: E402
from ._image_io import load_metadata as load_metadata  # noqa: E402
from ._image_io import save_image as save_image  # noqa: E402
from ._scene_io import SceneError as SceneError  # noqa: E402
from ._scene_io import dumps_scene as dumps_scene  # noqa: E402
from ._scene_io import load_scene as load_scene  # noqa: E402
from ._scene_io import loads_scene as loads_scene  # noqa: E402
from ._scene_io import save_scene as save_scene  # noqa: E402
from ._scene_io import scene_from_dict as scene_from_dict  # noqa: E402
from ._scene_io import scene_to_dict as scene_to_dict  # noqa: E402
