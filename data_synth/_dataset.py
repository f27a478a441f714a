"""Writing a synthetic dataset to disk, resumably and reproducibly.

Layout of a dataset directory ``DIR`` with ``n`` samples (indices zero-padded to at least
5 digits)::

    DIR/manifest.json          written last: format, generator version, configuration,
                               seed, n, the sample table and the SHA-256 of every file
    DIR/config.toml            the full configuration (every default written out)
    DIR/00000_clean.exr        the render, linear float32
    DIR/00000_observed.png     after the sensor model: sRGB PNG (8/16 bit), or
                               00000_observed.exr (linear float32) when noise.bits = 0
    DIR/00000_scene.toml       the sampled scene, loadable with diffphong.load_scene
    DIR/00000_noise.json       the sensor parameters and steps applied, the PRNG keys
    ...

While the dataset is being written, ``DIR/progress/`` holds ``header.json`` (generator
version, configuration, seed, n) and one checksum record ``<index>.json`` per finished
sample; it is removed once ``manifest.json`` is in place. Every file is written atomically
(a temporary file in the same directory, then ``os.replace``).

A run that stops part-way (Ctrl-C, a kill, a crash) resumes when started again with the
same configuration, seed and n: samples whose record exists and whose files match the
recorded checksums are kept, the others are written again. Rendering is deterministic and
every chunk of samples is rendered whole, so a resumed dataset is bit-identical to one
written in a single run (on the same platform and library versions). A complete dataset,
or a partial one of another configuration, is never overwritten without ``force``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import numbers
import os
import re
import secrets
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
import OpenImageIO as oiio
from tqdm.auto import tqdm

import diffphong
from diffphong._files import new_directories, remove_empty, write_atomic
from diffphong._image_io import path_problem, printable_path, save_image
from diffphong._scene_io import dumps_scene

from ._batch import render_stacked, stack_host
from ._config import SynthConfig
from ._errors import ConfigError, DatasetError, DatasetExistsError, integer_at_least, show
from ._noise import apply_noise
from ._sampler import _check_seed, sample_host_scene, sample_keys

FORMAT = "diffphong-synth-dataset"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
CONFIG_FILE = "config.toml"
PROGRESS_DIR = "progress"
HEADER = "header.json"
ROLES = ("clean", "observed", "scene", "noise")

#: At most this many samples: sample ``i`` is drawn from ``fold_in(key(seed), i)`` with a
#: 32-bit index.
MAX_SAMPLES = 2**32

#: A sample file: its index, role and the extension that role is written with (clean:
#: EXR; observed: PNG or EXR; scene: TOML; noise: JSON). Other extensions are not the
#: dataset's (``00000_observed.jpg``, ``00001_scene.bak`` had been removed by --force).
_SAMPLE_FILE = re.compile(
    r"^(\d+)_(?:clean\.exr|observed\.(?:png|exr)|scene\.toml|noise\.json)$")

#: The temporary files of the dataset's atomic writes, and only those: ``.NAME.<hex>.tmp``
#: (``write_atomic``), ``.STEM.<hex>.tmp.exr`` (:func:`write_exr`) and
#: ``.STEM.tmp-<hex>.png`` (``save_image``), NAME a dataset file's name or STEM its stem.
#: Any hidden name holding ".tmp" had been taken for one, so that a user's ``.env.tmpl``
#: was deleted, and ignored when a directory was checked for other files (a review).
_TEMP_FILE = re.compile(
    r"^\.(?:\d+_(?:clean|observed|scene|noise)(?:\.[a-z]+)?|manifest\.json|config\.toml"
    r"|header\.json|\d+\.json)\.(?:.*\.)?tmp(?:-[0-9a-f]+)?(?:\.[a-z]+)?$")


def is_temp_file(name: str) -> bool:
    """Whether ``name`` is a temporary file of the dataset's atomic writes
    (``.NAME.XXXX.tmp``...; :data:`_TEMP_FILE`)."""
    return _TEMP_FILE.match(name) is not None


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def atomic_write(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically, replacing it (the dataset's own files: the
    refusal to overwrite a dataset is made once for the directory)."""
    write_atomic(path, data, overwrite=True)


