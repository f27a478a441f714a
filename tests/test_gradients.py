"""Reverse-mode gradients against central finite differences, and finite gradients at the
degenerate configurations the safe primitives exist for (float64 throughout).

The loss is ``sum(image * w)`` for fixed random weights ``w``. Silhouettes and shadow edges
have Dirac derivatives that no finite difference sees, so the checked scenes keep every
pixel on the same object under every perturbation: a camera that sees only a plane, and one
that sees only a sphere filling the whole image; both use ``clamp = False``. For each leaf
the gradient, dotted with a random direction, is compared with the central difference of
the loss along that direction. One scene structure (7 x 5 image, one sphere, one plane, one
light of each kind) serves every check, so the loss and its gradient compile once per set
of render switches.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.extend as jex
import jax.numpy as jnp
import numpy as np
import pytest

import diffphong as dp
from tests import helpers

W, H = 7, 5
KINDS = ("ambient", "point", "directional", "spot")
AMBIENT, POINT, DIRECTIONAL, SPOT = range(4)
WEIGHTS = np.random.default_rng(0).uniform(0.5, 1.5, size=(H, W, 3))


def build(
    *,
    eye,
    target,
    fov_y,
    sphere,
    plane,
    lights,
    up=(0.0, 1.0, 0.0),
    global_ambient=(0.05, 0.04, 0.03),
    **options,
):
    """The shared structure. ``lights`` maps a kind to a dict of that light's fields."""
    cam = dp.Camera(eye, target, up, fov_y, W, H)
    mats = dp.Materials(
        ka=[[0.1, 0.15, 0.2], [0.2, 0.3, 0.4]],
        kd=[[0.6, 0.3, 0.2], [0.5, 0.6, 0.7]],
        ks=[[0.4, 0.5, 0.6], [0.3, 0.4, 0.5]],
        alpha=[20.0, 12.0],
        ke=[[0.02, 0.01, 0.0], [0.01, 0.02, 0.03]],
        names=("sphere", "plane"),
    )
    rows = [lights.get(k, {}) for k in KINDS]

    L = helpers.lights_from_rows(KINDS, rows)
    opts = dict(clamp=False)
    opts.update(options)
    ro = dp.RenderOptions(global_ambient=global_ambient, **opts)
    return dp.Scene(
        cam,
        mats,
        dp.Spheres([sphere[0]], [sphere[1]], [0]),
        dp.Planes([plane], [1]),
        L,
        ro,
    )


# The camera sees only the tilted plane (every ray hits it, well away from grazing); the
# sphere is parked far below it. All lights are above the plane, so l.n > 0 everywhere.
PLANE_EQ = np.array([0.1, -0.05, 1.0, 0.2])
PLANE_SPOT = dict(
    position=[-0.5, 0.3, 2.5],
    direction=[0.3, -0.1, -1.0],
    cutoff=25.0,
    smooth=10.0,
    exponent=2.0,
    ambient=0.05,
    diffuse=4.0,
    specular=3.0,
    attenuation=[0.1, 0.1, 0.3],
)
PLANE_KW = dict(
    eye=[0.3, -0.2, 4.0],
    target=[0.1, 0.05, 0.0],
    fov_y=50.0,
    sphere=([40.0, 40.0, -30.0], 1.0),
    plane=PLANE_EQ,
    lights=dict(
        ambient=dict(ambient=[0.1, 0.2, 0.15]),
        point=dict(
            position=[1.0, 0.5, 2.0],
            ambient=0.05,
            diffuse=[3.0, 2.5, 2.0],
            specular=[2.0, 2.0, 1.5],
            attenuation=[0.3, 0.2, 0.5],
        ),
        directional=dict(direction=[-0.3, 0.2, -1.0], diffuse=0.4, specular=0.3),
        spot=PLANE_SPOT,
    ),
)

# The camera sees only the sphere (it covers the whole image); the plane z = 10 lies behind
# the camera. The spot's fading band crosses the visible cap.
SPHERE_C, SPHERE_R = np.array([0.02, -0.01, 0.05]), 1.0
SPHERE_SPOT = dict(
    position=[0.5, -0.5, 3.0],
    direction=np.array([0.2, 0.0, 1.0]) - np.array([0.5, -0.5, 3.0]),
    cutoff=8.0,
    smooth=6.0,
    exponent=3.0,
    ambient=0.05,
    diffuse=5.0,
    specular=4.0,
    attenuation=[0.2, 0.1, 0.4],
)
SPHERE_KW = dict(
    eye=[0.1, 0.05, 3.0],
    target=[0.0, 0.0, 0.0],
    fov_y=12.0,
    sphere=(SPHERE_C, SPHERE_R),
    plane=[0.0, 0.0, 1.0, -10.0],
    lights=dict(
        ambient=dict(ambient=0.1),
        point=dict(position=[1.0, 1.5, 3.0], ambient=0.05, diffuse=6.0, specular=5.0),
        directional=dict(direction=[-0.5, -0.3, -1.0], diffuse=0.5, specular=0.4),
        spot=SPHERE_SPOT,
    ),
)


def loss(scene, w):
    img = dp.render(scene)
    return jnp.sum(img * w), img


