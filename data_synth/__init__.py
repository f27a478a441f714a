"""data_synth: synthetic datasets of random sphere scenes rendered with diffphong.

A :class:`SynthConfig` (read from TOML with :func:`load_config`) holds the priors of the
scenes and the sensor model; :func:`sample_scenes` draws scenes from it with a seed,
:func:`render_batch` renders many scenes of one structure, stacked on the host in chunks
of ``chunk`` scenes, each chunk rendered by one compiled vmapped program of a fixed
:func:`~data_synth._batch.lanes` scenes per call (8 on CPU, 64 on an accelerator),
:func:`apply_noise` applies the :class:`SensorModel`, :func:`generate_dataset` writes a
resumable, checksummed dataset directory and :class:`Dataset` reads one back.
"""

from ._batch import auto_chunk as auto_chunk
from ._batch import index_scene as index_scene
from ._batch import render_batch as render_batch
from ._batch import render_stacked as render_stacked
from ._batch import stack_scenes as stack_scenes
from ._config import CameraConfig as CameraConfig
from ._config import ImageConfig as ImageConfig
from ._config import LightPrior as LightPrior
from ._config import MaterialPrior as MaterialPrior
from ._config import PlaneConfig as PlaneConfig
from ._config import SpheresConfig as SpheresConfig
from ._config import SynthConfig as SynthConfig
from ._config import load_config as load_config
from ._config import loads_config as loads_config
from ._dataset import GenerateResult as GenerateResult
from ._dataset import generate_dataset as generate_dataset
from ._errors import ConfigError as ConfigError
from ._errors import DatasetError as DatasetError
from ._errors import DatasetExistsError as DatasetExistsError
from ._loader import Batch as Batch
from ._loader import Dataset as Dataset
from ._loader import Sample as Sample
from ._noise import SensorModel as SensorModel
from ._noise import apply_noise as apply_noise
from ._sampler import sample_keys as sample_keys
from ._sampler import sample_scene as sample_scene
from ._sampler import sample_scenes as sample_scenes