def write_exr(path: str | os.PathLike, image, metadata: dict[str, str]) -> None:
    """Write a linear float32 EXR atomically and reproducibly.

    Like ``diffphong._image_io.save_image`` (same colour-space tag, ``diffphong:<key>``
    metadata), except that the header gets no ``DateTime``: OpenImageIO stamps EXR files
    with the current time unless told otherwise, and ``save_image`` offers no way to,
    which would make identical renders give files with different checksums.
    """
    path = Path(path)
    pixels = np.ascontiguousarray(image, dtype=np.float32)
    if pixels.ndim != 3 or pixels.shape[2] != 3 or not np.isfinite(pixels).all():
        raise DatasetError(f"{path}: expected a finite (H, W, 3) image, got {pixels.shape}")
    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], 3, "float")
    spec.attribute("oiio:ColorSpace", "lin_rec709_scene")
    spec.attribute("DateTime", "")  # present but empty: OpenImageIO writes no time stamp
    for key, value in metadata.items():
        spec.attribute(f"diffphong:{key}", value)
    tmp = path.parent / f".{path.stem}.{secrets.token_hex(4)}.tmp.exr"
    try:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None or not out.open(str(tmp), spec):
            raise DatasetError(f"{path}: cannot write: {oiio.geterror()}")
        ok = out.write_image(pixels)
        closed = out.close()
        if not (ok and closed):
            raise DatasetError(f"{path}: writing failed: {out.geterror() or oiio.geterror()}")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _json_bytes(obj) -> bytes:
    return (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode()


def index_digits(n: int) -> int:
    """Digits of the zero-padded sample index: at least 5."""
    return max(5, len(str(max(n - 1, 0))))


def sample_files(i: int, n: int, config: SynthConfig) -> dict[str, str]:
    """File names of sample ``i``: ``{"clean", "observed", "scene", "noise"}``."""
    p = f"{i:0{index_digits(n)}d}"
    return {
        "clean": f"{p}_clean.exr",
        "observed": f"{p}_observed{config.noise.observed_extension}",
        "scene": f"{p}_scene.toml",
        "noise": f"{p}_noise.json",
    }


def _header(config: SynthConfig, seed: int, n: int) -> dict:
    """The dataset's identity: a resumed run must match it. The JAX version and platform
    are part of it, since samples are bit-identical only on one platform and version (a
    run resumed under another jaxlib had mixed the two versions' bits, and its manifest
    named the last only: a review)."""
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "generator": "diffphong",
        "generator_version": diffphong.__version__,
        "jax_version": jax.__version__,
        "platform": jax.default_backend(),
        "config": config.to_dict(),
        "config_sha256": config.sha256,
        "seed": seed,
        "n": n,
    }


@dataclasses.dataclass(frozen=True)
class GenerateResult:
    """What :func:`generate_dataset` did: ``written`` new samples, ``skipped`` resumed ones."""

    path: Path
    n: int
    written: int
    skipped: int
    seconds: float

    @property
    def images_per_second(self) -> float:
        return self.written / self.seconds if self.seconds > 0 else float("inf")

    def summary(self) -> str:
        resumed = f", {self.skipped} kept from an earlier run" if self.skipped else ""
        return (
            f"synth: {self.n} samples in {self.path} ({self.written} written{resumed}) "
            f"in {self.seconds:.1f} s, {self.images_per_second:.1f} images/s"
        )


def _is_sample_file(name: str, n: int) -> bool:
    """Whether ``name`` is a sample file of a dataset of ``n`` samples (its index digits)."""
    m = _SAMPLE_FILE.match(name)
    return m is not None and len(m.group(1)) == index_digits(n) and int(m.group(1)) < n


def _clear(out: Path, n: int) -> None:
    """Remove the files of the dataset of ``n`` samples in ``out``, and nothing else: its
    manifest, configuration, sample files and progress records (the progress directory
    itself once nothing else is in it)."""
    for entry in out.iterdir():
        name = entry.name
        if name == PROGRESS_DIR and entry.is_dir():
            _remove_progress(out)
        elif entry.is_file() and (
            name in (MANIFEST, CONFIG_FILE) or _is_sample_file(name, n) or is_temp_file(name)
        ):
            entry.unlink()


def _remove_progress(out: Path) -> None:
    """Remove the progress records (and the directory, once nothing else is in it)."""
    d = out / PROGRESS_DIR
    if not d.is_dir():
        return
    for rec in d.iterdir():
        if rec.is_file() and (rec.name == HEADER or is_temp_file(rec.name)
                              or re.fullmatch(r"\d+\.json", rec.name)):
            rec.unlink()
    if not any(d.iterdir()):
        d.rmdir()


