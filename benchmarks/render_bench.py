"""Render benchmark: diffphong (JAX) forward and value-and-grad against plain numpy.

The scene is one sphere, one plane and one point light (the SPEC section 6 scene without
its directional light), rendered at several square sizes with shadows off and on. The
numpy reference below implements the same equation (SPEC sections 1-4) directly, with
vectorised arrays: primary rays, sphere and plane intersection, Phong shading and a shadow
ray. Both sides work in float32. Each timing is the best of ``repeats`` interleaved rounds
(every program, the numpy baseline included, best of 5 per round: as many calls each, so
that neither side's minimum is taken over more draws of the machine's noise) after a
warm-up (which also compiles the JAX programs), with ``block_until_ready``.

Two value-and-grads are timed, both with respect to every float value of the scene:
``mean(render)`` (the ``v&g`` columns) and a fitting loss, ``sum((render - target)^2)``
against the image of a perturbed scene (``l2``). The first has one constant cotangent per
pixel, which XLA folds into the backward pass; the second, what a fit differentiates, a
cotangent that differs from pixel to pixel.

    python -m benchmarks.render_bench [--sizes 128,512,1024] [--repeats N] [--by-group]

``run(sizes, repeats)`` returns the table's rows as dicts for other benchmark runners.
Targets: forward >= 50x numpy at 512^2; value-and-grad <= 3x forward.

``--by-group`` (``run_groups``) also times the value-and-grad with respect to subsets of
the scene's values (:data:`GROUPS`: the shading values, then the light position, the
geometry and the camera added in turn, every value, and the camera and the geometry
alone), one forward-mode JVP with a tangent on every value, and the forward and backward
halves of the value-and-grad as separate programs, each against the forward render in the
same rounds, without shadows: what each kind of value adds to the backward pass.
"""

from __future__ import annotations

import argparse
import functools
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import diffphong as dp
from diffphong._compile import jit

# ----------------------------------------------------------------------------- the scene

EYE = (0.0, 1.5, 5.0)
TARGET = (0.0, 0.5, 0.0)
UP = (0.0, 1.0, 0.0)
FOV_Y = 45.0
SPHERE_C, SPHERE_R = (0.0, 0.5, 0.0), 1.0
PLANE = (0.0, 1.0, 0.0, 0.5)
LIGHT_POS = (3.0, 4.0, 3.0)
LIGHT_LA, LIGHT_LD, LIGHT_LS = 0.1, 20.0, 20.0
GLOBAL_AMBIENT = 0.05
# material 0: the sphere, 1: the plane
KA = ((0.1, 0.1, 0.1), (0.1, 0.1, 0.1))
KD = ((0.7, 0.2, 0.2), (0.3, 0.6, 0.3))
KS = ((0.5, 0.5, 0.5), (0.1, 0.1, 0.1))
ALPHA = (32.0, 8.0)

T_EPSILON = 1e-4
SHADOW_OFFSET = 1e-3


def make_scene(size: int, shadows: bool) -> dp.Scene:
    cam = dp.Camera(EYE, TARGET, UP, FOV_Y, size, size)
    mats = dp.Materials(ka=KA, kd=KD, ks=KS, alpha=ALPHA, ke=0.0, names=("red", "floor"))
    lights = dp.Lights(
        ("point",),
        position=[LIGHT_POS],
        ambient=LIGHT_LA,
        diffuse=LIGHT_LD,
        specular=LIGHT_LS,
    )
    opts = dp.RenderOptions(global_ambient=GLOBAL_AMBIENT, shadows=shadows)
    return dp.Scene(
        cam,
        mats,
        dp.Spheres([SPHERE_C], [SPHERE_R], [0]),
        dp.Planes([PLANE], [1]),
        lights,
        opts,
    ).astype(jnp.float32)


# ----------------------------------------------------------------------------- numpy


def _normalize(x):
    n = np.sqrt(np.sum(x * x, axis=-1, keepdims=True))
    return x / np.where(n > 0, n, 1)