# XLA's LLVM back end spends most of the compile time on optimisation passes that these
# 7 x 5 images do not need: compiling without them is 3x faster (same values to rounding).
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def compiled(fn):
    """``fn(scene, *arrays)`` jit-compiled with FAST_COMPILE, once per scene structure."""
    cache = {}

    def call(scene, *args):
        params, static = eqx.partition(scene, eqx.is_inexact_array)
        leaves, treedef = jax.tree_util.tree_flatten(params)
        key = (treedef, tuple((x.shape, x.dtype) for x in leaves), tuple(a.shape for a in args))
        if key not in cache:

            def f(p, *a):
                return fn(eqx.combine(p, static), *a)

            cache[key] = jax.jit(f).lower(params, *args).compile(compiler_options=FAST_COMPILE)
        return cache[key](params, *args)

    return call


# one program per structure gives the loss (for finite differences), image and gradient
value_and_grad = compiled(eqx.filter_value_and_grad(loss, has_aux=True))


def loss_fn(scene, w):
    return value_and_grad(scene, w)[0][0]


def grad_fn(scene, w):
    return value_and_grad(scene, w)[1]


# ----------------------------------------------------------------------------- numpy side


def unit(x):
    x = np.asarray(x, float)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def pixel_dirs(eye, target, up, fov_y):
    """SPEC section 1 written out: unit pixel-centre directions, shape (H, W, 3)."""
    f = unit(np.subtract(target, eye))
    r = unit(np.cross(f, up))
    u = np.cross(r, f)
    t = np.tan(np.radians(fov_y) / 2)
    j, i = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    x = (2 * j / W - 1) * t * W / H
    y = (1 - 2 * i / H) * t
    return unit(x[..., None] * r + y[..., None] * u + f)


def spot_cosines(points, spot):
    """-l.s at every point for a spot light, with the band's two cosines."""
    lv = unit(np.asarray(spot["position"]) - points)
    cos_t = -(lv @ unit(spot["direction"]))
    lo = np.cos(np.radians(spot["cutoff"]))
    hi = np.cos(np.radians(spot["cutoff"] - spot["smooth"]))
    return cos_t, lo, hi


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module", params=["plane", "sphere"])
def setup(request):
    kw = PLANE_KW if request.param == "plane" else SPHERE_KW
    scene = build(**kw)
    w = jnp.asarray(WEIGHTS)
    return request.param, scene, w, grad_fn(scene, w)


def test_setups_are_free_of_edges():
    """Every pixel sees the intended object, with l.n > 0 for every light, and the spot's
    fading band falls on some pixels (so its cone really is differentiated)."""
    for kw, oid in [(PLANE_KW, 1), (SPHERE_KW, 0)]:
        aux = dp.render_aux(build(**kw))
        np.testing.assert_array_equal(np.asarray(aux.object_id), oid)
        d = pixel_dirs(kw["eye"], kw["target"], (0.0, 1.0, 0.0), kw["fov_y"])
        if oid == 1:
            n_abc = PLANE_EQ[:3]
            t = -(np.dot(kw["eye"], n_abc) + PLANE_EQ[3]) / (d @ n_abc)
            p = np.asarray(kw["eye"]) + t[..., None] * d
            n = np.broadcast_to(unit(n_abc), p.shape)
        else:
            oc = np.asarray(kw["eye"]) - SPHERE_C
            b = d @ oc
            disc = b * b - (oc @ oc - SPHERE_R**2)
            assert disc.min() > 0.1  # far from grazing
            t = -b - np.sqrt(disc)
            p = np.asarray(kw["eye"]) + t[..., None] * d
            n = unit(p - SPHERE_C)
        np.testing.assert_allclose(np.asarray(aux.depth), t, rtol=1e-10)
        lights = kw["lights"]
        for key in ("point", "spot"):
            assert (
                np.einsum("hwk,hwk->hw", unit(np.asarray(lights[key]["position"]) - p), n).min() > 0
            )
        assert (n @ -unit(lights["directional"]["direction"])).min() > 0
        cos_t, lo, hi = spot_cosines(p, lights["spot"])
        assert np.any((cos_t > lo) & (cos_t < hi)), "no pixel in the spot's band"
        assert np.any(cos_t >= hi), "no pixel fully inside the spot"


LEAVES = {
    "materials.ka": lambda s: s.materials.ka,
    "materials.kd": lambda s: s.materials.kd,
    "materials.ks": lambda s: s.materials.ks,
    "materials.alpha": lambda s: s.materials.alpha,
    "materials.ke": lambda s: s.materials.ke,
    "lights.position(point)": (lambda s: s.lights.position, POINT),
    "lights.position(spot)": (lambda s: s.lights.position, SPOT),
    "lights.direction(spot)": (lambda s: s.lights.direction, SPOT),
    "lights.direction(directional)": (lambda s: s.lights.direction, DIRECTIONAL),
    "lights.ambient": lambda s: s.lights.ambient,
    "lights.diffuse": lambda s: s.lights.diffuse,
    "lights.specular": lambda s: s.lights.specular,
    "lights.attenuation(point)": (lambda s: s.lights.attenuation, POINT),
    "lights.attenuation(spot)": (lambda s: s.lights.attenuation, SPOT),
    "lights.cutoff(spot)": (lambda s: s.lights.cutoff, SPOT),
    "lights.smooth(spot)": (lambda s: s.lights.smooth, SPOT),
    "lights.exponent(spot)": (lambda s: s.lights.exponent, SPOT),
    "spheres.center": lambda s: s.spheres.center,
    "spheres.radius": lambda s: s.spheres.radius,
    "planes.equation": lambda s: s.planes.equation,
    "camera.eye": lambda s: s.camera.eye,
    "camera.target": lambda s: s.camera.target,
    "camera.up": lambda s: s.camera.up,
    "camera.fov_y": lambda s: s.camera.fov_y,
    "render.global_ambient": lambda s: s.options.global_ambient,
}
# leaves that cannot change the image of a setup (hidden object): their gradient must be 0
INERT = {
    "plane": {"spheres.center", "spheres.radius"},
    "sphere": {"planes.equation"},
}


