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
from ._scene import Camera as Camera
from ._scene import Lights as Lights
from ._scene import Materials as Materials
from ._scene import Planes as Planes
from ._scene import RenderOptions as RenderOptions
from ._scene import Scene as Scene
from ._scene import Spheres as Spheres
from ._shading import shade as shade

__version__ = "0.1.0"
