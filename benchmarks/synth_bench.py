"""Batched (vmapped chunks) versus one-at-a-time rendering of synthetic scenes.

    python -m benchmarks.synth_bench [--n 1000] [--sizes 64,128] [--chunk N] [--repeats 3]

For each image size, ``n`` scenes are sampled from the default :class:`SynthConfig` (at
that size, as host NumPy scenes, the way the sampler makes them) and rendered twice, in
float32: one ``diffphong.render`` call per scene, and ``data_synth.render_batch``
(``vmap(render)`` over stacked chunks of ``--chunk`` scenes, default
``data_synth.auto_chunk``). Both paths start from the host scenes and end with images on
the host; compilation is excluded (each path is warmed up first), the batched time
includes stacking the scenes. Each path's time is the best of ``--repeats`` interleaved
rounds.
The target is a batched throughput of at least 10x one-at-a-time on an accelerator; on a
CPU both paths are bound by the same arithmetic and the ratio stays near 1.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from data_synth import ImageConfig, SynthConfig, auto_chunk, render_batch
from data_synth._sampler import sample_host_scene, sample_keys
from diffphong import render

TARGET_RATIO = 10.0


def _scenes(n: int, size: int):
    config = SynthConfig(image=ImageConfig(width=size, height=size))
    return [sample_host_scene(config, k[0]) for k in sample_keys(0, range(n))]


def run(n: int = 1000, sizes=(64, 128), chunk: int | None = None,
        repeats: int = 3) -> list[dict]:
    """Time both paths for each size (best of ``repeats`` interleaved rounds); one dict
    per size (images/s and their ratio)."""
    rows = []
    for size in sizes:
        host = _scenes(n, size)
        size_chunk = auto_chunk(host[0]) if chunk is None else chunk

        np.asarray(render(host[0]))  # compile
        render_batch(host[: min(size_chunk, n)], chunk=size_chunk)  # compile
        single = batched = float("inf")
        for _ in range(repeats):  # interleaved rounds, best of each (the machine is shared)
            t0 = time.perf_counter()
            for s in host:
                np.asarray(render(s))
            single = min(single, time.perf_counter() - t0)
            t0 = time.perf_counter()
            images = render_batch(host, chunk=size_chunk)
            batched = min(batched, time.perf_counter() - t0)
        assert images.shape == (n, size, size, 3)

        rows.append(
            dict(
                size=size,
                n=n,
                chunk=min(size_chunk, n),
                device=str(jax.devices()[0]),
                single_s=single,
                batched_s=batched,
                single_images_per_s=n / single,
                batched_images_per_s=n / batched,
                ratio=single / batched,
            )
        )
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.synth_bench")
    parser.add_argument("--n", type=int, default=1000, help="scenes per size (default 1000)")
    parser.add_argument("--sizes", default="64,128", help="square image sizes (default 64,128)")
    parser.add_argument("--chunk", type=int, default=None,
                        help="scenes per batched call (default: data_synth.auto_chunk)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="interleaved timing rounds, best of (default 3)")
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    rows = run(args.n, sizes, args.chunk, args.repeats)
    print(f"device: {rows[0]['device']}, n = {args.n}")
    print(f"{'size':>9} {'chunk':>6} {'single img/s':>13} {'batched img/s':>14} {'ratio':>7}")
    for r in rows:
        flag = "" if r["ratio"] >= TARGET_RATIO else f"  (target >= {TARGET_RATIO:g}x)"
        print(
            f"{r['size']:>4}x{r['size']:<4} {r['chunk']:>6} {r['single_images_per_s']:>13.1f} "
            f"{r['batched_images_per_s']:>14.1f} {r['ratio']:>6.2f}x{flag}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