def directional_check(scene, w, grad, where, row=None, seed=0, h=1e-6):
    """(gradient . t, central difference along t) for a random direction t of one leaf."""
    x = np.asarray(where(scene))
    t = np.random.default_rng(seed).normal(size=x.shape)
    if row is not None:  # perturb one light's row only
        mask = np.zeros(x.shape[:1] + (1,) * (x.ndim - 1))
        mask[row] = 1.0
        t = t * mask

    def at(eps):
        return float(loss_fn(eqx.tree_at(where, scene, jnp.asarray(x + eps * t)), w))

    fd = (at(h) - at(-h)) / (2 * h)
    return float(np.sum(np.asarray(where(grad)) * t)), fd


@pytest.mark.parametrize("name", list(LEAVES))
def test_gradient_matches_finite_difference(setup, name):
    kind, scene, w, grad = setup
    spec = LEAVES[name]
    where, row = spec if isinstance(spec, tuple) else (spec, None)
    analytic, fd = directional_check(scene, w, grad, where, row)
    assert np.isfinite(analytic)
    if name in INERT[kind]:
        assert analytic == 0.0 and abs(fd) < 1e-8
        return
    assert abs(fd) > 1e-6, f"{name} does not change the loss: the check would be empty"
    np.testing.assert_allclose(analytic, fd, rtol=2e-6, atol=1e-8)


def whole_direction_check(scene, w, grad, seed, h=1e-6):
    """Gradient . t against the central difference along a random t over all float leaves."""
    params, static = eqx.partition(scene, eqx.is_inexact_array)
    rng = np.random.default_rng(seed)
    leaves, treedef = jax.tree_util.tree_flatten(params)
    ts = [rng.normal(size=np.shape(x)) for x in leaves]
    tangent = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(t) for t in ts])

    def at(eps):
        moved = jax.tree_util.tree_map(lambda x, t: x + eps * t, params, tangent)
        return float(loss_fn(eqx.combine(moved, static), w))

    fd = (at(h) - at(-h)) / (2 * h)
    g_leaves = jax.tree_util.tree_leaves(eqx.filter(grad, eqx.is_inexact_array))
    analytic = sum(float(np.sum(np.asarray(g) * t)) for g, t in zip(g_leaves, ts))
    return analytic, fd


def test_gradient_all_leaves_at_once(setup):
    _, scene, w, grad = setup
    analytic, fd = whole_direction_check(scene, w, grad, seed=1)
    np.testing.assert_allclose(analytic, fd, rtol=2e-6)


@pytest.mark.parametrize("kw", [PLANE_KW, SPHERE_KW], ids=["plane", "sphere"])
def test_gradient_blinn_phong(kw):
    scene = build(model="blinn-phong", **kw)
    w = jnp.asarray(WEIGHTS)
    analytic, fd = whole_direction_check(scene, w, grad_fn(scene, w), seed=2)
    np.testing.assert_allclose(analytic, fd, rtol=2e-6)


# Shadows: the plane setup with a sphere and the point light moved behind the camera (out of
# its sight, the sphere between the light and the plane), so that the sphere's shadow falls
# on some of the plane's pixels, every pixel well inside or outside it.
SHADOW_C, SHADOW_R, SHADOW_LIGHT = np.array([0.1, 0.1, 5.5]), 0.2, np.array([0.2, 0.0, 7.0])
SHADOW_KW = dict(PLANE_KW, sphere=(SHADOW_C, SHADOW_R),
                 lights=dict(PLANE_KW["lights"],
                             point=dict(PLANE_KW["lights"]["point"], position=SHADOW_LIGHT)))


def _segment_clearance(p, to, c, r, ray=False):
    """Distance of the segments ``p -> to`` (or rays ``p + s to``, s >= 0) from ``c``,
    less ``r``: < 0 where the sphere blocks them."""
    s = np.einsum("...k,...k->...", c - p, to)
    s = np.maximum(s, 0.0) if ray else np.clip(s / np.einsum("...k,...k->...", to, to), 0, 1)
    return np.linalg.norm(p + s[..., None] * to - c, axis=-1) - r