def _collisions(entries) -> list[str]:
    """The names among ``entries`` that a dataset would write or remove (a manifest, a
    configuration, a progress directory, sample files)."""
    return sorted(e.name + ("/" if e.is_dir() else "") for e in entries
                  if e.name in (MANIFEST, CONFIG_FILE, PROGRESS_DIR)
                  or _SAMPLE_FILE.match(e.name))


def _remove_temp_files(out: Path) -> None:
    for d in (out, out / PROGRESS_DIR):
        if d.is_dir():
            for entry in d.iterdir():
                if entry.is_file() and is_temp_file(entry.name):
                    entry.unlink(missing_ok=True)


def _read_json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return None


def _prepare(out: Path, header: dict, force: bool) -> bool:
    """Make ``out`` ready; returns whether an earlier run of the same dataset is resumed.
    ``force`` replaces a diffphong dataset (complete or partial) in ``out``; files that
    are not one's stay, and if a dataset would write over them nothing is done."""
    hint = "pass --force (force=True) to overwrite it, or choose another directory"
    if out.exists() and not out.is_dir():
        raise DatasetExistsError(f"{out}: exists and is not a directory; choose a directory")
    out.mkdir(parents=True, exist_ok=True)
    entries = [e for e in out.iterdir() if not is_temp_file(e.name)]
    header_path = out / PROGRESS_DIR / HEADER
    manifest = _read_json(out / MANIFEST) if (out / MANIFEST).exists() else None
    old = _read_json(header_path) if header_path.exists() else None
    ours = next((d for d in (manifest, old) if isinstance(d, dict)
                 and d.get("format") == FORMAT and isinstance(d.get("n"), int)), None)
    resume = False
    if ours is None:
        if (out / MANIFEST).exists() or header_path.exists():
            what = (f"holds a {MANIFEST} that is not a diffphong dataset's"
                    if (out / MANIFEST).exists() else "holds an unreadable progress record")
        elif entries:
            what = "directory is not empty and holds no diffphong dataset"
        else:
            what = None
        clash = _collisions(entries)
        if what and (not force or clash):
            # --force replaces a diffphong dataset only: never files that are not one's
            shown = ", ".join(clash[:5]) + (", ..." if len(clash) > 5 else "")
            # (a dataset whose manifest was removed had been called "not a diffphong
            # dataset's" too: nothing there says whose files they are)
            whose = ("they are not a diffphong dataset's" if what.startswith(f"holds a {MANIFEST}")
                     else f"nothing there says they are a dataset's (if its {MANIFEST} was "
                          f"removed, delete its files yourself)")
            raise DatasetExistsError(
                f"{out}: {what}; "
                + (f"{shown} would be replaced, and {whose}: "
                   f"choose an empty or new directory" if clash
                   else "pass --force (force=True) to write the dataset beside its files "
                        "(they stay), or choose another directory"
                   if what.startswith("directory is not empty") else hint))
    elif manifest is ours:
        if not force:
            same = all(manifest.get(k) == header.get(k) for k in ("config", "seed", "n"))
            damage = _damage(out, manifest) if same else ""
            if damage:  # (had read "already holds a complete dataset" alone: a review)
                raise DatasetExistsError(
                    f"{out}: holds a complete dataset whose files are damaged ({damage}); "
                    f"pass --force (force=True) to generate it again (its config, seed and "
                    f"n give the same files), or choose another directory")
            raise DatasetExistsError(f"{out}: already holds a complete dataset; {hint}")
        _clear(out, ours["n"])
    elif old == header and not force:
        resume = True
    elif not force:
        keys = ("generator_version", "jax_version", "platform", "config", "seed", "n")
        diff = [k for k in keys if old.get(k) != header.get(k)] or ["format"]
        raise DatasetExistsError(
            f"{out}: holds a partial dataset with a different {', '.join(diff)} (not "
            f"resumable); {hint}")
    else:
        _clear(out, ours["n"])
    _remove_temp_files(out)
    if not resume:
        (out / PROGRESS_DIR).mkdir(exist_ok=True)
        atomic_write(header_path, _json_bytes(header))
    return resume


