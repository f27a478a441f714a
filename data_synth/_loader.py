"""Reading a synthetic dataset back: checksum verification, samples, stacked batches."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffphong._image_io import load_image
from diffphong._scene import Scene, shown
from diffphong._scene_io import load_scene

from ._batch import stack_scenes
from ._config import SynthConfig, config_digest
from ._dataset import (
    FORMAT,
    FORMAT_VERSION,
    HEADER,
    MANIFEST,
    PROGRESS_DIR,
    ROLES,
    bad_files,
    sample_files,
)
from ._errors import ConfigError, DatasetError
from ._noise import SensorModel


def _read_json(path: Path, what: str):
    """The JSON document in ``path``; a :class:`DatasetError` naming it and ``what`` it is
    when it cannot be read (nested too deeply had escaped as a RecursionError)."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: unreadable {what}: {exc}") from None
    except RecursionError:
        raise DatasetError(f"{path}: unreadable {what}: JSON nested too deeply to read"
                           ) from None


class Sample(NamedTuple):
    """One sample: ``observed`` and ``clean`` linear float32 ``(H, W, 3)``, its ``scene``."""

    observed: np.ndarray
    clean: np.ndarray
    scene: Scene


class Batch(NamedTuple):
    """Stacked samples: images ``(n, H, W, 3)`` and one scene with a leading ``n`` axis."""

    observed: jax.Array
    clean: jax.Array
    scene: Scene


