"""Batched (vmapped chunks) versus one-at-a-time rendering of synthetic scenes.

    python -m benchmarks.synth_bench [--n 1000] [--sizes 64,128] [--chunk 64]

For each image size, ``n`` scenes are sampled from the default :class:`SynthConfig` (at
that size) and rendered twice, in float32: one ``diffphong.render`` call per scene, and
``data_synth.render_batch`` (``eqx.filter_vmap(render)`` over stacked chunks). Compilation
is excluded (each path is warmed up first); the batched time includes stacking the scenes.
The target is a batched throughput of at least 10x one-at-a-time on an accelerator; on a
CPU both paths are bound by the same arithmetic and the ratio stays near 1.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from data_synth import ImageConfig, SynthConfig, render_batch
from data_synth._sampler import sample_host_scene, sample_keys
from diffphong import render

TARGET_RATIO = 10.0


def _scenes(n: int, size: int):
    config = SynthConfig(image=ImageConfig(width=size, height=size))
    return [sample_host_scene(config, k[0]) for k in sample_keys(0, range(n))]


def run(n: int = 1000, sizes=(64, 128), chunk: int = 64) -> list[dict]:
    """Time both paths for each size; one dict per size (images/s and their ratio)."""
    rows = []
    for size in sizes:
        host = _scenes(n, size)
        scenes = [jax.tree_util.tree_map(jnp.asarray, s) for s in host]

        render(scenes[0]).block_until_ready()  # compile
        t0 = time.perf_counter()
        for s in scenes:
            render(s).block_until_ready()
        single = time.perf_counter() - t0

        render_batch(host[: min(chunk, n)], chunk=chunk)  # compile
        t0 = time.perf_counter()
        images = render_batch(host, chunk=chunk)
        batched = time.perf_counter() - t0
        assert images.shape == (n, size, size, 3)

        rows.append(
            dict(
                size=size,
                n=n,
                chunk=min(chunk, n),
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
    parser.add_argument("--chunk", type=int, default=64, help="scenes per batched call")
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    rows = run(args.n, sizes, args.chunk)
    print(f"device: {rows[0]['device']}, n = {args.n}, chunk = {rows[0]['chunk']}")
    print(f"{'size':>9} {'single img/s':>13} {'batched img/s':>14} {'ratio':>7}")
    for r in rows:
        flag = "" if r["ratio"] >= TARGET_RATIO else f"  (target >= {TARGET_RATIO:g}x)"
        print(
            f"{r['size']:>4}x{r['size']:<4} {r['single_images_per_s']:>13.1f} "
            f"{r['batched_images_per_s']:>14.1f} {r['ratio']:>6.2f}x{flag}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