def bad_files(root: Path, files: dict) -> tuple[list[str], list[str]]:
    """``(missing, changed)``: the names of ``files`` (``{name: sha256}``) under ``root``
    that are not there, and those whose checksum differs."""
    missing, changed = [], []
    for name, digest in files.items():
        path = root / str(name)
        if not path.is_file():
            missing.append(str(name))
        elif sha256_file(path) != digest:
            changed.append(str(name))
    return missing, changed


def _damage(out: Path, manifest: dict) -> str:
    """What of a complete dataset's files is missing or changed ("" if nothing): a few
    names of each."""
    files = manifest.get("files")
    if not isinstance(files, dict):
        return ""
    missing, changed = bad_files(out, files)

    def few(names):
        return ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")

    parts = ([f"missing: {few(missing)}"] if missing else []) + (
        [f"changed: {few(changed)}"] if changed else [])
    return "; ".join(parts)


def _finished(out: Path, i: int, n: int) -> dict[str, str] | None:
    """The checksum record of sample ``i`` if all its files are present and intact."""
    record = _read_json(out / PROGRESS_DIR / f"{i:0{index_digits(n)}d}.json")
    if not isinstance(record, dict) or not isinstance(record.get("files"), dict):
        return None
    files = record["files"]
    for name, digest in files.items():
        path = out / name
        if not path.is_file() or sha256_file(path) != digest:
            return None
    return files


def generate_dataset(
    out: str | os.PathLike,
    config: SynthConfig | None = None,
    n: int = 100,
    seed: int = 0,
    *,
    force: bool = False,
    chunk: int = 64,
    progress: bool = True,
    on_sample: Callable[[int], None] | None = None,
) -> GenerateResult:
    """Write (or finish writing) the dataset of ``n`` samples of ``config`` with ``seed``.

    Args:
        out: The dataset directory (created if needed).
        config: The :class:`SynthConfig` (default ``SynthConfig()``).
        n: Number of samples, in ``[1, MAX_SAMPLES]`` (``2**32``: the index is 32-bit).
        seed: Dataset seed in ``[0, 2**32)``; sample ``i`` depends only on ``seed`` and ``i``.
        force: Overwrite an existing complete dataset or one of another configuration
            (only the dataset's own files are removed: its manifest, configuration,
            progress records and sample files of its index width below its ``n``). A
            directory that holds no diffphong dataset but files a dataset would write
            (``manifest.json``, ``config.toml``, ``progress/``, ``NNN_scene.toml``...) is
            refused even with ``force``; other files stay beside the new dataset.
        chunk: Scenes sampled, stacked and rendered together (``lanes()`` per compiled
            call, :func:`~data_synth.render_stacked`). Chunks start at multiples of
            ``min(chunk, n)`` and are always rendered whole, also when resuming. The bytes
            of a sample depend on neither (:func:`~data_synth.render_stacked`).
        progress: Show a tqdm progress bar.
        on_sample: Called with the index of each sample once its files and checksum record
            are on disk (for progress reporting, or to interrupt a run in tests).

    Raises:
        DatasetExistsError: ``out`` holds a complete or different dataset (or other files)
            and ``force`` is false; or, even with ``force``, files that are not a
            dataset's and that the dataset would replace.
        ConfigError: Bad ``seed``, or spheres that cannot be placed.
        DatasetError: ``out`` is not valid UTF-8 (OpenImageIO cannot open its files).
        ValueError: ``n`` outside ``[1, 2**32]`` or ``chunk`` < 1.
        TypeError: ``config`` is not a :class:`SynthConfig` (a path, say).
    """
    config = SynthConfig() if config is None else config
    if not isinstance(config, SynthConfig):
        hint = (" (data_synth.load_config reads a configuration file)"
                if isinstance(config, str | os.PathLike) else "")
        raise TypeError(f"config must be a SynthConfig, got {type(config).__name__}{hint}")
    # (numpy integers are integers: np.int64(2) had been "n = 2: must be an integer")
    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or not 1 <= n <= MAX_SAMPLES:
        raise ValueError(f"n = {n!r}: must be an integer in [1, 2**32] (sample indices are "
                         f"32-bit)")
    n, chunk = int(n), integer_at_least("chunk", chunk, 1)
    seed = _check_seed(seed)
    out = Path(out)
    size = min(chunk, n)
    header = _header(config, seed, n)
    start = time.perf_counter()
    # The first scene drawn before the directory is touched: a configuration that cannot
    # be sampled (spheres that cannot be placed) is refused before --force clears an
    # earlier dataset (it had been removed, then the run refused; a review).
    sample_host_scene(config, sample_keys(seed, range(1))[0, 0])
    problem = path_problem(out)  # (OpenImageIO takes UTF-8 names only: a bare TypeError)
    if problem:
        raise DatasetError(f"{printable_path(out)}: {problem}")
    created = new_directories(out)
    resume = _prepare(out, header, force)
    atomic_write(out / CONFIG_FILE, config.dumps().encode())
    try:
        return _generate(out, config, n, seed, header, resume, size, start, progress,
                         on_sample)
    except ConfigError:
        # A configuration refused while its scenes are drawn (an eye always below the
        # floor, spheres that cannot be placed) before any sample was written: nothing of
        # the run is left. Its config and progress record had stayed, and the corrected
        # command was refused as another dataset's (a review).
        if not resume and not any(_is_sample_file(e.name, n) for e in out.iterdir()):
            _clear(out, n)
            remove_empty(created)  # (only those this run made, still empty)
        raise


