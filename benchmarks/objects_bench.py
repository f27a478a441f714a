"""Scenes of many spheres or lights: objects visited in a loop versus unrolled at trace time.

    python -m benchmarks.objects_bench [--counts 8,16,32] [--lights] [--size 64] [--shadows]
        [--repeats 5]

For each sphere count ``n`` (a grid of spheres over a floor, four materials, one point
light), or with ``--lights`` each count of point lights (in a ring over four spheres and
the floor), the forward render and the value-and-grad of ``mean(render)`` with respect to
every value are compiled twice in one process: with every per-object and per-light step
unrolled (the renderer's path up to ``diffphong._geometry.UNROLL_OBJECTS`` objects or
lights of a kind) and with the objects visited by a loop and the hit object's values
gathered (its path above), or with ``--lights`` the lights' terms summed in a loop while
the four spheres stay unrolled (as the renderer does above 8 lights of a kind).
Printed: the compile times and the warm times (best of ``--repeats`` interleaved rounds)
of both, and their ratios; the two paths' images and gradients are compared, so a
wrong loop fails the run instead of timing it.
"""

from __future__ import annotations

import argparse
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import diffphong as dp
from diffphong import _geometry as G
from diffphong import _shading as S


def scene(n: int, size: int = 64, shadows: bool = False, lights: bool = False) -> dp.Scene:
    """``n`` spheres of radius 0.3 in rows of 8 over a floor, one point light; with
    ``lights``, four such spheres and ``n`` point lights in a ring above them (of total
    intensity the one light's)."""
    k = 4
    n_lights, n = (n, 4) if lights else (1, n)
    i = np.arange(n)
    centres = np.stack([(i % 8) * 0.8 - 2.8, np.zeros(n), -(i // 8) * 0.8], axis=1)
    mats = dp.Materials(ka=[[0.1] * 3] * k, kd=np.linspace(0.2, 0.8, 3 * k).reshape(k, 3),
                        ks=[[0.3] * 3] * k, alpha=np.linspace(8, 40, k), ke=0.0,
                        names=tuple(f"m{j}" for j in range(k)))
    ring = 2 * np.pi * np.arange(n_lights) / n_lights
    lights = dp.Lights(("point",) * n_lights,
                       position=np.stack([2 + 3 * np.cos(ring), np.full(n_lights, 5.0),
                                          3 * np.sin(ring)], axis=1),
                       diffuse=np.full((n_lights, 3), 25 / n_lights),
                       specular=np.full((n_lights, 3), 25 / n_lights))
    cam = dp.Camera([0, 3, 4], [0, 0, -1.5], [0, 1, 0], 55, size, size)
    return dp.Scene(cam, mats, dp.Spheres(centres, np.full(n, 0.3), list(i % k)),
                    dp.Planes([[0, 1, 0, 0.3]], [0]), lights,
                    dp.RenderOptions(shadows=shadows))


def _programs(s: dp.Scene, unroll: int, lights_unroll: int | None = None):
    """The forward render and the value-and-grad (functions of the scene's float
    values), compiled with ``UNROLL_OBJECTS = unroll`` and ``UNROLL_LIGHTS =
    lights_unroll``, and their compile times."""
    params, static = eqx.partition(s, eqx.is_inexact_array)

    def image(p):
        return dp.render_nojit(eqx.combine(p, static))

    saved = G.UNROLL_OBJECTS, S.UNROLL_LIGHTS
    G.UNROLL_OBJECTS, S.UNROLL_LIGHTS = unroll, lights_unroll
    try:
        t0 = time.perf_counter()
        fwd = jax.jit(image).lower(params).compile()
        t1 = time.perf_counter()
        vg = jax.jit(jax.value_and_grad(lambda p: jnp.mean(image(p)))).lower(params).compile()
        t2 = time.perf_counter()
    finally:
        G.UNROLL_OBJECTS, S.UNROLL_LIGHTS = saved
    return fwd, vg, t1 - t0, t2 - t1


def _best(f, arg, best):
    t0 = time.perf_counter()
    jax.block_until_ready(f(arg))
    return min(best, time.perf_counter() - t0)


def run(counts=(8, 16, 32), size: int = 64, shadows: bool = False,
        repeats: int = 5, lights: bool = False) -> list[dict]:
    """One dict per sphere (``lights``: point light) count: compile and warm times of both
    paths."""
    rows = []
    for n in counts:
        sc = scene(n, size, shadows, lights)
        s = eqx.filter(sc, eqx.is_inexact_array)
        unrolled = _programs(sc, 1 << 30)
        looped = _programs(sc, G.UNROLL_OBJECTS, 0) if lights else _programs(sc, 0)
        img_u, img_l = unrolled[0](s), looped[0](s)
        grad_u, grad_l = unrolled[1](s)[1], looped[1](s)[1]
        np.testing.assert_allclose(img_l, img_u, rtol=1e-4, atol=1e-5)
        for a, b in zip(jax.tree_util.tree_leaves(grad_l), jax.tree_util.tree_leaves(grad_u)):
            np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5 * float(np.max(np.abs(b))))
        t = dict(fu=np.inf, fl=np.inf, gu=np.inf, gl=np.inf)
        for _ in range(repeats):  # interleaved rounds, best of each (the machine is shared)
            t["fu"] = _best(unrolled[0], s, t["fu"])
            t["fl"] = _best(looped[0], s, t["fl"])
            t["gu"] = _best(unrolled[1], s, t["gu"])
            t["gl"] = _best(looped[1], s, t["gl"])
        rows.append(dict(n=n, counted="point lights" if lights else "spheres", size=size,
                         shadows=shadows, default="looped" if G.looped(n) else "unrolled",
                         device=str(jax.devices()[0]),
                         compile_fwd_unrolled_s=unrolled[2], compile_fwd_looped_s=looped[2],
                         compile_vg_unrolled_s=unrolled[3], compile_vg_looped_s=looped[3],
                         fwd_unrolled_ms=t["fu"] * 1e3, fwd_looped_ms=t["fl"] * 1e3,
                         vg_unrolled_ms=t["gu"] * 1e3, vg_looped_ms=t["gl"] * 1e3))
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.objects_bench")
    parser.add_argument("--counts", default="8,16,32",
                        help="sphere (--lights: point light) counts, comma-separated "
                             "(default 8,16,32)")
    parser.add_argument("--lights", action="store_true",
                        help="count point lights (over four spheres) instead of spheres")
    parser.add_argument("--size", type=int, default=64, help="square image size (default 64)")
    parser.add_argument("--shadows", action="store_true", help="render with shadows")
    parser.add_argument("--repeats", type=int, default=5,
                        help="interleaved timing rounds, best of (default 5)")
    args = parser.parse_args(argv)
    try:
        counts = [int(c) for c in args.counts.split(",") if c.strip()]
    except ValueError:
        counts = []
    if not counts or min(counts) < 1:
        parser.error(f"--counts {args.counts!r}: give positive counts, e.g. 8,16,32")
    rows = run(counts, args.size, args.shadows, args.repeats, args.lights)
    print(f"device: {rows[0]['device']}, {args.size}x{args.size}, shadows "
          f"{'on' if args.shadows else 'off'}; unrolled / looped (above 1: the loop is faster)")
    counted = "lights" if args.lights else "spheres"
    print(f"{counted:>7} {'default':>8} | {'compile fwd s':>15} {'ratio':>6} | "
          f"{'compile v&g s':>15} {'ratio':>6} | {'fwd ms':>13} {'ratio':>6} | "
          f"{'v&g ms':>13} {'ratio':>6}")
    for r in rows:
        cells = []
        for a, b, digits in (("compile_fwd_unrolled_s", "compile_fwd_looped_s", 1),
                             ("compile_vg_unrolled_s", "compile_vg_looped_s", 1),
                             ("fwd_unrolled_ms", "fwd_looped_ms", 2),
                             ("vg_unrolled_ms", "vg_looped_ms", 2)):
            pair = f"{r[a]:.{digits}f} / {r[b]:.{digits}f}"
            cells.append(f"{pair:>15} {r[a] / r[b]:>5.2f}x")
        print(f"{r['n']:>7} {r['default']:>8} | " + " | ".join(cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
