"""Section 1, render speed: megapixels per second of the forward render and of
value-and-grad, against resolution (with the numpy baseline of
:mod:`benchmarks.render_bench` at the same sizes) and against the number of lights and
spheres; shadows off and on; log-log scaling exponents; an optional Mitsuba 3 peer.

Every timing is the median of up to ``repeats`` runs after a warm-up that compiles
(:func:`time_ms`: fewer runs where they are slow). The resolution sweep renders
``render_bench``'s scene (one sphere, one plane, one point light), so the numpy baseline
computes the same image.
"""

from __future__ import annotations

import importlib.util
import math
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

import diffphong as dp

from . import render_bench as rb


def time_ms(fn, repeats: int, budget_s: float = 2.0) -> float:
    """Median wall time (ms) of ``fn()`` over ``repeats`` runs after one warm-up run (which
    compiles), with ``block_until_ready``; stops early once ``budget_s`` is spent (after
    at least one timed run)."""
    jax.block_until_ready(fn())
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < max(repeats, 1) and (not times or time.perf_counter() - start < budget_s):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def _mpix_per_s(pixels: int, ms: float) -> float:
    return pixels / 1e6 / (ms / 1e3)


def exponent(x, y) -> float:
    """Slope of the least-squares line through ``(log x, log y)``."""
    x, y = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    return float(np.polyfit(x, y, 1)[0])


def resolution_sweep(sizes, vg_sizes, shadows_list, vg_shadows, repeats: int) -> list[dict]:
    rows = []
    for size in sizes:
        for shadows in shadows_list:
            scene = rb.make_scene(size, shadows)
            ref = rb.numpy_render(size, shadows)
            diff = float(np.max(np.abs(np.asarray(dp.render(scene)) - ref)))
            np_ms = time_ms(lambda: rb.numpy_render(size, shadows), min(repeats, 3))
            fwd_ms = time_ms(lambda: dp.render(scene), repeats)
            pixels = size * size
            row = dict(size=size, pixels=pixels, shadows=shadows, numpy_ms=np_ms,
                       fwd_ms=fwd_ms, fwd_mpix_s=_mpix_per_s(pixels, fwd_ms),
                       numpy_mpix_s=_mpix_per_s(pixels, np_ms), fwd_over_numpy=np_ms / fwd_ms,
                       max_abs_diff_vs_numpy=diff)
            if size in vg_sizes and shadows in vg_shadows:
                vg_ms = time_ms(lambda: rb._mean_image(scene), repeats)
                row.update(vg_ms=vg_ms, vg_mpix_s=_mpix_per_s(pixels, vg_ms),
                           vg_over_fwd=vg_ms / fwd_ms)
            rows.append(row)
    return rows