def _generate(out, config, n, seed, header, resume, size, start, progress, on_sample):
    """:func:`generate_dataset`'s drawing, rendering and writing, once ``out`` is ready."""
    records: dict[int, dict[str, str]] = {}
    if resume:
        for i in range(n):
            files = _finished(out, i, n)
            if files is not None:
                records[i] = files
    skipped = len(records)

    bits = config.noise.bits or None
    meta_base = {"generator": f"diffphong {diffphong.__version__}", "seed": str(seed)}
    with tqdm(total=n, initial=skipped, unit="img", desc="synth", disable=not progress) as bar:
        for c0 in range(0, n, size):
            c1 = min(c0 + size, n)
            if all(i in records for i in range(c0, c1)):
                continue
            keys = sample_keys(seed, range(c0, c1))  # per chunk: n may be large
            scenes = [sample_host_scene(config, keys[i - c0, 0]) for i in range(c0, c1)]
            stacked = stack_host(scenes)
            images = np.asarray(render_stacked(stacked))
            for j, i in enumerate(range(c0, c1)):
                if i in records:
                    continue
                records[i] = _write_sample(
                    out, i, n, seed, config, scenes[j], images[j], keys[j], bits, meta_base
                )
                bar.update(1)
                if on_sample is not None:
                    on_sample(i)

    files = {CONFIG_FILE: sha256_file(out / CONFIG_FILE)}
    samples = []
    for i in range(n):
        files.update(records[i])
        samples.append({"index": i, **sample_files(i, n, config)})
    manifest = {
        **header,
        "observed_format": config.noise.observed_extension[1:],
        "samples": samples,
        "files": dict(sorted(files.items())),
    }
    atomic_write(out / MANIFEST, _json_bytes(manifest))
    _remove_progress(out)
    seconds = time.perf_counter() - start
    return GenerateResult(out, n, n - skipped, skipped, seconds)


def _write_sample(out, i, n, seed, config, scene, clean, key, bits, meta_base) -> dict:
    names = sample_files(i, n, config)
    try:
        observed, record = apply_noise(clean, config.noise, key[1])
    except ValueError as exc:  # an unclamped render the sensor cannot hold
        raise DatasetError(f"{out}: sample {i}: {exc} ([noise] exposure = "
                           f"{show(config.noise.exposure)}, photons = "
                           f"{show(config.noise.photons)}, [image] clamp = "
                           f"{show(config.image.clamp)})") from None
    meta = {**meta_base, "sample": str(i)}
    write_exr(out / names["clean"], clean, {**meta, "role": "clean"})
    if bits:
        save_image(
            out / names["observed"],
            observed,
            bits=bits,
            metadata={**meta, "role": "observed"},
            overwrite=True,
        )
    else:
        write_exr(out / names["observed"], observed, {**meta, "role": "observed"})
    atomic_write(out / names["scene"], dumps_scene(scene).encode())
    noise = {
        "index": i,
        "seed": seed,
        "scene_key": [int(x) for x in key[0]],
        "noise_key": [int(x) for x in key[1]],
        **record,
    }
    atomic_write(out / names["noise"], _json_bytes(noise))
    files = {name: sha256_file(out / name) for name in names.values()}
    record_path = out / PROGRESS_DIR / f"{i:0{index_digits(n)}d}.json"
    atomic_write(record_path, _json_bytes({"index": i, "files": files}))
    return files
