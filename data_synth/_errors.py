"""The two error types of ``data_synth``."""

from __future__ import annotations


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
    """The output directory already holds a (complete or different) dataset; use ``force``."""
