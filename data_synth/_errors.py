"""The error types of ``data_synth``, and how their messages show values and limits."""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np

from diffphong._scene import shown
from diffphong._scene_io import joined

#: The largest magnitude of any number in a configuration: datasets render in float32,
#: where squared distances between points beyond this overflow (the scene-file format's
#: limit on positions and radii, so that every sampled scene file loads).
LARGEST = math.sqrt(float(np.finfo(np.float32).max)) / 4


def show(v: Any) -> str:
    """``v`` as TOML writes it (``true``, ``"text"``, ``[1, 2]``), shortened to 120
    characters (a 4000-digit integer is a value, not a message)."""
    s = _show(v)
    return s if len(s) <= 120 else s[:117] + "..."


def _show(v: Any, depth: int = 0) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list | tuple):
        return joined("[", (_show(x, depth + 1) for x in v), "]", depth, 120)
    if isinstance(v, dict):
        return joined("{", (f"{k} = {_show(x, depth + 1)}" for k, x in v.items()), "}", depth,
                      120)
    if isinstance(v, float) and v.is_integer() and abs(v) < 1e15:
        return str(int(v))
    return repr(v)


def integer_at_least(name: str, v: Any, least: int) -> int:
    """``v`` as an int if it is an integer (numpy's too, not a bool) >= ``least``, else a
    ``ValueError`` naming ``name`` and the value."""
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < least:
        raise ValueError(f"{name} = {shown(v)}: must be an integer >= {least}")
    return int(v)


class ConfigError(ValueError):
    """A bad synthesis configuration: the message names the key and the value.

    Also raised when a valid-looking configuration cannot be sampled (spheres that do not
    fit in the floor region).
    """


class DatasetError(ValueError):
    """A dataset directory that cannot be written or read as asked.

    The message names the directory and, for failed verification, every missing or
    mismatched file.
    """


class DatasetExistsError(DatasetError, FileExistsError):
    """The output directory already holds a (complete or different) dataset (use
    ``force``), or files that are not a dataset's: without ``force`` any, with it those
    the dataset would replace (then choose another directory)."""