def _sphere_t(o, d, c, r):
    """Nearest t > epsilon of rays o + t d (d unit) with the sphere, inf for none."""
    oc = o - c
    b = np.sum(d * oc, axis=-1)
    perp = oc - b[..., None] * d
    disc = r * r - np.sum(perp * perp, axis=-1)  # = b^2 - (|oc|^2 - r^2), stably
    ok = disc > 0
    root = np.sqrt(np.where(ok, disc, 0))
    q = -(b + np.where(b >= 0, root, -root))  # (not sign * root: an int64 sign had
    # promoted the whole baseline to float64)
    c_ = np.sum(oc * oc, axis=-1) - r * r
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = q, c_ / q
    lo, hi = np.minimum(t0, t1), np.maximum(t0, t1)
    t = np.where(lo > T_EPSILON, lo, np.where(hi > T_EPSILON, hi, np.inf))
    return np.where(ok, t, np.inf)


def _plane_t(o, d, eq):
    n = np.asarray(eq[:3], d.dtype)
    denom = d @ n
    num = -(o @ n + eq[3])
    ok = np.abs(denom) > 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num / np.where(ok, denom, 1)
    return np.where(ok & (t > T_EPSILON), t, np.inf)


def numpy_render(size: int, shadows: bool, dtype=np.float32) -> np.ndarray:
    """The whole image, (size, size, 3), by the SPEC formulas in vectorised numpy."""
    W = H = size
    eye = np.asarray(EYE, dtype)
    f = _normalize(np.asarray(TARGET, dtype) - eye)
    r = _normalize(np.cross(f, np.asarray(UP, dtype)))
    u = np.cross(r, f)
    tan_half = np.tan(np.radians(FOV_Y) / 2)
    x = ((2 * (np.arange(W, dtype=dtype) + 0.5) / W - 1) * tan_half * W / H).astype(dtype)
    y = ((1 - 2 * (np.arange(H, dtype=dtype) + 0.5) / H) * tan_half).astype(dtype)
    d = _normalize(x[None, :, None] * r + y[:, None, None] * u + f)  # (H, W, 3)

    c = np.asarray(SPHERE_C, dtype)
    t_s = _sphere_t(eye, d, c, dtype(SPHERE_R))
    t_p = _plane_t(eye, d, PLANE)
    on_sphere = t_s <= t_p
    t = np.minimum(t_s, t_p)
    hit = np.isfinite(t)
    t = np.where(hit, t, 0)
    p = eye + t[..., None] * d
    n = np.where(
        on_sphere[..., None], (p - c) / dtype(SPHERE_R), _normalize(np.asarray(PLANE[:3], dtype))
    )
    n = np.where((np.sum(n * d, axis=-1) <= 0)[..., None], n, -n)  # face the viewer
    mat = np.where(on_sphere, 0, 1)
    ka, kd, ks = (np.asarray(k, dtype)[mat] for k in (KA, KD, KS))
    alpha = np.asarray(ALPHA, dtype)[mat]

    v = -d
    to_light = np.asarray(LIGHT_POS, dtype) - p
    q = np.sqrt(np.sum(to_light * to_light, axis=-1))
    lv = to_light / q[..., None]
    att = 1 / (q * q)  # attenuation [0, 0, 1]
    ln = np.sum(lv * n, axis=-1)
    refl = 2 * ln[..., None] * n - lv
    rv = np.maximum(np.sum(refl * v, axis=-1), 0)
    spec = np.where(ln > 0, rv**alpha, 0)
    direct = kd * LIGHT_LD * np.maximum(ln, 0)[..., None] + ks * LIGHT_LS * spec[..., None]
    if shadows:
        o2 = p + SHADOW_OFFSET * n
        t_max = q - T_EPSILON
        blocked = (_sphere_t(o2, lv, c, dtype(SPHERE_R)) < t_max) | (
            _plane_t(o2, lv, PLANE) < t_max
        )
        direct = np.where(blocked[..., None], 0, direct)
    colour = ka * GLOBAL_AMBIENT + ka * LIGHT_LA + att[..., None] * direct
    colour = np.where(hit[..., None], colour, 0)  # background (0, 0, 0)
    return np.clip(colour, 0, 1).astype(dtype)