def many_scene(size: int, n_lights: int, n_spheres: int, shadows: bool) -> dp.Scene:
    """``n_spheres`` small spheres in a grid over a plane, lit by ``n_lights`` point
    lights on a ring; the camera looks down at the grid."""
    k = math.ceil(math.sqrt(n_spheres))
    centres = [[(i % k - (k - 1) / 2) * 0.8, 0.0, (i // k - (k - 1) / 2) * 0.8]
               for i in range(n_spheres)]
    ang = 2 * np.pi * np.arange(n_lights) / n_lights
    positions = np.stack([3 * np.cos(ang), np.full(n_lights, 4.0), 3 * np.sin(ang)], axis=1)
    lights = dp.Lights(("point",) * n_lights, position=positions, ambient=0.02,
                       diffuse=20.0 / n_lights, specular=20.0 / n_lights)
    # render_bench's material names: with one light and one sphere this scene has the
    # structure of render_bench's, and shares its compiled programs.
    mats = dp.Materials(ka=[[0.1] * 3, [0.1] * 3], kd=[[0.7, 0.2, 0.2], [0.3, 0.6, 0.3]],
                        ks=[[0.5] * 3, [0.1] * 3], alpha=[32.0, 8.0], ke=0.0,
                        names=("red", "floor"))
    cam = dp.Camera([0, 4, 5], [0, 0, 0], [0, 1, 0], 45, size, size)
    scene = dp.Scene(cam, mats, dp.Spheres(centres, [0.35] * n_spheres, [0] * n_spheres),
                     dp.Planes([[0, 1, 0, 0.35]], [1]), lights,
                     dp.RenderOptions(global_ambient=0.05, shadows=shadows))
    return scene.astype(jnp.float32)


def lights_spheres_sweep(size: int, combos, repeats: int, vg: bool) -> list[dict]:
    """``combos``: ``(n_lights, n_spheres, shadows)`` triples."""
    rows = []
    for n_lights, n_spheres, shadows in combos:
        scene = many_scene(size, n_lights, n_spheres, shadows)
        fwd_ms = time_ms(lambda: dp.render(scene), repeats)
        row = dict(size=size, lights=n_lights, spheres=n_spheres, objects=n_spheres + 1,
                   shadows=shadows, fwd_ms=fwd_ms, fwd_mpix_s=_mpix_per_s(size * size, fwd_ms))
        if vg:
            vg_ms = time_ms(lambda: rb._mean_image(scene), repeats)
            row.update(vg_ms=vg_ms, vg_mpix_s=_mpix_per_s(size * size, vg_ms),
                       vg_over_fwd=vg_ms / fwd_ms)
        rows.append(row)
    return rows


def exponents(res_rows, ls_rows) -> dict:
    """Log-log least-squares slopes: time vs pixels; time vs lights x objects (and the
    two-variable fit ``log t = c + a log lights + b log objects``)."""
    out = {}
    for shadows in (False, True):
        tag = "shadows" if shadows else "no_shadows"
        rows = [r for r in res_rows if r["shadows"] == shadows]
        if len({r["pixels"] for r in rows}) >= 2:
            out[f"fwd_vs_pixels_{tag}"] = exponent([r["pixels"] for r in rows],
                                                   [r["fwd_ms"] for r in rows])
        vrows = [r for r in rows if "vg_ms" in r]
        if len(vrows) >= 2:
            out[f"vg_vs_pixels_{tag}"] = exponent([r["pixels"] for r in vrows],
                                                  [r["vg_ms"] for r in vrows])
        rows = [r for r in ls_rows if r["shadows"] == shadows]
        if len({r["lights"] * r["objects"] for r in rows}) >= 2:
            out[f"fwd_vs_lights_x_objects_{tag}"] = exponent(
                [r["lights"] * r["objects"] for r in rows], [r["fwd_ms"] for r in rows])
        a = np.stack([np.ones(len(rows)), np.log([r["lights"] for r in rows]),
                      np.log([r["objects"] for r in rows])], axis=1) if rows else np.zeros((0, 3))
        if len(rows) > 3 and np.linalg.matrix_rank(a) == 3:
            coef = np.linalg.lstsq(a, np.log([r["fwd_ms"] for r in rows]), rcond=None)[0]
            out[f"fwd_lights_exponent_{tag}"] = float(coef[1])
            out[f"fwd_objects_exponent_{tag}"] = float(coef[2])
    return out


def mitsuba_peer(sizes, repeats: int):
    """Mitsuba 3 rendering a comparable scene (a diffuse sphere over a diffuse plane, one
    point light, direct illumination, 1 sample per pixel), when Mitsuba is installed."""
    if importlib.util.find_spec("mitsuba") is None:
        return "not installed"
    try:
        import time

        import mitsuba as mi

        variant = next(v for v in ("llvm_ad_rgb", "scalar_rgb") if v in mi.variants())
        mi.set_variant(variant)
        rows = []
        for size in sizes:
            scene = mi.load_dict({
                "type": "scene",
                "integrator": {"type": "direct"},
                "sensor": {"type": "perspective", "fov": rb.FOV_Y, "fov_axis": "y",
                           "to_world": mi.ScalarTransform4f().look_at(
                               origin=rb.EYE, target=rb.TARGET, up=rb.UP),
                           "film": {"type": "hdrfilm", "width": size, "height": size},
                           "sampler": {"type": "independent", "sample_count": 1}},
                "sphere": {"type": "sphere", "center": rb.SPHERE_C, "radius": rb.SPHERE_R,
                           "bsdf": {"type": "diffuse"}},
                "floor": {"type": "rectangle", "bsdf": {"type": "diffuse"},
                          "to_world": mi.ScalarTransform4f().translate([0, -0.5, 0])
                          .rotate([1, 0, 0], -90).scale(50)},
                "light": {"type": "point", "position": rb.LIGHT_POS,
                          "intensity": {"type": "rgb", "value": rb.LIGHT_LD}},
            })
            mi.render(scene)  # warm-up (JIT compilation of the llvm variant)
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                np.asarray(mi.render(scene))
                times.append(time.perf_counter() - t0)
            ms = 1e3 * float(np.median(times))
            rows.append(dict(size=size, ms=ms, mpix_s=_mpix_per_s(size * size, ms)))
        return {"variant": variant, "version": mi.__version__, "rows": rows}
    except Exception as exc:  # the peer is optional: record why it did not run
        return f"failed: {type(exc).__name__}: {exc}"


def run(sizes, shadows, vg_sizes, vg_shadows, grid_size: int, combos, repeats: int,
        grid_vg: bool, log=print) -> dict:
    """Section 1: the resolution sweep over ``sizes`` x ``shadows`` (value-and-grad too at
    ``vg_sizes`` x ``vg_shadows``), the lights-and-spheres sweep over ``combos`` at
    ``grid_size``, their exponents and the Mitsuba peer at ``sizes``."""
    res = resolution_sweep(sizes, vg_sizes, shadows, vg_shadows, repeats)
    for r in res:
        vg = f", v&g {r['vg_mpix_s']:.2f} Mpix/s" if "vg_ms" in r else ""
        log(f"  {r['size']:>4}^2 shadows={str(r['shadows']).lower():5s}: forward "
            f"{r['fwd_mpix_s']:.2f} Mpix/s ({r['fwd_over_numpy']:.1f}x numpy){vg}")
    ls = lights_spheres_sweep(grid_size, combos, repeats, grid_vg)
    exps = exponents(res, ls)
    log("  exponents: " + ", ".join(f"{k} {v:.2f}" for k, v in exps.items()))
    return dict(resolution=res, lights_spheres=ls, exponents=exps,
                mitsuba=mitsuba_peer(sizes, repeats))