def test_gradient_with_shadows_matches_finite_difference():
    # Which pixels are in the sphere's shadow, by segment geometry in numpy: four of the
    # point light's (none of the directional light's; the spot light is nearer the plane
    # than the sphere), and no pixel within 0.05 of the shadow's edge, so no finite
    # difference crosses it.
    kw = SHADOW_KW
    d = pixel_dirs(kw["eye"], kw["target"], (0.0, 1.0, 0.0), kw["fov_y"])
    t = -(np.dot(kw["eye"], PLANE_EQ[:3]) + PLANE_EQ[3]) / (d @ PLANE_EQ[:3])
    p = np.asarray(kw["eye"]) + t[..., None] * d
    point = _segment_clearance(p, SHADOW_LIGHT - p, SHADOW_C, SHADOW_R)
    sun = _segment_clearance(p, -unit(kw["lights"]["directional"]["direction"]), SHADOW_C,
                             SHADOW_R, ray=True)
    assert (point < 0).sum() == 4 and (sun < 0).sum() == 0
    assert min(np.abs(point).min(), np.abs(sun).min()) > 0.05
    scene = build(shadows=True, **kw)
    w = jnp.asarray(WEIGHTS)
    value, grad = value_and_grad(scene, w)
    # the shadow is where numpy puts it: only the shadowed pixels lose light
    unshadowed = np.asarray(value_and_grad(build(**kw), w)[0][1])
    darker = np.asarray(value[1]) < unshadowed - 1e-6
    np.testing.assert_array_equal(darker.any(axis=-1), point < 0)
    # the sphere changes the image only by its shadow's edge: no interior derivative
    assert np.all(np.asarray(grad.spheres.center) == 0) and np.all(grad.spheres.radius == 0)
    analytic, fd = whole_direction_check(scene, w, grad, seed=3)
    np.testing.assert_allclose(analytic, fd, rtol=2e-6)


# ----------------------------------------------------------------------------- degenerate


# The downward camera: the centre pixel (2, 3) looks straight down -z onto the origin.
DOWN_KW = dict(
    eye=[0.0, 0.0, 4.0],
    target=[0.0, 0.0, 0.0],
    fov_y=60.0,
    sphere=([40.0, 40.0, -30.0], 1.0),
    plane=[0.0, 0.0, 1.0, 0.0],
    lights=dict(
        ambient=dict(ambient=0.1),
        point=dict(position=[1.0, 0.5, 2.0], ambient=0.05, diffuse=3.0, specular=2.0),
        directional=dict(direction=[-0.3, 0.2, -1.0], diffuse=0.4, specular=0.3),
        spot=dict(
            position=[-0.5, 0.3, 2.5],
            direction=[0.3, -0.1, -1.0],
            cutoff=25.0,
            smooth=10.0,
            exponent=2.0,
            diffuse=4.0,
            specular=3.0,
        ),
    ),
)


def down(**changes):
    """DOWN_KW with changes; ``point=dict(...)`` (etc.) updates one light's fields."""
    kw = dict(DOWN_KW)
    lights = {k: dict(v) for k, v in DOWN_KW["lights"].items()}
    for k in KINDS:
        if k in changes:
            lights[k].update(changes.pop(k))
    kw.update(changes)
    kw["lights"] = lights
    return kw


def assert_finite_gradient(scene, w=None):
    w = jnp.asarray(WEIGHTS) if w is None else w
    (_, img), grad = value_and_grad(scene, w)
    img = np.asarray(img)
    assert np.all(np.isfinite(img))
    for path, leaf in jax.tree_util.tree_leaves_with_path(eqx.filter(grad, eqx.is_array)):
        assert np.all(np.isfinite(np.asarray(leaf))), jax.tree_util.keystr(path)
    return img, grad


DEGENERATE = {
    # the centre ray (0, 0, -1) is tangent to the sphere at (0, 0, 2): discriminant 0
    "grazing sphere": down(sphere=([1.0, 0.0, 2.0], 1.0)),
    "nearly grazing, hit": down(sphere=([1.0, 0.0, 2.0], 1.0 + 1e-9)),
    "nearly grazing, miss": down(sphere=([1.0, 0.0, 2.0], 1.0 - 1e-9)),
    # the centre row of rays runs parallel to the plane y = 0
    "grazing plane": down(plane=[0.0, 1.0, 0.0, 0.0]),
    # lights in the plane of the surface: l.n = 0 exactly
    "grazing light": down(
        point=dict(position=[3.0, 0.0, 0.0]),
        spot=dict(position=[-3.0, 0.0, 0.0], direction=[1.0, 0.0, 0.0]),
        directional=dict(direction=[1.0, 0.0, 0.0]),
    ),
    "light behind the surface": down(
        point=dict(position=[0.2, 0.1, -1.0]),
        spot=dict(position=[0.0, 0.0, -2.0], direction=[0.0, 0.0, 1.0]),
        directional=dict(direction=[0.0, 0.0, 1.0]),
    ),
    # r.v < 0 at some pixels, > 0 at others, with shininess below 1
    "r.v <= 0, alpha < 1": down(point=dict(position=[12.0, 0.0, 0.5])),
    # the centre pixel's surface point is exactly at the light (q = 0, l = 0)
    "point at the light": down(
        point=dict(position=[0.0, 0.0, 0.0], attenuation=[0.0, 0.0, 1.0]),
        spot=dict(position=[0.0, 0.0, 0.0]),
    ),
    "point at the light, a > 0": down(
        point=dict(position=[0.0, 0.0, 0.0], attenuation=[0.5, 0.0, 1.0])
    ),
    "zero-length directions": down(
        directional=dict(direction=[0.0, 0.0, 0.0]),
        spot=dict(direction=[0.0, 0.0, 0.0]),
    ),
    "zero-length spot direction, hard edge": down(
        spot=dict(direction=[0.0, 0.0, 0.0], smooth=0.0, exponent=0.0)
    ),
    "spot smooth >= cutoff": down(spot=dict(cutoff=20.0, smooth=25.0)),
    "spot cutoff 90": down(spot=dict(cutoff=90.0, smooth=0.0, exponent=0.5)),
    "light at the eye": down(point=dict(position=[0.0, 0.0, 4.0])),
    "camera inside the sphere": down(sphere=([0.0, 0.0, 4.0], 1.0)),
}