# ----------------------------------------------------------------------------- timing


def _best_ms(fns, repeats: int, inner: int = 5) -> list[float]:
    """Best-of seconds (as ms) of each of ``fns``, called in interleaved rounds.

    The machine may be shared: load from other processes only ever adds time, so the
    minimum is the least-disturbed measurement, and interleaving exposes the baseline and
    the JAX programs to the same conditions. Each round calls every one of ``fns``
    ``inner`` times (the numpy baseline as often as the JAX programs).
    """
    for fn in fns:
        jax.block_until_ready(fn())  # warm-up (and compile)
    best = [float("inf")] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            for _ in range(inner):
                t0 = time.perf_counter()
                jax.block_until_ready(fn())
                best[i] = min(best[i], time.perf_counter() - t0)
    return [1e3 * b for b in best]


def _mean(scene):
    return jnp.mean(dp.render(scene))


@jit(arrays_only=True)
def _mean_image(scene):
    """``mean(render(scene))`` and its gradient with respect to every float leaf.

    Compiled with plain ``jax.jit``, as ``dp.render`` is, so that the forward and the
    value-and-grad are called alike: ``eqx.filter_jit``'s Python dispatch adds ~0.1 ms
    per call, a tenth of the 128^2 value-and-grad.
    """
    return eqx.filter_value_and_grad(_mean)(scene)


def _squared_error(scene, target):
    return jnp.sum(jnp.square(dp.render(scene) - target))


@jit(arrays_only=True)
def _squared_error_image(scene, target):
    """``sum((render(scene) - target)^2)`` and its gradient with respect to every float
    leaf: a fitting loss, whose per-pixel cotangent ``2 (render - target)`` differs from
    pixel to pixel (``mean(render)``'s is one constant, which XLA folds into the backward
    pass)."""
    return eqx.filter_value_and_grad(_squared_error)(scene, target)


def loss_target(size: int, shadows: bool) -> jax.Array:
    """The target image of :func:`_squared_error_image`: the benchmark scene with the
    sphere's ``kd`` at 0.8x and the light moved by (0.3, -0.2, 0.1)."""
    scene = make_scene(size, shadows)
    scene = eqx.tree_at(lambda s: (s.materials.kd, s.lights.position), scene,
                        (scene.materials.kd.at[0].multiply(0.8),
                         scene.lights.position + jnp.array([0.3, -0.2, 0.1], jnp.float32)))
    return dp.render(scene)


def _shading(s):
    return [s.materials, s.lights.ambient, s.lights.diffuse, s.lights.specular,
            s.lights.attenuation, s.options.background, s.options.global_ambient]


def _geometry(s):
    return [s.spheres.center, s.spheres.radius, s.planes.equation]


def _camera(s):
    return [s.camera.eye, s.camera.target, s.camera.up, s.camera.fov_y]


GROUPS = {
    "shading": _shading,
    "+ light position": lambda s: _shading(s) + [s.lights.position],
    "+ geometry": lambda s: _shading(s) + [s.lights.position] + _geometry(s),
    "+ camera": lambda s: _shading(s) + [s.lights.position] + _geometry(s) + _camera(s),
    "every value": lambda s: s,
    "camera only": _camera,
    "geometry only": _geometry,
}
"""Subsets of the scene's values (functions scene -> its sub-trees) for :func:`run_groups`;
"shading" is the materials, the light colours and attenuation, the background and the
global ambient; "+ camera" leaves out only the point light's spot values (direction,
cutoff, exponent, smooth), which do not act on its image; "every value" is the
benchmark's value-and-grad."""