class Dataset:
    """A dataset written by :func:`~data_synth.generate_dataset`.

    ``Dataset(path)`` reads ``manifest.json`` and (unless ``verify=False``) checks the
    SHA-256 of every file it lists, raising :class:`DatasetError` that names every missing
    and every mismatched file. Iterating gives :class:`Sample` triples
    ``(observed, clean, scene)`` in index order; ``ds[i]`` gives one; :meth:`load_batch`
    stacks them for batch fitting. ``config``, ``seed`` and ``manifest`` describe how the
    dataset was made; :meth:`noise` returns a sample's noise record.
    """

    def __init__(self, path: str | os.PathLike, *, verify: bool = True):
        self.path = Path(path)
        manifest_path = self.path / MANIFEST
        if not self.path.is_dir():
            raise DatasetError(f"{self.path}: " + ("not a directory (a dataset is a directory "
                                                   "holding manifest.json)" if
                                                   self.path.exists() else
                                                   "no such dataset directory"))
        if not manifest_path.is_file():
            if (self.path / PROGRESS_DIR / HEADER).is_file():
                raise DatasetError(
                    f"{self.path}: incomplete dataset (no {MANIFEST}; its generation was "
                    "interrupted); run the same `diffphong synth` command again to resume it"
                )
            raise DatasetError(f"{self.path}: no {MANIFEST}; not a diffphong synthetic dataset")
        manifest = _read_json(manifest_path, "manifest")
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            raise DatasetError(f"{manifest_path}: not a {FORMAT} manifest")
        if manifest.get("format_version") != FORMAT_VERSION:  # (any version had been read)
            raise DatasetError(f"{manifest_path}: format_version = "
                               f"{manifest.get('format_version')!r}: this diffphong reads "
                               f"version {FORMAT_VERSION} datasets")
        try:
            self.config = SynthConfig.from_dict(manifest["config"])
            self._samples = list(manifest["samples"])
            self._files = dict(manifest["files"])
            self.seed = int(manifest["seed"])
            for e in self._samples:
                missing = [r for r in ROLES if r not in e]
                if missing:
                    raise ValueError(f"sample {e.get('index', '?')} has no "
                                     f"{', '.join(missing)}")
            # the manifest agrees with itself: its configuration with config_sha256 (of
            # the configuration as written, so later defaults do not matter), its sample
            # table with n and the names the generator gives (sample 1 naming sample 2's
            # observed image had loaded, and paired it with sample 1's scene: a review)
            if config_digest(manifest["config"]) != manifest["config_sha256"]:
                raise ValueError("its config does not match its config_sha256")
            n = manifest["n"]
            if n != len(self._samples):
                raise ValueError(f"n = {n!r} but {len(self._samples)} samples are listed")
            for i, e in enumerate(self._samples):
                expected = {"index": i, **sample_files(i, n, self.config)}
                if e != expected:
                    shown_e = {k: e.get(k) for k in expected} if isinstance(e, dict) else e
                    raise ValueError(f"sample {i} is listed as {shown_e}, not {expected}")
            # file names, never paths: nothing outside the directory is read
            names = list(self._files) + [e[r] for e in self._samples for r in ROLES]
            stray = [n for n in names if not isinstance(n, str) or Path(n).name != n
                     or n in ("", ".", "..")]
            if stray:
                raise ValueError(f"{stray[0]!r} is not a file name in the dataset directory")
            # every sample file has a checksum (one left out of "files" had been read
            # unverified, a review)
            unlisted = [e[r] for e in self._samples for r in ROLES if e[r] not in self._files]
            if unlisted:
                raise ValueError(f"{unlisted[0]!r} has no checksum in its \"files\"")
        except KeyError as exc:
            raise DatasetError(f"{manifest_path}: malformed manifest: no {exc.args[0]!r}"
                               ) from None
        except (TypeError, ValueError, AttributeError, ConfigError) as exc:
            raise DatasetError(f"{manifest_path}: malformed manifest: {exc}") from None
        self.manifest = manifest
        if verify:
            self.verify()

    def verify(self) -> None:
        """Check every file of the manifest; raise :class:`DatasetError` naming the bad ones."""
        missing, mismatched = bad_files(self.path, self._files)
        if missing or mismatched:
            parts = []
            if missing:
                parts.append(f"missing: {', '.join(missing)}")
            if mismatched:
                parts.append(f"checksum mismatch: {', '.join(mismatched)}")
            raise DatasetError(
                f"{self.path}: {len(missing) + len(mismatched)} of {len(self._files)} files "
                f"failed verification; {'; '.join(parts)} (diffphong synth with the "
                f"dataset's config, seed and n and --force generates it again)"
            )

    def __len__(self) -> int:
        return len(self._samples)

    def _entry(self, i: int) -> dict:
        if isinstance(i, bool) or not isinstance(i, int | np.integer):
            raise TypeError(f"a sample index must be an integer, not {shown(i)} (for several "
                            f"samples: load_batch(indices) or a loop)")
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} out of range for a dataset of {len(self)}")
        return self._samples[i]

    def files(self, i: int) -> dict[str, Path]:
        """Paths of sample ``i``'s files: ``{"clean", "observed", "scene", "noise"}``."""
        e = self._entry(i)
        return {role: self.path / e[role] for role in ROLES}

    def __getitem__(self, i: int) -> Sample:
        f = self.files(i)
        return Sample(load_image(f["observed"]), load_image(f["clean"]), load_scene(f["scene"]))

    def __iter__(self) -> Iterator[Sample]:
        for i in range(len(self)):
            yield self[i]

    def noise(self, i: int) -> dict:
        """The noise record of sample ``i`` (sensor parameters, steps applied, PRNG keys)."""
        return _read_json(self.files(i)["noise"], "noise record")

    def sensor(self, i: int) -> SensorModel:
        """The :class:`SensorModel` that made sample ``i``'s observed image. To fit the
        sample: ``target, _ = sensor.fit_inputs(observed)``, then
        ``fitting.fit(target, scene, free, variance=sensor.target_variance)``
        (:meth:`SensorModel.weights`, plug-in weights from the observed values, bias the
        fit low)."""
        return SensorModel.from_record(self.noise(i))

    def load_batch(self, indices: Sequence[int] | slice | None = None) -> Batch:
        """Samples ``indices`` (default: all; a slice selects from ``range(n)``) stacked:
        images ``(n, H, W, 3)`` float32 and one scene whose leaves have a leading ``n`` axis
        (for ``eqx.filter_vmap``, and as the initial scenes of ``fitting.fit_batch``)."""
        if isinstance(indices, slice):  # (had been "'slice' object is not iterable")
            indices = range(len(self))[indices]
        indices = range(len(self)) if indices is None else list(indices)
        samples = [self[i] for i in indices]
        if not samples:
            raise ValueError("load_batch: no samples selected")
        observed = jnp.asarray(np.stack([s.observed for s in samples]))
        clean = jnp.asarray(np.stack([s.clean for s in samples]))
        return Batch(observed, clean, stack_scenes([s.scene for s in samples]))

    def __repr__(self) -> str:
        return f"Dataset({str(self.path)!r}, n={len(self)}, seed={self.seed})"