@pytest.mark.parametrize("name", list(DEGENERATE))
@pytest.mark.parametrize("alpha", [12.0, 0.3, 0.01])
def test_gradient_finite_at_degenerate_configurations(name, alpha):
    scene = build(**DEGENERATE[name])
    scene = eqx.tree_at(lambda s: s.materials.alpha, scene, jnp.full((2,), alpha))
    assert_finite_gradient(scene)
    if alpha == 12.0:
        assert_finite_gradient(scene.replace_options(model="blinn-phong"))


def test_r_dot_v_changes_sign():
    """The "r.v <= 0" configuration really has r.v of both signs (with l.n > 0)."""
    kw = DEGENERATE["r.v <= 0, alpha < 1"]
    d = pixel_dirs(kw["eye"], kw["target"], (0.0, 1.0, 0.0), kw["fov_y"])
    p = np.asarray(kw["eye"]) + (-kw["eye"][2] / d[..., 2])[..., None] * d
    n = np.array([0.0, 0.0, 1.0])
    lv = unit(np.asarray(kw["lights"]["point"]["position"]) - p)
    ln = lv @ n
    rv = np.einsum("hwk,hwk->hw", 2 * ln[..., None] * n - lv, -d)
    assert ln.min() > 0 and rv.min() < 0 < rv.max()


def test_light_behind_surface_has_no_direct_gradient():
    scene = build(**DEGENERATE["light behind the surface"])
    _, grad = assert_finite_gradient(scene)
    np.testing.assert_array_equal(np.asarray(grad.lights.position), 0.0)
    np.testing.assert_array_equal(np.asarray(grad.lights.direction), 0.0)
    np.testing.assert_array_equal(np.asarray(grad.materials.kd), 0.0)
    np.testing.assert_array_equal(np.asarray(grad.materials.ks), 0.0)
    assert np.all(np.asarray(grad.materials.ka)[1] > 0)


def test_saturated_pixels_have_zero_gradient():
    scene = build(clamp=True, **down(point=dict(position=[0.0, 0.0, 0.5], diffuse=1e3)))
    img, grad = assert_finite_gradient(scene)
    assert np.all(img == 1.0)  # every pixel saturated in every channel
    for leaf in jax.tree_util.tree_leaves(eqx.filter(grad, eqx.is_inexact_array)):
        np.testing.assert_array_equal(np.asarray(leaf), 0.0)
    # partly saturated: gradients still finite and those of unsaturated pixels survive
    scene = build(clamp=True, **down(point=dict(position=[0.0, 0.0, 1.0], diffuse=3.0)))
    img, grad = assert_finite_gradient(scene)
    assert np.any(img == 1.0) and np.any(img < 1.0)
    assert np.abs(np.asarray(grad.materials.kd)[1]).max() > 0


# ----------------------------------------------------------------------------- blocks of rows