@functools.cache
def group_value_and_grad(select):
    """``(loss, grads)`` of ``mean(render(scene))`` with respect to ``select(scene)`` only
    (the other values are constants), compiled with plain ``jax.jit``; one program per
    ``select`` (cached: a second run of the groups, or a test beside the benchmark,
    compiles none again)."""

    def loss(values, scene):
        return jnp.mean(dp.render(eqx.tree_at(select, scene, values)))

    return jit(arrays_only=True)(
        lambda scene: eqx.filter_value_and_grad(loss)(select(scene), scene))


JVP_ALL = "one JVP, every value"
"""The row of :func:`run_groups` that times one forward-mode JVP of ``mean(render)`` with
a tangent on every value: the derivative arithmetic without any reduction."""


@jit(arrays_only=True)
def _jvp_all(scene, tangent):
    return eqx.filter_jvp(_mean, (scene,), (tangent,))


VJP_FORWARD = "vjp: forward half"
VJP_BACKWARD = "vjp: backward half"
"""The rows of :func:`run_groups` that time the two halves of the value-and-grad with
respect to every value as separate programs: ``jax.vjp``'s forward pass (the loss and
the residuals the backward pass reads) and its backward pass (the gradient from them).
Compiled apart, neither can fuse into the other (their sum exceeds the one-program
value-and-grad): what each pass costs on its own, the forward half with every residual
written to memory."""


@jit(arrays_only=True)
def _vjp_forward(scene):
    """``(loss, backward)``: ``backward(ct)`` is the gradient times ``ct`` (its leaves
    are the residuals, stored between the two programs)."""
    return eqx.filter_vjp(_mean, scene)


@jit(arrays_only=True)
def _vjp_backward(backward, ct):
    return backward(ct)[0]


def run_groups(sizes=(128, 512), repeats: int = 5) -> list[dict]:
    """value-and-grad / forward for each of :data:`GROUPS`, :data:`JVP_ALL`'s JVP /
    forward and the value-and-grad's halves (:data:`VJP_FORWARD`, :data:`VJP_BACKWARD`)
    / forward (no shadows); one dict per (size, row), each timed in the same rounds as
    the forward render."""
    rows = []
    for size in sizes:
        scene = make_scene(size, False)
        ones = jax.tree_util.tree_map(
            lambda x: jnp.ones_like(x) if eqx.is_inexact_array(x) else None, scene)
        names = list(GROUPS) + [JVP_ALL, VJP_FORWARD, VJP_BACKWARD]
        fns = [lambda f=group_value_and_grad(GROUPS[n]): f(scene) for n in GROUPS]
        fns.append(lambda: _jvp_all(scene, ones))
        loss, backward = _vjp_forward(scene)
        ct = jnp.ones_like(loss)
        fns += [lambda: _vjp_forward(scene), lambda: _vjp_backward(backward, ct)]
        ms = _best_ms([lambda: dp.render(scene)] + fns, repeats)
        n_values = [sum(int(np.size(x)) for x in jax.tree_util.tree_leaves(
            eqx.filter(GROUPS.get(n, lambda s: s)(scene), eqx.is_inexact_array)))
            for n in names]
        for name, k, t in zip(names, n_values, ms[1:]):
            rows.append(dict(size=size, group=name, values=k, jax_fwd_ms=ms[0],
                             jax_vg_ms=t, vg_over_fwd=t / ms[0]))
    return rows


def format_groups(rows: list[dict]) -> str:
    head = (f"{'size':>6} {'differentiated values':<22} {'n':>3} {'fwd ms':>8} "
            f"{'v&g ms':>8} {'v&g/fwd':>7}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{str(r['size']) + '^2':>6} {r['group']:<22} {r['values']:>3} "
                     f"{r['jax_fwd_ms']:8.3f} {r['jax_vg_ms']:8.3f} {r['vg_over_fwd']:7.2f}")
    return "\n".join(lines)


