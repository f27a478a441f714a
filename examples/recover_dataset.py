"""Synthesise a small dataset, then recover sphere 0's material in every sample.

    python examples/recover_dataset.py [--n 8] [--size 48] [--seed 0] [--out DIR [--force]]

The dataset (default: in a temporary directory) has two spheres over a floor, a point and
a directional light, shot and read noise and 16-bit PNG observations. For each sample the
true scene, with sphere 0's material reset to a neutral guess (kd = 0.5, ks = 0.3,
alpha = 20), is fitted to the observed image with ``fitting.fit``, weighted by the
sample's recorded sensor model (``Dataset.sensor(i)``: the observed image over its
exposure, ``fit_inputs``, and ``1 / sigma`` weights from the noise variance at the model's
predictions, ``target_variance``; shot noise makes highlights noisier than shadows, so
one pooled residual variance would understate the errors of ks and alpha by up to
2-3x), the pixels that see no object masked out (see ``recover``); the script prints the
truth, the fit and its standard error, any warnings of the fit, and a summary of the
errors over the dataset, with the median of |error| / standard error (0.67 for correct
standard errors: the median of |N(0, 1)|).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import equinox as eqx
import numpy as np

import data_synth as ds
import diffphong as dp
import fitting

FREE = ["materials.m0.kd", "materials.m0.ks", "materials.m0.alpha"]


def make_config(size: int) -> ds.SynthConfig:
    return ds.SynthConfig(
        image=ds.ImageConfig(width=size, height=size),
        spheres=ds.SpheresConfig(count=2, radius=(0.5, 0.8), x=(-1.3, 1.3), z=(-1.0, 0.5)),
        materials=ds.MaterialPrior(ks=(0.2, 0.7), alpha=(8.0, 64.0)),
        noise=ds.SensorModel(photons=4000.0, read_sigma=0.002, bits=16),
    )


def neutral_guess(scene):
    """The scene with sphere 0's material reset to kd = 0.5, ks = 0.3, alpha = 20."""
    m = scene.materials
    return eqx.tree_at(
        lambda s: (s.materials.kd, s.materials.ks, s.materials.alpha),
        scene,
        (m.kd.at[0].set(0.5), m.ks.at[0].set(0.3), m.alpha.at[0].set(20.0)),
    )


def truth_of(scene) -> dict[str, np.ndarray]:
    m = scene.materials
    return {
        "materials.m0.kd": np.asarray(m.kd[0]),
        "materials.m0.ks": np.asarray(m.ks[0]),
        "materials.m0.alpha": np.atleast_1d(np.asarray(m.alpha[0])),
    }


def fitted_values(result) -> dict[str, np.ndarray]:
    values = result.value
    return {name: np.atleast_1d(np.asarray(values[name])) for name in FREE}


def fmt(v) -> str:
    v = np.atleast_1d(v)
    return "[" + " ".join(f"{x:6.3f}" for x in v) + "]" if v.size > 1 else f"{v[0]:7.3f}"


def recover(out: Path, n: int, size: int, seed: int, force: bool = False) -> list[dict]:
    t0 = time.perf_counter()
    result = ds.generate_dataset(out, make_config(size), n=n, seed=seed, force=force)
    print(result.summary())
    data = ds.Dataset(out)
    rows, warned = [], 0
    for i, (observed, _clean, scene) in enumerate(data):
        # the render's scale (observed / exposure), weighted by the sensor's noise
        sensor = data.sensor(i)
        target, _ = sensor.fit_inputs(observed)
        # Pixels that see no object (the black background) are left out: they do not
        # depend on the material, and their clean value 0 clips under read noise, so
        # the sensor's variance formula overstates their noise and chi^2 / dof came out
        # 0.84-0.91 in every fit (a warning each); the values and errors are the same.
        guess = neutral_guess(scene)
        fit = fitting.fit(target, guess, free=FREE, variance=sensor.target_variance,
                          mask=np.asarray(dp.render_aux(guess).hit))
        truth, value, stderr = truth_of(scene), fitted_values(fit), fit.stderr
        print(f"sample {i}: status {fit.status}, {fit.iterations} iterations")
        for name in FREE:
            se = np.atleast_1d(np.asarray(stderr[name]))
            print(f"  {name:<20} true {fmt(truth[name])}  fit {fmt(value[name])}  +- {fmt(se)}")
        for w in fit.warnings:  # (values at a bound, unidentifiable directions, chi^2)
            print(f"  warning: {w}")
        warned += bool(fit.warnings)
        rows.append(
            {
                name: (truth[name], value[name], np.atleast_1d(np.asarray(stderr[name])))
                for name in FREE
            }
        )
    print(f"recovered {len(rows)} samples in {time.perf_counter() - t0:.1f} s "
          "(median |error|/stderr is 0.67 for correct standard errors)")
    if warned:  # (the fits' warnings had not been shown: a sample's ks at a bound, a review)
        print(f"  {warned} of {len(rows)} fits warned (above): their standard errors may "
              f"not describe their uncertainty")
    for name in FREE:
        err = np.concatenate([np.abs(r[name][1] - r[name][0]) for r in rows])
        z = np.concatenate([np.abs(r[name][1] - r[name][0]) / r[name][2] for r in rows])
        print(
            f"  {name:<20} median |error| {np.median(err):.4f}, median |error|/stderr "
            f"{np.median(z):.2f}"
        )
    return rows


def _positive(name):
    def parse(text):
        try:
            v = int(text)
        except ValueError:
            v = 0
        if v < 1:  # (0 had been a traceback from the dataset's checks)
            raise argparse.ArgumentTypeError(f"{name} {text!r}: must be an integer >= 1")
        return v
    return parse


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=_positive("--n"), default=8, help="samples (default 8)")
    parser.add_argument("--size", type=_positive("--size"), default=48,
                        help="image width = height (default 48)")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    parser.add_argument("--out", type=Path, default=None,
                        help="keep the dataset in DIR (a dataset already there, complete or of "
                             "other settings, is replaced only with --force)")
    parser.add_argument("--force", action="store_true",
                        help="replace a diffphong dataset already in --out")
    args = parser.parse_args(argv)
    try:
        if args.out is None:
            with tempfile.TemporaryDirectory(prefix="diffphong-synth-") as tmp:
                recover(Path(tmp) / "dataset", args.n, args.size, args.seed)
        else:
            recover(args.out, args.n, args.size, args.seed, force=args.force)
    except (ds.DatasetExistsError, ds.ConfigError) as exc:
        print(f"recover_dataset.py: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