@pytest.mark.parametrize("samples, forward_in_blocks", [(1, False), (2, True)])
def test_render_in_blocks_matches_the_one_piece_render(example_scene, monkeypatch, samples,
                                                       forward_in_blocks):
    # Large images are differentiated (and from FORWARD_TILE_RAYS rays also rendered) in
    # blocks of rows. Forced here on a 48 x 36 image: 5 rows per block at 240 rays (one
    # sample), 8 blocks = 40 rows, so the last block runs past the image and is cut off.
    # Image, loss and gradient through render; the JVP through render_planes (the fitting
    # residual's forward-mode path).
    from diffphong import _render as R

    scene = example_scene.replace_options(samples=samples)
    w = jnp.asarray(np.random.default_rng(3).normal(size=(36, 48, 3)))
    params, static = eqx.partition(scene, eqx.is_inexact_array)

    rng = np.random.default_rng(4)
    t = jax.tree_util.tree_map(lambda x: jnp.asarray(rng.normal(size=x.shape)), params)

    def programs():  # traced afresh: the block sizes are read at trace time
        def img(p):
            return R.render_nojit(eqx.combine(p, static))

        def planes(p):  # the fitting residual's view of the image
            return jnp.stack(R.render_planes(eqx.combine(p, static)), axis=-1)

        def run(p):
            return (img(p), jax.value_and_grad(lambda q: jnp.sum(img(q) * w))(p),
                    jax.jvp(planes, (p,), (t,))[1])

        return jax.jit(run).lower(params).compile(compiler_options=FAST_COMPILE)(params)

    one_image, (one_loss, one_grad), one_tan = programs()
    monkeypatch.setattr(R, "TILE_RAYS", 240 * samples * samples)
    monkeypatch.setattr(R, "FORWARD_TILE_RAYS", 0 if forward_in_blocks else 1 << 30)
    assert R.row_tiles(scene.camera, samples) == (5, 8)
    image, (loss_b, grad_b), tan_b = programs()
    np.testing.assert_allclose(image, one_image, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(loss_b, one_loss, rtol=1e-12)
    np.testing.assert_allclose(tan_b, one_tan, rtol=1e-10, atol=1e-12)
    for a, b in zip(jax.tree_util.tree_leaves(grad_b), jax.tree_util.tree_leaves(one_grad)):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
    assert any(np.any(np.asarray(g) != 0) for g in jax.tree_util.tree_leaves(grad_b))


def _loop_constants_from(jaxpr, depends):
    """The constants of each ``scan`` in ``jaxpr`` (recursing into nested ``jit`` calls),
    one list per loop of ``(aval, depends on the inputs)`` pairs; ``depends``: one flag
    per input of ``jaxpr``."""
    dep = {v for v, d in zip(jaxpr.invars, depends) if d}
    found = []
    for e in jaxpr.eqns:
        flags = [isinstance(v, jex.core.Var) and v in dep for v in e.invars]
        if e.primitive.name == "scan":
            found.append([(v.aval, f) for v, f in
                          zip(e.invars[:e.params["num_consts"]], flags)])
        elif e.primitive.name in ("jit", "pjit"):
            found += _loop_constants_from(e.params["jaxpr"].jaxpr, flags)
        if any(flags):
            dep.update(e.outvars)
    return found


def test_no_scene_value_enters_the_blocks_loop_as_a_block_sized_constant(example_scene,
                                                                         monkeypatch):
    # When JAX splits a differentiated lax.map into its primal and derivative loops, it
    # computes everything that depends on the loop body's constants alone outside the
    # loop; block-sized broadcasts of scene values (a material's kd selected per point)
    # then become arrays each block reads from memory (the primal loop ran at 2.4x the
    # forward render). The scene enters the loop as per-block data instead, so no
    # constant of any loop in the value-and-grad is block-sized and computed from it.
    from diffphong import _render as R

    monkeypatch.setattr(R, "TILE_RAYS", 240)
    scene = example_scene.replace_options(samples=1)
    rows, n = R.row_tiles(scene.camera, 1)
    assert n > 1
    params, static = eqx.partition(scene, eqx.is_inexact_array)
    loss = lambda p: jnp.mean(R.render_nojit(eqx.combine(p, static)))  # noqa: E731
    closed = jax.make_jaxpr(jax.value_and_grad(loss))(params)
    loops = _loop_constants_from(closed.jaxpr, [True] * len(closed.jaxpr.invars))
    assert len(loops) >= 2  # the primal loop and the derivative loop
    block = rows * scene.camera.width
    from_scene = [a for consts in loops for a, d in consts if d and np.prod(a.shape) >= block]
    assert from_scene == []


def _conds(jaxpr) -> int:
    """The number of ``cond`` operations in ``jaxpr``, nested programs included."""
    return helpers.primitive_counts(jaxpr)["cond"]


def test_shadow_masks_are_stored_in_derivatives_of_render_only():
    # Differentiated through the shadow rays, each light's shadow mask is stored once
    # (materialise: one conditional more per shadowed light, here the point, spot and
    # directional lights) instead of XLA fusing the shadow test into every loop that reads
    # it. The plain render keeps it fused, and the fitting residual's render_planes
    # (several JVPs in one program, which would each get their own copy) does not store it.
    from diffphong import _render as R

    counts = {}
    for shadows in (False, True):
        params, static = eqx.partition(build(shadows=shadows, **PLANE_KW), eqx.is_inexact_array)
        t = jax.tree_util.tree_map(jnp.ones_like, params)
        render = lambda p: jnp.mean(R.render_nojit(eqx.combine(p, static)))  # noqa: E731
        planes = lambda p: jnp.mean(jnp.stack(R.render_planes(eqx.combine(p, static))))  # noqa: E731
        programs = {"render": render, "render v&g": jax.value_and_grad(render),
                    "render jvp": lambda p, f=render: jax.jvp(f, (p,), (t,)),
                    "planes v&g": jax.value_and_grad(planes),
                    "planes jvp": lambda p, f=planes: jax.jvp(f, (p,), (t,))}
        counts[shadows] = {k: _conds(jax.make_jaxpr(f)(params).jaxpr) for k, f in programs.items()}
    added = {k: counts[True][k] - counts[False][k] for k in counts[True]}
    assert added == {"render": 0, "render v&g": 3, "render jvp": 3, "planes v&g": 0,
                     "planes jvp": 0}


def test_inv_sqrt_value_and_derivative_against_the_closed_form():
    # d/dx x^(-1/2) = -x^(-3/2) / 2 above the floor; 0 and derivative 0 at or below it.
    from diffphong._safe import TINY, inv_sqrt

    xs = np.array([1e-6, 0.04, 0.5, 4.0, 1e6])
    values, grads = jax.vmap(jax.value_and_grad(inv_sqrt))(jnp.asarray(xs))
    np.testing.assert_allclose(values, xs ** -0.5, rtol=1e-14)
    np.testing.assert_allclose(grads, -0.5 * xs ** -1.5, rtol=1e-14)
    _, tangents = jax.jvp(inv_sqrt, (jnp.asarray(xs),), (jnp.full(5, 2.0),))
    np.testing.assert_allclose(tangents, -xs ** -1.5, rtol=1e-14)
    for x in (0.0, TINY * TINY, -1.0):
        value, grad = jax.value_and_grad(inv_sqrt)(x)
        assert float(value) == 0.0 and float(grad) == 0.0


def test_hit_distance_derivative_matches_finite_differences_for_arbitrary_rays():
    # dp.intersect with non-unit directions (normalised inside), rays hitting the
    # sphere from outside and from inside, the plane, and missing everything (t = 0 there,
    # derivative 0); every input moved at once: origin, direction, centre, radius, plane.
    spheres = dp.Spheres([[0.0, 0.0, 0.0]], [1.0], [0])
    planes = dp.Planes([[0.0, 1.0, 0.0, 2.0]], [0])
    origin = jnp.array([[0.2, 0.1, 5.0], [0.1, -0.2, 0.3], [0.0, 0.0, 5.0], [0.0, 0.0, 5.0]])
    direction = jnp.array([[0.0, 0.0, -2.5], [0.3, 0.1, -0.7], [0.0, -1.5, -0.4],
                           [0.0, 3.0, 0.1]])
    rng = np.random.default_rng(3)
    dirs = [jnp.asarray(rng.normal(size=np.shape(x))) for x in
            (origin, direction, spheres.center, spheres.radius, planes.equation)]

    def t_of(h):
        o, d, c, r, e = (x + h * dx for x, dx in zip(
            (origin, direction, spheres.center, spheres.radius, planes.equation), dirs))
        return dp.intersect(o, d, dp.Spheres(c, r, [0]), dp.Planes(e, [0])).t

    hit = dp.intersect(origin, direction, spheres, planes)
    np.testing.assert_array_equal(np.asarray(hit.object_id), [0, 0, 1, -1])
    # t is the distance along the ray whatever |direction| (it had been t / 2.5 here):
    # from (0.2, 0.1, 5) along -z to the unit sphere, 5 - sqrt(1 - 0.2^2 - 0.1^2)
    assert float(hit.t[0]) == pytest.approx(5 - np.sqrt(0.95), rel=1e-12)
    # a zero direction goes nowhere, also from inside the sphere (it had hit at t = 1)
    none = dp.intersect(jnp.zeros(3), jnp.zeros(3), spheres, planes)
    assert not bool(none.hit) and int(none.object_id) == -1 and float(none.t) == 0.0
    _, tangent = jax.jvp(t_of, (0.0,), (1.0,))
    eps = 1e-6
    fd = (t_of(eps) - t_of(-eps)) / (2 * eps)
    np.testing.assert_allclose(np.asarray(tangent), np.asarray(fd), rtol=1e-7, atol=1e-9)
    assert float(tangent[3]) == 0.0
    grad = jax.grad(lambda h: jnp.sum(t_of(h)))(0.0)
    np.testing.assert_allclose(float(grad), float(jnp.sum(fd)), rtol=1e-7)


# ----------------------------------------------------------------------------- float32 rounding


def _jvp_all_leaves(scene, seed=0):
    """The image's JVP along a random tangent of every float leaf (one program per structure)."""
    params, static = eqx.partition(scene, eqx.is_inexact_array)
    leaves, treedef = jax.tree_util.tree_flatten(params)
    rng = np.random.default_rng(seed)
    t = jax.tree_util.tree_unflatten(
        treedef, [jnp.asarray(rng.normal(size=np.shape(x)), x.dtype) for x in leaves])
    return _render_jvp(params, t, static)


@eqx.filter_jit
def _render_jvp(params, t, static):
    return jax.jvp(lambda p: dp.render(eqx.combine(p, static)), (params,), (t,))


def test_tiny_sphere_is_finite_in_float32():
    """A sphere of radius 1.1e-6 (scene files accept radii above 1e-6) hit by the centre
    ray at |p| = 2: the hit point's float32 rounding (~1e-7) is ~10 % of the radius, so
    (p - c) / r is up to ~1.1 long (README: not normalised, which cost 1.3-1.5x of the
    forward render at 512^2), l.n and r.v exceed 1, and (r.v)^1e4 had been inf (image and
    every derivative non-finite). The cosine's cap at 1 keeps S <= 1."""
    scene = build(**down(sphere=([0.0, 0.0, 2.0], 1.1e-6))).astype(jnp.float32)
    scene = eqx.tree_at(lambda s: s.materials.alpha, scene, jnp.full((2,), 1e4, jnp.float32))
    aux = dp.render_aux(scene)
    on = np.asarray(aux.object_id) == 0
    assert on.sum() >= 1
    assert np.linalg.norm(np.asarray(aux.normal), axis=-1)[on].max() > 1.01  # (the setting)
    assert_finite_gradient(scene, jnp.asarray(WEIGHTS, jnp.float32))
    img, dimg = _jvp_all_leaves(scene)
    assert np.all(np.isfinite(np.asarray(img))) and np.all(np.isfinite(np.asarray(dimg)))


def _mirror_scenes():
    """Planes seen head-on from a point light at the eye (specular only, unattenuated,
    ks = Ls = 1), in float32: the centre pixels are mirror-aligned, r.v = 1 up to rounding."""
    rng = np.random.default_rng(1)
    for _ in range(24):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        eye = list(n * rng.uniform(1, 5))
        scene = build(eye=eye, target=[0.0, 0.0, 0.0], up=(0.3, 0.7, 0.1), fov_y=1.0,
                      sphere=([40.0, 40.0, 40.0], 1.0), plane=[*n, 0.0], global_ambient=0.0,
                      lights=dict(point=dict(position=eye, specular=1.0,
                                             attenuation=[1.0, 0.0, 0.0])))
        for f, v in [("ka", 0.0), ("kd", 0.0), ("ks", 1.0), ("ke", 0.0)]:
            scene = eqx.tree_at(lambda s, f=f: getattr(s.materials, f), scene,
                                jnp.full((2, 3), v))
        yield scene.astype(jnp.float32)


@pytest.mark.parametrize("model", ["phong", "blinn-phong"])
def test_specular_lobe_is_at_most_one_at_huge_shininess_in_float32(model):
    """S = max(r.v, 0)^alpha <= 1: r.v's rounding above 1 (1 + 1e-7) had been raised to
    the power: at alpha = 1e8 a highlight of 1e10 (one light of unit specular colour), at
    1e12 inf with NaN gradients, and at 1e30 NaN JVPs where exp(alpha log b) underflows
    (0 times an overflowed tangent)."""
    w = jnp.asarray(WEIGHTS, jnp.float32)
    for scene in _mirror_scenes():
        scene = scene.replace_options(model=model)
        for alpha in (1e4, 1e8, 1e12, 1e30):
            s = eqx.tree_at(lambda s: s.materials.alpha, scene,
                            jnp.full((2,), alpha, jnp.float32))
            img, _ = assert_finite_gradient(s, w)
            assert img.max() <= 1.0 + 1e-6, (alpha, img.max())
            _, dimg = _jvp_all_leaves(s)
            assert np.all(np.isfinite(np.asarray(dimg))), alpha


@pytest.mark.parametrize("smooth", [1e-11, 1e-12, 1e-15])
def test_spot_with_a_very_narrow_smooth_band_is_the_hard_edged_spot(smooth):
    """smooth -> 0+ tends to the hard cone. The smoothstep's band cos(cutoff - smooth) -
    cos(cutoff) had gone through safe_div, which reads a denominator below 1e-12 as 0: in
    float64, smooth <= ~6e-11 degrees (cutoff 25) gave t = 0 at every point, and the spot
    lit nothing."""
    spot = dict(cutoff=25.0, exponent=0.0, position=[0.0, 0.0, 2.0],
                direction=[0.0, 0.0, -1.0], diffuse=1.0, specular=1.0, ambient=0.0)
    hard = build(**down(spot=dict(spot, smooth=0.0)))
    soft = build(**down(spot=dict(spot, smooth=smooth)))
    lit = np.asarray(value_and_grad(hard, jnp.asarray(WEIGHTS))[0][1])
    img, _ = assert_finite_gradient(soft)
    no_spot = build(**down(spot=dict(spot, diffuse=0.0, specular=0.0)))
    dark = np.asarray(value_and_grad(no_spot, jnp.asarray(WEIGHTS))[0][1])
    assert np.any(lit > dark + 1e-3)  # the hard spot lights some pixels
    np.testing.assert_allclose(img, lit, rtol=1e-12, atol=1e-12)


def test_gradient_finite_for_a_point_next_to_a_bright_light_in_float32():
    """A point light 1.4e-12 from the centre pixel's point (the origin, exactly
    representable), diffuse 3e7, unclamped: the reverse pass of 1 / sqrt(|p - light|^2)
    multiplies by |p - light|^-3 ~ 3.5e35 and had overflowed in float32 (light position's
    gradient -inf and NaN) where the true gradient is ~1e27. The float32 gradient now
    matches float64's."""
    kw = down(point=dict(position=[1e-12, 0.0, 1e-12], diffuse=3e7, specular=0.0))
    scene64 = build(**kw)
    scene = scene64.astype(jnp.float32)
    _, grad = assert_finite_gradient(scene, jnp.asarray(WEIGHTS, jnp.float32))
    _, grad64 = value_and_grad(scene64, jnp.asarray(WEIGHTS))
    g, g64 = (np.asarray(x.lights.position)[POINT] for x in (grad, grad64))
    assert np.abs(g64).max() > 1e26  # (the setting: a huge but finite derivative)
    np.testing.assert_allclose(g[[0, 2]], g64[[0, 2]], rtol=1e-3)


@pytest.mark.parametrize("attenuation", [[0.0, 0.0, 1e38], [0.0, 1e38, 1e38],
                                         [3e38, 3e38, 0.0],
                                         # (a finite sum ~1e38: b's tangent times the
                                         # light's term had overflowed, NaN tangents)
                                         [0.0, 1e38, 0.0],
                                         # (2 c overflows: inf * 0 in the rule)
                                         [0.0, 0.0, 2e38], [0.0, 0.0, 3e38]])
def test_gradient_finite_where_the_attenuation_overflows_in_float32(attenuation):
    """Attenuation coefficients near float32's largest number (valid in a scene file):
    a + b q + c q^2 overflows to inf (c q already for c = 1e38, q > 3.4), which had made
    0 * inf in the reverse pass and NaN tangents; the light then adds ~nothing."""
    kw = down(point=dict(attenuation=attenuation))
    scene = build(**kw).astype(jnp.float32)
    img, _ = assert_finite_gradient(scene, jnp.asarray(WEIGHTS, jnp.float32))
    _, dimg = _jvp_all_leaves(scene)
    assert np.all(np.isfinite(np.asarray(dimg)))
    dark = build(**down(point=dict(ambient=0.05, diffuse=0.0, specular=0.0)))
    np.testing.assert_allclose(img, np.asarray(dp.render(dark.astype(jnp.float32))),
                               atol=1e-6)