def run(sizes=(128, 512, 1024), repeats: int = 5) -> list[dict]:
    """Time numpy, JAX forward and JAX value-and-grad; one dict per (size, shadows)."""
    device = str(jax.devices()[0])
    rows = []
    for size in sizes:
        for shadows in (False, True):
            scene = make_scene(size, shadows)
            ref = numpy_render(size, shadows)
            img = np.asarray(dp.render(scene))
            diff = np.abs(img - ref)
            max_diff = float(diff.max())
            target = loss_target(size, shadows)
            np_ms, fwd_ms, vg_ms, l2_ms = _best_ms(
                [lambda: numpy_render(size, shadows), lambda: dp.render(scene),
                 lambda: _mean_image(scene), lambda: _squared_error_image(scene, target)],
                repeats)
            rows.append(
                dict(
                    size=size,
                    shadows=shadows,
                    numpy_ms=np_ms,
                    jax_fwd_ms=fwd_ms,
                    jax_vg_ms=vg_ms,
                    mpix_per_s=size * size / 1e6 / (fwd_ms / 1e3),
                    fwd_speedup=np_ms / fwd_ms,
                    vg_over_fwd=vg_ms / fwd_ms,
                    jax_vg_l2_ms=l2_ms,
                    vg_l2_over_fwd=l2_ms / fwd_ms,
                    max_abs_diff=max_diff,
                    pixels_over_1e3=int(np.any(diff > 1e-3, axis=-1).sum()),
                    images_agree=max_diff < 1e-3,
                    device=device,
                )
            )
    return rows


def format_table(rows: list[dict]) -> str:
    head = (
        f"{'size':>6} {'shadows':>7} {'numpy ms':>10} {'jax fwd ms':>10} {'jax v&g ms':>10} "
        f"{'Mpix/s':>8} {'fwd x':>7} {'v&g/fwd':>7} {'l2 v&g ms':>9} {'l2/fwd':>6} "
        f"{'max|diff|':>10}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{str(r['size']) + '^2':>6} {str(r['shadows']).lower():>7} {r['numpy_ms']:10.2f} "
            f"{r['jax_fwd_ms']:10.2f} {r['jax_vg_ms']:10.2f} {r['mpix_per_s']:8.2f} "
            f"{r['fwd_speedup']:7.1f} {r['vg_over_fwd']:7.2f} {r['jax_vg_l2_ms']:9.2f} "
            f"{r['vg_l2_over_fwd']:6.2f} {r['max_abs_diff']:10.2e}"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="128,512,1024", help="comma-separated square sizes")
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats per measurement")
    ap.add_argument("--by-group", action="store_true",
                    help="also time value-and-grad with respect to subsets of the scene")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",") if s]
    print(f"device: {jax.devices()[0]} ({jax.default_backend()}), jax {jax.__version__}")
    rows = run(sizes, args.repeats)
    print(format_table(rows))
    for r in rows:
        if not r["images_agree"]:
            print(
                f"WARNING: {r['size']}^2 shadows={r['shadows']}: numpy and JAX images differ "
                f"by {r['max_abs_diff']:.3g} at {r['pixels_over_1e3']} pixel(s) (> 1e-3)"
            )
    at512 = [r for r in rows if r["size"] == 512]
    if at512:
        fwd = min(r["fwd_speedup"] for r in at512)
        vg = max(r["vg_over_fwd"] for r in rows)
        l2 = max(r["vg_l2_over_fwd"] for r in rows)
        print(
            f"targets: forward >= 50x numpy at 512^2: {fwd:.1f}x "
            f"({'met' if fwd >= 50 else 'NOT met'}); "
            f"v&g <= 3x forward: {vg:.2f}x for mean(render) "
            f"({'met' if vg <= 3 else 'NOT met'}), {l2:.2f}x for the squared-error loss "
            f"({'met' if l2 <= 3 else 'NOT met'})"
        )
    if args.by_group:
        print(format_groups(run_groups(sizes, args.repeats)))
    return 0 if all(r["images_agree"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
