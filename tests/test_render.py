"""Rendered values against hand computations of SPEC sections 1-4.

Expected values are derived here with numpy from the SPEC formulas, never through the
renderer's own helpers. Most checks use one scene *structure* (a 7 x 5 image, one sphere,
one plane, one light of each kind, materials "sphere" and "plane") and change only leaf
values, so that ``dp.render`` compiles once per set of render switches.

The standard setup: the camera at (0, 0, 4) looks straight down -z at the plane z = 0, so
the centre pixel (row 2, column 3) hits the origin, where n = v = (0, 0, 1). The sphere is
parked below the plane, out of sight and out of every shadow ray, unless a test moves it.
"""

from __future__ import annotations

import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import diffphong as dp
from tests import helpers

W, H = 7, 5
CI, CJ = 2, 3  # the centre pixel
EYE = np.array([0.0, 0.0, 4.0])
KINDS = ("ambient", "point", "directional", "spot")
PLANE_MAT = dict(ka=[0.2, 0.3, 0.4], kd=[0.5, 0.6, 0.7], ks=[0.3, 0.2, 0.1], alpha=10.0, ke=0.0)
SPHERE_MAT = dict(ka=0.1, kd=[0.4, 0.4, 0.2], ks=0.5, alpha=20.0, ke=0.0)
HIDDEN_SPHERE = ([40.0, 40.0, -20.0], 1.0)


# ----------------------------------------------------------------------------- numpy side


def unit(x):
    x = np.asarray(x, dtype=np.float64)
    return x / np.linalg.norm(x)


def pixel_dir(eye, target, up, fov_y, width, height, i, j, sx=0.5, sy=0.5):
    """SPEC section 1, written out: the unit ray direction through (i, j) + (sx, sy)."""
    f = unit(np.subtract(target, eye))
    r = unit(np.cross(f, up))
    u = np.cross(r, f)
    t = np.tan(np.radians(fov_y) / 2)
    x = (2 * (j + sx) / width - 1) * t * width / height
    y = (1 - 2 * (i + sy) / height) * t
    return unit(x * r + y * u + f)


def std_dir(i, j, eye=EYE, target=(0.0, 0.0, 0.0)):
    return pixel_dir(eye, target, (0.0, 1.0, 0.0), 60.0, W, H, i, j)


def plane_hit(eye, d):
    """Where the ray eye + t d meets z = 0."""
    t = -eye[2] / d[2]
    return eye + t * d


def bracket(lv, n, v, kd, Ld, ks, Ls, alpha, model="phong"):
    """kd Ld max(l.n, 0) + ks Ls S for unit l, n, v (SPEC section 4)."""
    ln = float(np.dot(lv, n))
    if ln <= 0:
        return np.zeros(3)
    if model == "phong":
        r = 2 * ln * n - lv
        s = max(float(np.dot(r, v)), 0.0) ** alpha
    else:
        h = unit(lv + v)
        s = max(float(np.dot(n, h)), 0.0) ** alpha
    return np.asarray(kd) * Ld * ln + np.asarray(ks) * Ls * s


def rgb(x):
    return np.broadcast_to(np.asarray(x, dtype=np.float64), (3,)).copy()


PKA, PKD, PKS = (rgb(PLANE_MAT[k]) for k in ("ka", "kd", "ks"))
PALPHA = PLANE_MAT["alpha"]


# ----------------------------------------------------------------------------- scenes


def std_scene(
    *,
    ambient=None,
    point=None,
    directional=None,
    spot=None,
    eye=EYE,
    target=(0.0, 0.0, 0.0),
    plane=(0.0, 0.0, 1.0, 0.0),
    sphere=HIDDEN_SPHERE,
    plane_mat=None,
    global_ambient=0.0,
    background=0.0,
    **options,
):
    """The standard structure; each light is a dict of its fields (colours default to 0)."""
    cam = dp.Camera(eye, target, [0, 1, 0], 60.0, W, H)
    pm = dict(PLANE_MAT, **(plane_mat or {}))
    mats = dp.Materials(
        ka=[rgb(SPHERE_MAT["ka"]), rgb(pm["ka"])],
        kd=[rgb(SPHERE_MAT["kd"]), rgb(pm["kd"])],
        ks=[rgb(SPHERE_MAT["ks"]), rgb(pm["ks"])],
        alpha=[SPHERE_MAT["alpha"], pm["alpha"]],
        ke=[rgb(SPHERE_MAT["ke"]), rgb(pm["ke"])],
        names=("sphere", "plane"),
    )
    spheres = dp.Spheres([sphere[0]], [sphere[1]], [0])
    planes = dp.Planes([plane], [1])
    rows = [d or {} for d in (ambient, point, directional, spot)]

    lights = helpers.lights_from_rows(KINDS, rows)
    opts = dict(clamp=False)
    opts.update(options)
    ro = dp.RenderOptions(background=background, global_ambient=global_ambient, **opts)
    return dp.Scene(cam, mats, spheres, planes, lights, ro)


def test_scene_constructors_reject_bad_structure():
    """The static fields decide the traced program, so nothing downstream would catch them:
    an unknown light kind rendered as a point light, and an out-of-range material index
    was clamped by the indexing to the last material."""
    good = std_scene()
    cases = [
        (lambda: dp.Lights(("point", "laser")), r"lights.kind\[1\] = 'laser': must be one of "
         r"ambient, point, directional, spot"),
        (lambda: dp.Camera(EYE, [0, 0, 0], [0, 1, 0], 60.0, 0, H), r"camera.width = 0: "),
        (lambda: dp.Camera(EYE, [0, 0, 0], [0, 1, 0], 60.0, W, 4.5), r"camera.height = 4.5: "
         r"must be an integer >= 1"),
        (lambda: dp.Camera(EYE, [0, 0, 0], [0, 1, 0], 60.0, "7", H), r"camera.width = '7': "),
        (lambda: dp.RenderOptions(samples=2.5), r"render.samples = 2.5: "),
        # a numpy scalar is shown as its value (np.int64(0) once colour-science's legacy
        # printing mode was no longer left on at import)
        (lambda: dp.Camera(EYE, [0, 0, 0], [0, 1, 0], 60.0, np.int64(0), H),
         r"camera.width = 0: must be an integer >= 1"),
        (lambda: dp.RenderOptions(samples=np.float64(2.5)), r"render.samples = 2.5: "),
        (lambda: dp.Spheres([[0, 0, 0]], [1.0], [-1]), r"spheres.material\[0\] = -1: must "
         r"be a material index"),
        (lambda: dp.Materials(0.1, 0.5, 0.5, 10.0, 0.0, ("a", "b", "a")),
         r"materials.names\[2\] = 'a': named twice"),
        # (a scene file could not name it, nor --free: save_scene wrote files that did not
        # load, review)
        (lambda: dp.Materials(0.1, 0.5, 0.5, 10.0, 0.0, ("a", "b,c")),
         r"materials.names\[1\] = 'b,c': must be non-empty, must not contain"),
        (lambda: dp.Scene(good.camera, good.materials, good.spheres, dp.Planes([[0, 0, 1, 0]],
                          [2]), good.lights, good.options),
         r"planes.material\[0\] = 2: no such material \(the scene has 2: 'sphere', 'plane'\)"),
        # (audit: bool("false") was True, tuple("red") three materials, and a wrong shape
        # JAX's broadcasting error naming no field)
        (lambda: dp.RenderOptions(clamp="false"), r"render.clamp = 'false': must be True or "
         r"False"),
        (lambda: good.replace_options(shadows="no"), r"render.shadows = 'no': must be True"),
        (lambda: dp.RenderOptions(ambient_attenuation=1), r"render.ambient_attenuation = 1: "),
        (lambda: dp.Materials(0.1, 0.5, 0.5, 10.0, 0.0, "red"),
         r"materials.names = 'red': must be a sequence of names, not one string"),
        (lambda: dp.Camera([0, 1], [0, 0, 0], [0, 1, 0], 60.0, W, H),
         r"camera.eye = \[0, 1\]: must be numbers of shape \(3,\) \(or broadcasting to it\)"),
        (lambda: dp.Lights(("point",), position=[[0, 1, 0]], diffuse="white"),
         r"lights.diffuse = 'white': must be numbers of shape \(1, 3\)"),
        # (had been "object of type 'int' has no len()", an AttributeError, and
        # "tuple.index(x): x not in tuple")
        (lambda: dp.Spheres([[0, 0, 0]], [1.0], 0),
         r"spheres.material = 0: must be a sequence, one entry per object \(one: \[0\]\)"),
        (lambda: dp.Scene(good.camera, None, good.spheres, good.planes, good.lights,
                          good.options), r"scene.materials = None: must be a diffphong.Materials"),
        (lambda: good.materials.index("blue"),
         r"no material named 'blue' \(the scene has 'sphere', 'plane'\)"),
        # (had been "lights.kind[0] = 'p'")
        (lambda: dp.Lights("point", position=[[0, 1, 0]]),
         r"lights.kind = 'point': must be a sequence of kinds, one per light, not a string "
         r"\(one light: \['point'\]\)"),
    ]
    for make, message in cases:
        with pytest.raises(ValueError, match=message):
            make()
    # Integral numbers of other types are sizes and indices all the same.
    cam = dp.Camera(EYE, [0, 0, 0], [0, 1, 0], 60.0, np.int64(W), float(H))
    assert (cam.width, cam.height) == (W, H)
    assert dp.Spheres([[0, 0, 0]], [1.0], [np.int32(1)]).material == (1,)
    assert dp.RenderOptions(shadows=np.bool_(True)).shadows is True


def image(scene):
    return np.asarray(dp.render(scene))


def centre(scene):
    return image(scene)[CI, CJ]


# ----------------------------------------------------------------------------- reflection


def test_ambient_light_only():
    la = np.array([0.5, 0.4, 0.3])
    img = image(std_scene(ambient=dict(ambient=la)))
    # ambient light is the same everywhere on the plane: ka * La
    np.testing.assert_allclose(img, np.broadcast_to(PKA * la, img.shape), rtol=1e-12)


def test_global_ambient():
    ga = np.array([0.1, 0.2, 0.3])
    img = image(std_scene(global_ambient=ga))
    np.testing.assert_allclose(img, np.broadcast_to(PKA * ga, img.shape), rtol=1e-12)


def test_emission():
    ke = np.array([0.05, 0.1, 0.15])
    img = image(std_scene(plane_mat=dict(ke=ke), global_ambient=0.5))
    np.testing.assert_allclose(img, np.broadcast_to(ke + PKA * 0.5, img.shape), rtol=1e-12)


@pytest.mark.parametrize("pixel", [(CI, CJ), (0, 0), (4, 5)])
def test_point_light_inverse_square(pixel):
    pos = np.array([1.0, 0.5, 2.0])
    Ld, Ls, La = 3.0, 2.0, 0.25
    img = image(std_scene(point=dict(position=pos, diffuse=Ld, specular=Ls, ambient=La)))
    p = plane_hit(EYE, std_dir(*pixel))
    n = np.array([0.0, 0.0, 1.0])
    v = unit(EYE - p)
    q = np.linalg.norm(pos - p)
    lv = (pos - p) / q
    expected = PKA * La + 1.0 / q**2 * bracket(lv, n, v, PKD, Ld, PKS, Ls, PALPHA)
    np.testing.assert_allclose(img[pixel], expected, rtol=1e-10)
    if pixel == (CI, CJ):
        # the centre: q^2 = 1 + 0.25 + 4, l.n = 2 / q, r.v = l.n (v = n)
        q2 = 5.25
        ln = 2 / np.sqrt(q2)
        hand = PKA * La + (PKD * Ld * ln + PKS * Ls * ln**PALPHA) / q2
        np.testing.assert_allclose(img[pixel], hand, rtol=1e-10)


def test_point_light_attenuation_coefficients():
    pos = np.array([-1.0, 0.5, 2.0])
    a, b, c = 0.5, 0.3, 0.2
    img = image(
        std_scene(point=dict(position=pos, diffuse=3.0, specular=2.0, attenuation=[a, b, c]))
    )
    for pixel in [(CI, CJ), (1, 2)]:
        p = plane_hit(EYE, std_dir(*pixel))
        q = np.linalg.norm(pos - p)
        lv = (pos - p) / q
        f = 1.0 / (a + b * q + c * q * q)
        exp = f * bracket(lv, np.array([0, 0, 1.0]), unit(EYE - p), PKD, 3.0, PKS, 2.0, PALPHA)
        np.testing.assert_allclose(img[pixel], exp, rtol=1e-10)


def test_directional_light():
    direction = np.array([-1.0, -0.5, -2.0])
    img = image(std_scene(directional=dict(direction=direction, diffuse=0.8, specular=0.6)))
    lv = -direction / np.linalg.norm(direction)
    n = np.array([0.0, 0.0, 1.0])
    for pixel in [(CI, CJ), (0, 6), (3, 1)]:
        p = plane_hit(EYE, std_dir(*pixel))
        expected = bracket(lv, n, unit(EYE - p), PKD, 0.8, PKS, 0.6, PALPHA)  # no attenuation
        np.testing.assert_allclose(img[pixel], expected, rtol=1e-10)


SPOT_POS = np.array([0.0, 0.0, 3.0])
SPOT_DIR = np.array([0.3, 0.0, -1.0])  # axis about 16.7 degrees off the line to the origin
THETA = np.degrees(np.arccos(1.0 / np.linalg.norm(SPOT_DIR)))  # angle at the centre pixel


def spot_centre_expected(spot_value, La=0.0):
    """Centre pixel under the spot: l = n = v = z, q = 3, r.v = 1."""
    f = 1.0 / 9.0
    return PKA * La + f * spot_value * (PKD * 2.0 + PKS * 1.5)


def test_spot_inside_cone():
    light = dict(position=SPOT_POS, direction=SPOT_DIR, cutoff=30.0, exponent=4.0)
    c = centre(std_scene(spot=dict(light, diffuse=2.0, specular=1.5, ambient=0.1)))
    cos_t = 1.0 / np.linalg.norm(SPOT_DIR)  # -l.s with l = (0, 0, 1)
    np.testing.assert_allclose(c, spot_centre_expected(cos_t**4, La=0.1), rtol=1e-10)


def test_spot_outside_cone():
    light = dict(position=SPOT_POS, direction=SPOT_DIR, cutoff=THETA - 1.0, exponent=4.0)
    c = centre(std_scene(spot=dict(light, diffuse=2.0, specular=1.5, ambient=0.1)))
    np.testing.assert_allclose(c, PKA * 0.1, rtol=1e-12)  # only the (unattenuated) ambient


def test_spot_smooth_edge():
    cutoff, smooth, exponent = THETA + 2.0, 5.0, 1.0
    light = dict(position=SPOT_POS, direction=SPOT_DIR, cutoff=cutoff, exponent=exponent)
    c = centre(std_scene(spot=dict(light, diffuse=2.0, specular=1.5, smooth=smooth)))
    cos_t = np.cos(np.radians(THETA))
    e0, e1 = np.cos(np.radians(cutoff)), np.cos(np.radians(cutoff - smooth))
    assert e0 < cos_t < e1  # the centre lies in the fading band
    t = (cos_t - e0) / (e1 - e0)
    edge = t * t * (3 - 2 * t)
    assert 0.05 < edge < 0.95
    np.testing.assert_allclose(c, spot_centre_expected(cos_t**exponent * edge), rtol=1e-9)
    # the same spot without a smooth band is the hard cone: fully lit at the centre
    c_hard = centre(std_scene(spot=dict(light, diffuse=2.0, specular=1.5)))
    np.testing.assert_allclose(c_hard, spot_centre_expected(cos_t**exponent), rtol=1e-9)


@pytest.fixture(scope="module")
def phong_blinn_setup():
    pos = np.array([1.0, 0.0, 1.0])
    kw = dict(point=dict(position=pos, specular=1.0), plane_mat=dict(ks=1.0, alpha=5.0))
    return pos, image(std_scene(**kw)), image(std_scene(model="blinn-phong", **kw))


def test_phong_specular(phong_blinn_setup):
    _, phong, _ = phong_blinn_setup
    # l = (1, 0, 1)/sqrt2, r = 2 (l.n) n - l = (-1, 0, 1)/sqrt2, r.v = 1/sqrt2, q^2 = 2
    rv = 1 / np.sqrt(2)
    np.testing.assert_allclose(phong[CI, CJ], rgb(rv**5 / 2), rtol=1e-10)


def test_blinn_phong_specular(phong_blinn_setup):
    pos, phong, blinn = phong_blinn_setup
    # h = normalize(l + v) = normalize(1/sqrt2, 0, 1/sqrt2 + 1): n.h = cos(22.5 degrees)
    nh = np.cos(np.radians(22.5))
    np.testing.assert_allclose(blinn[CI, CJ], rgb(nh**5 / 2), rtol=1e-10)
    assert abs(blinn[CI, CJ, 0] - phong[CI, CJ, 0]) > 0.05
    # an off-centre pixel, where v != n
    p = plane_hit(EYE, std_dir(0, 1))
    q = np.linalg.norm(pos - p)
    lv, v, n = (pos - p) / q, unit(EYE - p), np.array([0.0, 0.0, 1.0])
    ones = np.ones(3)
    exp = bracket(lv, n, v, 0 * ones, 0.0, ones, 1.0, 5.0, "blinn-phong") / q**2
    np.testing.assert_allclose(blinn[0, 1], exp, rtol=1e-10)
    exp = bracket(lv, n, v, 0 * ones, 0.0, ones, 1.0, 5.0, "phong") / q**2
    np.testing.assert_allclose(phong[0, 1], exp, rtol=1e-10)


def test_clamp_on_and_off():
    kw = dict(point=dict(position=[0.0, 0.0, 1.0], diffuse=50.0))
    hdr = centre(std_scene(**kw))
    np.testing.assert_allclose(hdr, PKD * 50.0, rtol=1e-12)  # q = 1, l.n = 1
    assert np.all(hdr > 1)
    np.testing.assert_array_equal(centre(std_scene(clamp=True, **kw)), np.ones(3))
    # dark pixels pass through the clamp unchanged
    dim = dict(point=dict(position=[0.0, 0.0, 1.0], diffuse=0.5))
    np.testing.assert_allclose(
        image(std_scene(clamp=True, **dim)), image(std_scene(**dim)), rtol=1e-12
    )


@pytest.mark.parametrize("kind", ["point", "spot"])
def test_ambient_attenuation(kind):
    La = np.array([0.4, 0.5, 0.6])
    light = dict(position=[0.0, 0.0, 2.0], ambient=La, attenuation=[0.5, 0.25, 0.125])
    if kind == "spot":
        light.update(direction=[0.2, 0.0, -1.0], cutoff=40.0, exponent=3.0)
    off = centre(std_scene(**{kind: light}))
    on = centre(std_scene(ambient_attenuation=True, **{kind: light}))
    f = 1.0 / (0.5 + 0.25 * 2 + 0.125 * 4)
    spot = (1 / np.linalg.norm([0.2, 0.0, -1.0])) ** 3 if kind == "spot" else 1.0
    np.testing.assert_allclose(off, PKA * La, rtol=1e-12)
    np.testing.assert_allclose(on, PKA * La * f * spot, rtol=1e-10)


def test_clamp_applies_to_the_sum_with_emission():
    """The clamp of SPEC section 4 applies once, to the whole sum: emission included
    (before it, not after), and two lights whose terms are each below 1 but not their sum.
    Centre pixel: l = n = v = z, q = 1 for the point light."""
    ke = np.array([0.9, 0.1, 0.0])
    lit = PKD * 0.5  # (0.25, 0.3, 0.35)
    got = centre(std_scene(clamp=True, plane_mat=dict(ke=ke),
                           point=dict(position=[0.0, 0.0, 1.0], diffuse=0.5)))
    np.testing.assert_allclose(got, np.minimum(ke + lit, 1.0), rtol=1e-12)  # (1, 0.4, 0.35)
    two = dict(point=dict(position=[0.0, 0.0, 1.0], diffuse=1.0),
               directional=dict(direction=[0.0, 0.0, -1.0], diffuse=0.8))
    terms = PKD * 1.0, PKD * 0.8  # (0.5, 0.6, 0.7) and (0.4, 0.48, 0.56): each below 1
    assert max(terms[0].max(), terms[1].max()) < 1
    np.testing.assert_allclose(centre(std_scene(clamp=True, **two)),
                               np.minimum(terms[0] + terms[1], 1.0), rtol=1e-12)


def test_sphere_shading_uses_the_unit_normal_at_any_radius():
    """A sphere of radius 2 about (0, 0, -1): the centre ray meets its top (0, 0, 1), where
    n = z; a point light at (0, 0, 3): l = z, q = 2, so the pixel is kd Ld / 4 (every other
    test's shaded sphere has radius 1, where an unnormalised normal goes unnoticed)."""
    got = centre(std_scene(point=dict(position=[0.0, 0.0, 3.0], diffuse=1.0),
                           sphere=([0.0, 0.0, -1.0], 2.0)))
    np.testing.assert_allclose(got, rgb(SPHERE_MAT["kd"]) / 4.0, rtol=1e-12)


def test_a_shadow_ray_ends_at_the_light():
    """SPEC section 4: occluders count on the segment from the point to the light only. A
    sphere on the ray from the centre pixel's point (the origin) through the light (1, 0, 1),
    but beyond the light, casts no shadow."""
    light, centre_s, radius = np.array([1.0, 0.0, 1.0]), np.array([2.0, 0.0, 2.0]), 0.3
    d = unit(light)
    t = float(np.dot(centre_s, d))
    assert np.linalg.norm(centre_s - t * d) < radius and t - radius > np.linalg.norm(light)
    kw = dict(point=dict(position=light, diffuse=2.0, specular=1.0), sphere=(centre_s, radius))
    n = np.array([0.0, 0.0, 1.0])
    expected = bracket(d, n, n, PKD, 2.0, PKS, 1.0, PALPHA) / 2.0  # q^2 = 2
    np.testing.assert_allclose(centre(std_scene(shadows=True, **kw)), expected, rtol=1e-10)


def test_float32_shadows_agree_with_float64_in_a_scene_a_hundred_times_larger():
    """The shadow ray starts off the surface: without that offset, float32 rounding of a
    hit point 100 units away put it below its own surface (shadow acne: 29 pixels off by
    up to 0.11 in an audit). Lengths x 100, light intensities x 100^2: the same image."""
    k = 100.0
    s = helpers.example_scene(48, 36, shadows=True)
    s = eqx.tree_at(
        lambda s: (s.camera.eye, s.camera.target, s.spheres.center, s.spheres.radius,
                   s.planes.equation, s.lights.position, s.lights.diffuse, s.lights.specular),
        s, (s.camera.eye * k, s.camera.target * k, s.spheres.center * k, s.spheres.radius * k,
            s.planes.equation.at[:, 3].multiply(k), s.lights.position * k,
            s.lights.diffuse.at[0].multiply(k * k), s.lights.specular.at[0].multiply(k * k)))
    reference = np.asarray(dp.render(helpers.example_scene(48, 36, shadows=True)))
    np.testing.assert_allclose(np.asarray(dp.render(s)), reference, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(dp.render(s.astype(jnp.float32)), np.float64),
                               reference, atol=1e-4)


def seg_sphere_distance(a, b, c):
    """Distance from point c to the segment [a, b]."""
    ab = b - a
    t = np.clip(np.dot(c - a, ab) / np.dot(ab, ab), 0, 1)
    return np.linalg.norm(a + t * ab - c)


def test_shadows():
    light_pos = np.array([2.0, 0.0, 2.0])
    centre_s, radius = np.array([1.0, 0.0, 1.0]), 0.3  # on the segment origin -> light
    kw = dict(
        point=dict(position=light_pos, diffuse=2.0, specular=1.0, ambient=0.3),
        sphere=(centre_s, radius),
    )
    shadowed = image(std_scene(shadows=True, **kw))
    unshadowed = image(std_scene(**kw))
    n = np.array([0.0, 0.0, 1.0])
    # the centre pixel: its view ray (the z axis) misses the sphere, its light segment does not
    assert np.hypot(*centre_s[:2]) > radius
    assert seg_sphere_distance(np.zeros(3), light_pos, centre_s) < radius
    np.testing.assert_allclose(shadowed[CI, CJ], PKA * 0.3, rtol=1e-12)
    lit = PKA * 0.3 + bracket(unit(light_pos), n, n, PKD, 2.0, PKS, 1.0, PALPHA) / 8.0
    np.testing.assert_allclose(unshadowed[CI, CJ], lit, rtol=1e-10)
    # pixel (2, 0), far on the -x side: sees the plane, and its light segment is clear
    p = plane_hit(EYE, std_dir(2, 0))
    assert seg_sphere_distance(EYE, p, centre_s) > radius
    assert seg_sphere_distance(p, light_pos, centre_s) > radius
    q = np.linalg.norm(light_pos - p)
    direct = bracket((light_pos - p) / q, n, unit(EYE - p), PKD, 2.0, PKS, 1.0, PALPHA)
    assert direct[0] > 0.1
    np.testing.assert_allclose(shadowed[2, 0], PKA * 0.3 + direct / q**2, rtol=1e-10)
    np.testing.assert_allclose(shadowed[2, 0], unshadowed[2, 0], rtol=1e-12)


def test_directional_light_shadows_have_no_end():
    """A directional light's shadow ray is unbounded (SPEC section 4: the light is at
    infinity): the centre pixel's point (the origin) is lit from l = (1, 0, 1) / sqrt(2),
    with no attenuation; a sphere on that ray shadows it, near (r = 0.3 at (1, 0, 1)) or
    far (r = 3 at (20, 0, 20)); off the ray it does not. (With the directional branch's
    segment end mutated to 0, no test had failed: an audit.)"""
    sun = dict(direction=[-1.0, 0.0, -1.0], diffuse=2.0, specular=1.0)
    n = np.array([0.0, 0.0, 1.0])
    lit = bracket(unit([1.0, 0.0, 1.0]), n, n, PKD, 2.0, PKS, 1.0, PALPHA)
    assert lit[0] > 0.5
    for sphere in (([1.0, 0.0, 1.0], 0.3), ([20.0, 0.0, 20.0], 3.0)):
        # the view ray (the z axis) misses the sphere, the ray to the light does not
        assert np.hypot(*sphere[0][:2]) > sphere[1]
        np.testing.assert_allclose(centre(std_scene(directional=sun, sphere=sphere)), lit,
                                   rtol=1e-10)
        np.testing.assert_array_equal(
            centre(std_scene(directional=sun, sphere=sphere, shadows=True)), 0.0)
    off = ([-20.0, 0.0, 20.0], 3.0)  # beside the ray to the light: no shadow
    np.testing.assert_allclose(centre(std_scene(directional=sun, sphere=off, shadows=True)),
                               lit, rtol=1e-10)


def test_shadow_ray_test_agrees_with_segment_geometry():
    # The shadow test (division-free) against an independent geometric criterion: a unit
    # ray o + t d, T_EPSILON < t < t_max, meets the sphere iff a root of |o + t d - c| = r
    # lies in that interval, the plane iff its crossing t = -(n.o + d0) / (n.d) does.
    # Random rays, including origins inside the sphere, parallel and backward rays,
    # t_max = inf (a directional light) and t_max <= T_EPSILON (nothing can block).
    from diffphong._geometry import T_EPSILON, occluded_v3
    from diffphong._safe import V3

    rng = np.random.default_rng(7)
    m = 4000
    c, r = np.array([0.3, -0.2, 0.5]), 0.8
    eq = np.array([0.0, 1.0, 0.0, 1.1])  # y = -1.1
    o = rng.uniform(-2, 2, (m, 3))
    o[:200] = c + 0.5 * rng.uniform(-1, 1, (200, 3))  # inside the sphere
    d = rng.normal(size=(m, 3))
    d[200:400, 1] = 0.0  # parallel to the plane
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t_max = rng.uniform(0.0, 4.0, m)
    t_max[400:600] = np.inf
    t_max[600:700] = rng.uniform(0.0, T_EPSILON, 100)  # an empty interval: never blocked
    t_max[600:650] = 0.0
    # ... also where a root lies between t_max and T_EPSILON: just outside the surface,
    # heading in (roots at 3e-5 and ~2r)
    out = rng.normal(size=(50, 3))
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    o[650:700], d[650:700], t_max[650:700] = c + (r + 3e-5) * out, -out, 1e-5
    oc = o - c
    b = np.sum(d * oc, 1)
    disc = b * b - (np.sum(oc * oc, 1) - r * r)
    roots = -b[:, None] + np.array([-1.0, 1.0]) * np.sqrt(np.maximum(disc, 0))[:, None]
    in_range = (roots > T_EPSILON) & (roots < t_max[:, None])
    hits_sphere = (disc > 1e-9) & in_range.any(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        tp = -(o @ eq[:3] + eq[3]) / (d @ eq[:3])
    hits_plane = (np.abs(d @ eq[:3]) > 1e-9) & (tp > T_EPSILON) & (tp < t_max)
    spheres = dp.Spheres([c], [r], [0])
    planes = dp.Planes([eq], [0])
    for sp, pl, want in ((spheres, dp.Planes([], []), hits_sphere),
                         (dp.Spheres([], [], []), planes, hits_plane),
                         (spheres, planes, hits_sphere | hits_plane)):
        got = occluded_v3(V3.from_last(jnp.asarray(o)), V3.from_last(jnp.asarray(d)),
                          jnp.asarray(t_max), sp, pl)
        assert 300 < want.sum() < m - 300  # both outcomes are well represented
        np.testing.assert_array_equal(np.asarray(got), want)


@pytest.mark.parametrize("model", ["phong", "blinn-phong"])
def test_no_direct_light_from_below(model):
    """Light below the plane, viewer above: l.n < 0, so diffuse and S vanish."""
    pos = np.array([10.0, 0.0, -0.1])
    img = image(
        std_scene(
            point=dict(position=pos, diffuse=5.0, specular=5.0, ambient=0.2),
            plane_mat=dict(alpha=1.0),
            model=model,
        )
    )
    np.testing.assert_allclose(img, np.broadcast_to(PKA * 0.2, img.shape), rtol=1e-12)
    # without the l.n mask, the specular lobe would be lit at some pixels
    n = np.array([0.0, 0.0, 1.0])
    lobes = []
    for i in range(H):
        for j in range(W):
            p = plane_hit(EYE, std_dir(i, j))
            lv, v = unit(pos - p), unit(EYE - p)
            if model == "phong":
                lobes.append(np.dot(2 * np.dot(lv, n) * n - lv, v))  # r.v
            else:
                lobes.append(np.dot(n, unit(lv + v)))  # n.h
    assert max(lobes) > 0


def test_two_sided_shading():
    """Viewer below the plane, light below: lit as the mirror image of the setup above."""
    eye = -EYE
    pos = np.array([1.0, 0.5, -2.0])
    light = dict(position=pos, diffuse=3.0, specular=2.0)
    img = image(std_scene(eye=eye, point=light))
    n = np.array([0.0, 0.0, -1.0])  # the normal (0, 0, 1) flipped to face the viewer
    for pixel in [(CI, CJ), (1, 5)]:
        p = plane_hit(eye, std_dir(*pixel, eye=eye))
        q = np.linalg.norm(pos - p)
        exp = bracket((pos - p) / q, n, unit(eye - p), PKD, 3.0, PKS, 2.0, PALPHA) / q**2
        np.testing.assert_allclose(img[pixel], exp, rtol=1e-10)
    assert img[CI, CJ, 0] > 0.1
    # a light above the plane does not reach a viewer below it
    above = image(std_scene(eye=eye, point=dict(light, position=-pos, ambient=0.1)))
    np.testing.assert_allclose(above, np.broadcast_to(PKA * 0.1, above.shape), rtol=1e-12)


def test_lights_add_up():
    """Every term of the sum of SPEC section 4 at once equals the sum of the parts."""
    parts = dict(
        ambient=dict(ambient=0.2),
        point=dict(position=[1.0, 0.5, 2.0], diffuse=3.0, specular=2.0, ambient=0.1),
        directional=dict(direction=[-1.0, -0.5, -2.0], diffuse=0.8, specular=0.6),
        spot=dict(position=SPOT_POS, direction=SPOT_DIR, cutoff=30.0, diffuse=2.0, smooth=20.0),
    )
    ke, ga = np.array([0.01, 0.02, 0.03]), np.array([0.1, 0.0, 0.2])
    total = image(std_scene(plane_mat=dict(ke=ke), global_ambient=ga, **parts))
    acc = np.broadcast_to(ke + PKA * ga, total.shape).copy()
    for k, v in parts.items():
        acc += image(std_scene(**{k: v}))
    np.testing.assert_allclose(total, acc, rtol=1e-12)


# ----------------------------------------------------------------------------- camera


generate_rays = eqx.filter_jit(dp.generate_rays)  # samples (an int) is static
GENERIC = dict(eye=[1.0, 2.0, 3.0], target=[-1.0, 0.5, 0.0], up=[0.1, 1.0, 0.2], fov_y=50.0)


def test_primary_ray_directions():
    w, h = 9, 7
    cam = dp.Camera(GENERIC["eye"], GENERIC["target"], GENERIC["up"], GENERIC["fov_y"], w, h)
    origin, dirs = generate_rays(cam)
    assert dirs.shape == (h, w, 1, 3)
    np.testing.assert_allclose(origin, GENERIC["eye"])
    for i, j in [(0, 0), (2, 7), (6, 8), (3, 1)]:
        exp = pixel_dir(GENERIC["eye"], GENERIC["target"], GENERIC["up"], 50.0, w, h, i, j)
        np.testing.assert_allclose(dirs[i, j, 0], exp, rtol=1e-12, atol=1e-14)
    # the target projects to the image centre for odd sizes
    to_target = unit(np.subtract(GENERIC["target"], GENERIC["eye"]))
    np.testing.assert_allclose(dirs[3, 4, 0], to_target, atol=1e-14)
    # supersampled rays: offsets ((a + 0.5)/s, (b + 0.5)/s)
    _, dirs3 = generate_rays(cam, 3)
    assert dirs3.shape == (h, w, 9, 3)
    got = np.asarray(dirs3[1, 2])
    exp = np.array(
        [
            pixel_dir(*GENERIC.values(), w, h, 1, 2, (a + 0.5) / 3, (b + 0.5) / 3)
            for a in range(3)
            for b in range(3)
        ]
    )
    # the same set of nine directions, in whatever order
    assert np.abs(got[:, None, :] - exp[None, :, :]).max(axis=-1).min(axis=1).max() < 1e-12
    assert np.abs(got[:, None, :] - exp[None, :, :]).max(axis=-1).min(axis=0).max() < 1e-12
    # (1.5 had given a 2 x 2 grid with offsets 1/3 and 1, outside the pixel; 0 no rays)
    for bad in (1.5, 0, "2"):
        with pytest.raises(ValueError, match=f"samples = {bad!r}: must be an integer >= 1"):
            dp.generate_rays(cam, bad)


def test_camera_frame_by_hand():
    # eye (0, 0, 5) looking at the origin with up +y: f = -z, r = f x up = +x, u = r x f = +y
    cam = dp.Camera([0.0, 0.0, 5.0], [0.0, 0.0, 0.0], [0.0, 3.0, 0.0], 40.0, 8, 6)
    f, r, u = dp.camera_frame(cam)
    for got, exp in zip((f, r, u), ([0, 0, -1], [1, 0, 0], [0, 1, 0])):
        assert isinstance(got, jax.Array) and got.shape == (3,)
        np.testing.assert_allclose(got, exp, atol=1e-15)
    # a tilted up is made orthogonal to f: the frame of GENERIC, built in numpy
    cam = dp.Camera(GENERIC["eye"], GENERIC["target"], GENERIC["up"], 50.0, 9, 7)
    f_np = unit(np.subtract(GENERIC["target"], GENERIC["eye"]))
    r_np = unit(np.cross(f_np, GENERIC["up"]))
    for got, exp in zip(dp.camera_frame(cam), (f_np, r_np, np.cross(r_np, f_np))):
        np.testing.assert_allclose(got, exp, rtol=1e-12, atol=1e-15)
    # a stacked camera's rows had been taken for x, y and z (a review)
    two = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), cam)
    with pytest.raises(ValueError, match=re.escape("camera.eye has shape (2, 3), not (3,)")):
        dp.camera_frame(two)


def test_known_world_point_orientation():
    """The top-left pixel of the downward camera looks towards -x (left) and +y (up)."""
    t = np.tan(np.radians(30.0))
    x = (2 * 0.5 / W - 1) * t * W / H  # = -1.2 tan 30
    y = (1 - 2 * 0.5 / H) * t  # = 0.8 tan 30
    p = np.array([4 * x, 4 * y, 0.0])  # where (x r + y u + f) from z = 4 meets z = 0
    assert p[0] < 0 < p[1]
    _, dirs = generate_rays(std_scene().camera)
    np.testing.assert_allclose(dirs[0, 0, 0], unit(p - EYE), atol=1e-14)
    np.testing.assert_allclose(dirs[CI, CJ, 0], [0.0, 0.0, -1.0], atol=1e-14)
    q = np.array([-p[0], -p[1], 0.0])  # the bottom-right pixel, by symmetry
    np.testing.assert_allclose(dirs[H - 1, W - 1, 0], unit(q - EYE), atol=1e-14)
    # and the renderer shades p there: a light 1 above p gives exactly q = 1, l.n = 1
    img = image(std_scene(point=dict(position=p + [0.0, 0.0, 1.0], diffuse=1.0)))
    np.testing.assert_allclose(img[0, 0], PKD, rtol=1e-10)


def test_supersampling_box_filter():
    scene = helpers.example_scene(width=12, height=9, samples=3)
    img = np.asarray(dp.render(scene))
    cam = scene.camera
    args = (np.asarray(cam.eye), np.asarray(cam.target), np.asarray(cam.up), 45.0, 12, 9)
    radiance = eqx.filter_jit(dp.radiance)
    acc = np.zeros_like(img)
    for a in range(3):
        for b in range(3):
            sx, sy = (a + 0.5) / 3, (b + 0.5) / 3
            dirs = np.array([[pixel_dir(*args, i, j, sx, sy) for j in range(12)] for i in range(9)])
            colour, _ = radiance(scene, cam.eye, jnp.asarray(dirs))
            acc += np.asarray(colour) / 9
    np.testing.assert_allclose(img, acc, rtol=1e-10, atol=1e-12)
    # the box filter matters: some silhouette pixels are fractional mixtures
    centre_only = np.asarray(dp.render(helpers.example_scene(width=12, height=9)))
    assert np.abs(img - centre_only).max() > 1e-2


# ----------------------------------------------------------------------------- whole images


def numpy_cast(scene):
    """Nearest hit (t, object id) of each pixel-centre ray of the example scene, by hand."""
    cam = scene.camera
    w, h = cam.width, cam.height
    args = (np.asarray(cam.eye), np.asarray(cam.target), np.asarray(cam.up), 45.0, w, h)
    eye = args[0]
    c, rad = np.array([0.0, 0.5, 0.0]), 1.0
    t = np.full((h, w), np.inf)
    oid = np.full((h, w), -1)
    dirs = np.zeros((h, w, 3))
    for i in range(h):
        for j in range(w):
            d = pixel_dir(*args, i, j)
            dirs[i, j] = d
            oc = eye - c
            b = np.dot(d, oc)
            disc = b * b - (np.dot(oc, oc) - rad**2)
            if disc > 0:
                t0 = -b - np.sqrt(disc)
                if t0 > 0:
                    t[i, j], oid[i, j] = t0, 0
            if d[1] < 0:  # plane y = -0.5
                tp = (-0.5 - eye[1]) / d[1]
                if tp < t[i, j]:
                    t[i, j], oid[i, j] = tp, 1
    return t, oid, dirs


def test_aux_buffers(example_scene):
    aux = dp.render_aux(example_scene)
    t, oid, dirs = numpy_cast(example_scene)
    assert {-1, 0, 1} <= set(np.unique(oid))
    np.testing.assert_array_equal(np.asarray(aux.object_id), oid)
    np.testing.assert_array_equal(np.asarray(aux.hit), oid >= 0)
    hit = oid >= 0
    np.testing.assert_allclose(np.asarray(aux.depth)[hit], t[hit], rtol=1e-10)
    np.testing.assert_array_equal(np.asarray(aux.depth)[~hit], 0.0)
    normal = np.asarray(aux.normal)
    # plane y = -0.5 seen from above: normal (0, 1, 0)
    np.testing.assert_allclose(normal[oid == 1], np.broadcast_to([0, 1, 0], normal[oid == 1].shape))
    # sphere: the normalised gradient (p - c)/|p - c| at p = eye + depth d
    p = np.asarray(example_scene.camera.eye) + np.asarray(aux.depth)[..., None] * dirs
    g = p - np.array([0.0, 0.5, 0.0])
    g /= np.linalg.norm(g, axis=-1, keepdims=True)
    np.testing.assert_allclose(normal[oid == 0], g[oid == 0], atol=1e-10)
    np.testing.assert_array_equal(normal[~hit], 0.0)
    # aux.image is the image
    np.testing.assert_allclose(aux.image, dp.render(example_scene), rtol=1e-12)
    # with supersampling the buffers still come from the pixel centre's ray (for an even
    # s no sub-sample lies there), the image from the mean of the sub-samples
    for s in (2, 3):
        sub = dp.render_aux(example_scene.replace_options(samples=s))
        np.testing.assert_array_equal(np.asarray(sub.object_id), oid)
        np.testing.assert_allclose(np.asarray(sub.depth)[hit], t[hit], rtol=1e-10)


def test_background(example_scene):
    bg = np.array([0.2, 0.3, 0.4])
    scene = eqx.tree_at(lambda s: s.options.background, example_scene, jnp.asarray(bg))
    img = np.asarray(dp.render(scene))
    _, oid, _ = numpy_cast(scene)
    assert (oid == -1).sum() > 10
    np.testing.assert_array_equal(img[oid == -1], np.broadcast_to(bg, img[oid == -1].shape))
    assert not np.allclose(img[oid >= 0], bg)


def test_jit_matches_nojit(example_scene):
    np.testing.assert_allclose(
        dp.render(example_scene), dp.render_nojit(example_scene), rtol=1e-12, atol=1e-14
    )


def test_render_inside_a_users_jit_vmap_and_grad(example_scene):
    # render compiles with its own compiler options at top level; inside another trace it
    # must be a plain jitted function (JAX refuses compiler options on a nested jit).
    ref = np.asarray(dp.render(example_scene))
    inner = jax.jit(lambda s: 2.0 * dp.render(s))(example_scene)
    np.testing.assert_allclose(inner, 2.0 * ref, rtol=1e-12, atol=1e-14)
    stacked = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), example_scene)
    both = jax.vmap(dp.render)(stacked)
    np.testing.assert_allclose(both[1], ref, rtol=1e-12, atol=1e-14)
    g = jax.jit(jax.grad(lambda kd: jnp.sum(dp.render(
        eqx.tree_at(lambda s: s.materials.kd, example_scene, kd)))))(example_scene.materials.kd)
    assert np.all(np.isfinite(g)) and np.any(g != 0)
    # A concrete scene closed over inside the user's jit (no traced argument at all).
    closed = jax.jit(lambda x: dp.render(example_scene) * x)(3.0)
    np.testing.assert_allclose(closed, 3.0 * ref, rtol=1e-12, atol=1e-14)


def test_float32_matches_float64(example_scene):
    img64 = np.asarray(dp.render(example_scene))
    img32 = dp.render(example_scene.astype(jnp.float32))
    assert img32.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(img32, np.float64), img64, rtol=1e-5, atol=1e-6)
    # a switch keeps the scene's float type (under x64 the colours had become float64, and
    # with them the render: a float32 saturation-aware fit failed in its solver)
    flipped = example_scene.astype(jnp.float32).replace_options(clamp=False,
                                                                background=[0.1, 0.2, 0.3])
    assert {x.dtype for x in jax.tree_util.tree_leaves(flipped)
            if eqx.is_inexact_array(x)} == {jnp.dtype(jnp.float32)}
    assert dp.render(flipped).dtype == jnp.float32


# ----------------------------------------------------------------------------- robustness


def _spot_scene():
    """The SPEC scene with a spot light added (smooth edge), shadows on, 24 x 20."""
    s = helpers.example_scene(width=24, height=20, shadows=True)
    lights = helpers.lights_from_rows(("point", "directional", "spot"), [
        dict(position=[3, 4, 3], ambient=0.1, diffuse=20, specular=20),
        dict(direction=[-1, -1, -0.5], diffuse=[0.3, 0.3, 0.4], specular=0.2),
        dict(position=[-2, 3, 2], direction=[0.5, -0.8, -0.4], diffuse=8, specular=8,
             cutoff=35.0, exponent=4.0, smooth=10.0)])
    return eqx.tree_at(lambda t: t.lights, s, lights)


# Each leaf is a direction or an equation, which the renderer normalises: any multiple
# (> 0) of it is the same scene. The factors square to values float32 cannot hold.
RESCALED = [(lambda s: s.planes.equation, (1e-15, 1e20)),
            (lambda s: s.lights.direction, (1e-14, 1e25)),
            (lambda s: s.camera.up, (1e-20, 1e30))]


def test_directions_and_plane_equations_of_any_length_render_the_same():
    base = _spot_scene().astype(jnp.float32)
    ref = np.asarray(dp.render(base))
    assert ref.mean() > 0.05 and (dp.render_aux(base).object_id == 1).any()  # lit plane
    for where, factors in RESCALED:
        for factor in factors:
            scaled = eqx.tree_at(where, base, where(base) * factor)
            np.testing.assert_allclose(np.asarray(dp.render(scaled)), ref, atol=2e-6,
                                       err_msg=f"factor {factor}")


def test_radiance_of_a_ray_does_not_depend_on_the_length_of_its_direction():
    """A ray's colour is that of its direction's line: scaling the direction changes
    nothing, so its derivative along the direction itself is 0 (before, the view vector
    was ``-d`` unnormalised: 2x the direction gave 10x the radiance)."""
    s = helpers.example_scene(8, 8).replace_options(clamp=False)
    o = jnp.asarray([0.0, 1.5, 5.0])
    d = jnp.asarray([[0.0, -0.2, -1.0], [0.05, -0.25, -1.0], [0.3, -0.3, -1.0]])
    d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    ref, hit = dp.radiance(s, o, d)
    assert np.all(np.asarray(hit.hit)) and float(jnp.max(ref)) > 0.1
    for k in (2.5, 1e-3):
        colour, h = dp.radiance(s, o, d * k)
        np.testing.assert_allclose(np.asarray(colour), np.asarray(ref), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(h.t), np.asarray(hit.t), rtol=1e-12)
    _, along = jax.jvp(lambda x: dp.radiance(s, o, x)[0], (d,), (d,))
    np.testing.assert_allclose(np.asarray(along), 0.0, atol=1e-12)
    # origins and directions broadcast against each other (the output's shape had been
    # the direction's alone: origins (2, 1, 3) with directions (1, 3, 3) failed)
    eyes = jnp.asarray([[[0.0, 1.5, 5.0]], [[0.2, 1.4, 5.0]]])
    both, h = dp.radiance(s, eyes, d[None])
    assert both.shape == (2, 3, 3) and h.t.shape == (2, 3)
    for k in range(2):
        np.testing.assert_allclose(np.asarray(both[k]), np.asarray(
            dp.radiance(s, eyes[k, 0], d)[0]), rtol=1e-12)
    # a zero direction is the background, also from the sphere's centre (it had hit the
    # sphere at its radius and been shaded there)
    colour, h = dp.radiance(s, jnp.asarray([0.0, 0.5, 0.0]), jnp.zeros(3))
    assert not bool(h.hit)
    np.testing.assert_array_equal(np.asarray(colour), np.asarray(s.options.background))


def test_shade_of_intersect_hits_is_the_unclamped_radiance():
    """The lower-level pieces compose to the renderer's: ``shade`` at ``intersect``'s hits
    with each object's material is ``radiance`` without the clamp (at a hit; a miss is not
    the background there), and a material index out of range at a hit is refused (JAX's
    indexing had clamped 5 to the last material)."""
    s = helpers.example_scene(8, 8).replace_options(clamp=False)
    o = jnp.asarray([0.0, 1.5, 5.0])
    d = jnp.asarray([[0.0, -0.2, -1.0], [0.0, -0.5, -1.0], [0.0, 1.0, 0.0]])
    d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    hit = dp.intersect(o, d, s.spheres, s.planes)
    np.testing.assert_array_equal(np.asarray(hit.object_id), [0, 1, -1])  # sphere, floor
    colour = dp.shade(s, hit, d, np.array([0, 1, -1]))  # (the miss's index is not read)
    ref, _ = dp.radiance(s, o, d)
    np.testing.assert_allclose(np.asarray(colour)[:2], np.asarray(ref)[:2], rtol=1e-12)
    with pytest.raises(ValueError, match=r"material_index = 5: out of range for the "
                                         r"scene's 2 material\(s\)"):
        dp.shade(s, hit, d, np.array([5, 1, -1]))


def test_gradients_at_rescaled_directions_scale_inversely():
    """f(x) = f(k x) for a direction x, so grad f(k x) = grad f(x) / k (float64; k = 1e13
    and 1e-13 put |x|^2 outside the renderer's absolute thresholds, 1e-24 to 1e24; at
    k = 1e-250, k^2 underflows: the derivative of the scale had made the gradient NaN)."""
    base = _spot_scene()
    target = dp.render(base.replace_options(shadows=True)) * 0.9

    for where, _ in RESCALED:
        def loss(x, where=where):
            return jnp.sum((dp.render(eqx.tree_at(where, base, x)) - target) ** 2)

        grad = jax.grad(loss)
        g = np.asarray(grad(where(base)))
        assert np.abs(g).max() > 1e-3
        for k in (1e-13, 1e13, 1e-250, 1e250):
            np.testing.assert_allclose(np.asarray(grad(where(base) * k)) * k, g,
                                       rtol=1e-7, atol=1e-9 * np.abs(g).max())


HYP_W = HYP_H = 9  # odd: the centre ray hits (0, 0, 0) on the plane z = 0 exactly
HYP_EYE = np.array([0.0, 0.0, 5.0])


def hyp_scene(c1, r1, c2, r2, kd, ks, alpha, positions, directions, att, cutoff, smooth, expo):
    cam = dp.Camera(HYP_EYE, [0, 0, 0], [0, 1, 0], 50.0, HYP_W, HYP_H)
    mats = dp.Materials(
        ka=0.1, kd=kd, ks=ks, alpha=alpha, ke=[[0.0] * 3, [0.01] * 3], names=("a", "b")
    )
    spheres = dp.Spheres([c1, c2], [r1, r2], [0, 1])
    planes = dp.Planes([[0.0, 0.0, 1.0, 0.0]], [1])
    lights = dp.Lights(
        ("point", "spot", "directional"),
        position=positions,
        direction=directions,
        ambient=0.05,
        diffuse=[2.0, 3.0, 0.5],
        specular=[1.0, 2.0, 0.5],
        attenuation=att,
        cutoff=cutoff,
        exponent=expo,
        smooth=smooth,
    )
    opts = dp.RenderOptions(global_ambient=0.02, shadows=True, clamp=True)
    return dp.Scene(cam, mats, spheres, planes, lights, opts)


_FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
_compiled = {}


def image_and_grad(scene):
    """The image and the gradient of its sum w.r.t. every float leaf, in one program.

    Compiled once per structure without XLA's expensive LLVM passes (3x faster to compile
    on CPU; the same values to rounding).
    """
    params, static = eqx.partition(scene, eqx.is_inexact_array)
    key = jax.tree_util.tree_structure(params)
    if key not in _compiled:

        def f(p):
            def total(s):
                img = dp.render(s)
                return jnp.sum(img), img

            (_, img), grad = eqx.filter_value_and_grad(total, has_aux=True)(eqx.combine(p, static))
            return img, grad

        _compiled[key] = jax.jit(f).lower(params).compile(compiler_options=_FAST_COMPILE)
    return _compiled[key](params)


coord = st.floats(-3.0, 3.0, allow_nan=False)
vec3 = st.tuples(coord, coord, coord)
direction = st.one_of(
    vec3,
    st.just((0.0, 0.0, 0.0)),
    st.just((1e-30, 0.0, -1e-30)),
    st.just((0.0, 0.0, -1e-9)),
    st.just((0.0, 0.0, -1.0)),
)
unit01 = st.floats(0.0, 1.0)
rgb01 = st.tuples(unit01, unit01, unit01)
alpha_st = st.floats(0.01, 500.0)
radius_st = st.floats(0.05, 2.0)
att_st = st.one_of(
    st.just((0.0, 0.0, 1.0)),
    st.just((1.0, 0.0, 0.0)),
    st.tuples(st.floats(0.0, 2.0), st.floats(0.0, 2.0), st.floats(1e-3, 2.0)),
)


@st.composite
def light_position(draw, c1, r1):
    kind = draw(st.sampled_from(["free", "eye", "plane_centre", "sphere_surface"]))
    if kind == "eye":
        return tuple(HYP_EYE)
    if kind == "plane_centre":  # exactly the centre pixel's hit point
        return (0.0, 0.0, 0.0)
    if kind == "sphere_surface":
        return tuple(np.asarray(c1) + np.array([0.0, 0.0, r1]))
    return draw(vec3)


@st.composite
def hyp_args(draw):
    c1, r1 = draw(vec3), draw(radius_st)
    c2, r2 = draw(vec3), draw(radius_st)
    return (
        c1,
        r1,
        c2,
        r2,
        [draw(rgb01), draw(rgb01)],
        [draw(rgb01), draw(rgb01)],
        [draw(alpha_st), draw(alpha_st)],
        [draw(light_position(c1, r1)) for _ in range(3)],
        [draw(direction) for _ in range(3)],
        [draw(att_st) for _ in range(3)],
        [90.0, draw(st.floats(1.0, 90.0)), 90.0],
        [0.0, draw(st.one_of(st.just(0.0), st.floats(0.0, 30.0))), 0.0],
        [0.0, draw(st.floats(0.0, 50.0)), 0.0],
    )


#: found by this test (a random seed of a mutation audit): a directional light of length
#: 1.9e-253, whose scale's derivative overflowed (NaN gradients of its direction)
TINY_DIRECTION = (
    (-2.7636965243062965, -0.04053779636398591, -2.2250738585072014e-308), 0.44028159249396603,
    (0.8506879869191977, -2.4222171724655324e-232, 2.6590459296024136), 0.05,
    [(0.17014768127400218, 0.25, 0.7245764750666354),
     (0.5404323932640759, 0.2838007305615838, 0.06063954824150654)],
    [(0.31697836243491767, 4.0635581112816354e-197, 0.7333222548408794),
     (0.0348172705537031, 0.47380695553467345, 9.295501811875426e-130)],
    [420.3628677379222, 223.85320195403648],
    [(2.0910882527497004e-276, 1.6223305837483597, 2.6378779117722306), (0.0, 0.0, 5.0),
     (2.9543496397326656, -2.035285819765649, 2.970923207658556)],
    [(0.0, 0.0, -1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.8831373919597486e-253)],
    [(0.0, 0.0, 1.0), (0.0, 0.0, 1.0), (0.0, 0.0, 1.0)], [90.0, 1.9, 90.0], [0.0, 0.0, 0.0],
    [0.0, 2.00001, 0.0])


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(hyp_args())
@example(TINY_DIRECTION)
def test_image_and_gradient_finite(args):
    scene = hyp_scene(*args)
    img, grads = image_and_grad(scene)
    img = np.asarray(img)
    assert img.shape == (HYP_H, HYP_W, 3)
    assert np.all(np.isfinite(img))
    assert np.all((img >= 0) & (img <= 1))
    for leaf in jax.tree_util.tree_leaves(grads):
        assert np.all(np.isfinite(np.asarray(leaf)))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("first", [0.0, -0.0, 1.0, -2.5, np.inf, np.nan])
def test_materialise_is_the_identity(dtype, first):
    # The stored-hits boundary must pass every value through, whatever the first value
    # (its predicate is computed from that value's bits), jitted, differentiated and
    # vmapped, for float and integer leaves.
    from diffphong._safe import materialise

    x = jnp.asarray([first, 3.0, -1.0], dtype)
    i = jnp.asarray([-1, 0, 2], jnp.int32)
    got_x, got_i = jax.jit(materialise)((x, i))
    np.testing.assert_array_equal(np.asarray(got_x), np.asarray(x))
    np.testing.assert_array_equal(np.asarray(got_i), np.asarray(i))
    assert got_x.dtype == x.dtype
    dx = jnp.asarray([0.5, -2.0, 7.0], dtype)
    _, tan = jax.jvp(lambda v: materialise((v, i))[0], (x,), (dx,))
    np.testing.assert_array_equal(np.asarray(tan), np.asarray(dx))
    grad = jax.grad(lambda v: jnp.sum(materialise((v, i))[0] * dx))(jnp.ones(3, dtype))
    np.testing.assert_array_equal(np.asarray(grad), np.asarray(dx))
    batch = jnp.stack([x, -x])
    np.testing.assert_array_equal(np.asarray(jax.vmap(lambda v: materialise((v, i))[0])(batch)),
                                  np.asarray(batch))


@pytest.mark.parametrize("first", [0.0, -0.0, -2.5])
def test_stack3_values_and_derivatives(first):
    # stack3 is np.stack along a new last axis (a scalar component broadcast), in value,
    # forward mode, reverse mode and under vmap, whatever the first value (the stored
    # tangents' predicate is computed from its bits).
    from diffphong._safe import stack3

    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(4, 5))).at[0, 0].set(first)
    y = jnp.asarray(0.5, x.dtype)
    z = jnp.asarray(rng.normal(size=(4, 5)))
    want = np.stack([np.asarray(x), np.full((4, 5), 0.5), np.asarray(z)], axis=-1)
    np.testing.assert_array_equal(np.asarray(jax.jit(stack3)(x, y, z)), want)
    tx, tz = jnp.asarray(rng.normal(size=(4, 5))), jnp.asarray(rng.normal(size=(4, 5)))
    _, tan = jax.jvp(stack3, (x, y, z), (tx, jnp.asarray(2.0, x.dtype), tz))
    np.testing.assert_array_equal(
        np.asarray(tan), np.stack([np.asarray(tx), np.full((4, 5), 2.0), np.asarray(tz)], -1))
    w = jnp.asarray(rng.normal(size=(4, 5, 3)))
    gx, gy, gz = jax.grad(lambda *v: jnp.sum(stack3(*v) * w), argnums=(0, 1, 2))(x, y, z)
    np.testing.assert_allclose(np.asarray(gx), np.asarray(w[..., 0]), rtol=1e-6)
    np.testing.assert_allclose(float(gy), float(np.sum(np.asarray(w[..., 1], np.float64))),
                               rtol=1e-5)
    np.testing.assert_allclose(np.asarray(gz), np.asarray(w[..., 2]), rtol=1e-6)
    gb = jax.vmap(jax.grad(lambda v: jnp.sum(stack3(v, y, z) * w)))(jnp.stack([x, -x]))
    np.testing.assert_allclose(np.asarray(gb), np.stack([np.asarray(w[..., 0])] * 2), rtol=1e-6)


def test_stack3_derivative_is_a_concatenate_and_its_transpose_slices():
    # The value is the one-hot sum (no concatenate, which XLA:CPU would fuse into a
    # per-element branch over the shading); its reverse-mode derivative takes the three
    # channels of the cotangent by slicing, with no reduction over the length-3 axis
    # (the one-hot sum's own transpose: three reductions, ~30x slower on XLA:CPU).
    from diffphong._safe import stack3

    x = jnp.ones((4, 5))
    value = helpers.primitive_counts(jax.make_jaxpr(stack3)(x, x, x).jaxpr)
    assert value["concatenate"] == 0 and value["mul"] == 3
    _, vjp = jax.vjp(stack3, x, x, x)
    backward = helpers.primitive_counts(jax.make_jaxpr(vjp)(jnp.ones((4, 5, 3))).jaxpr)
    assert backward["reduce_sum"] == 0 and backward["cond"] == 1
    assert backward["unstack"] == 1 or backward["slice"] == 3  # (JAX's transpose of stack)


# --------------------------------------------------------------------------------------
# Scene values set by hand, and the lower-level functions' arguments (a review of the
# Python API: these had failed deep inside JAX, or rendered wrong images silently)
# --------------------------------------------------------------------------------------


def test_scene_values_set_by_hand_are_arrays_of_the_right_type_and_shape():
    scene = helpers.example_scene(16, 16)
    kd = np.asarray(scene.materials.kd).tolist()
    kd[0] = [0.6, 0.25, 0.2]
    want = np.asarray(dp.render(eqx.tree_at(lambda s: s.materials.kd, scene,
                                            jnp.asarray(kd, scene.materials.kd.dtype))))
    # a list (eqx.tree_at's usual edit) and a Python float are converted, in the scene's
    # float type: the same image as arrays give
    by_list = eqx.tree_at(lambda s: s.materials.kd, scene, kd)
    np.testing.assert_array_equal(np.asarray(dp.render(by_list)), want)
    fov = float(scene.camera.fov_y)
    by_float = eqx.tree_at(lambda s: s.camera.fov_y, scene, fov)
    np.testing.assert_array_equal(np.asarray(dp.render(by_float)),
                                  np.asarray(dp.render(scene)))
    assert dp.render(by_list).dtype == scene.camera.eye.dtype
    with pytest.raises(ValueError, match=r"scene\.materials\.kd has shape \(1, 3\), not "
                                         r"\(2, 3\)"):
        dp.render(eqx.tree_at(lambda s: s.materials.kd, scene, [[0.6, 0.25, 0.2]]))
    with pytest.raises(TypeError, match=r"scene\.materials\.kd has dtype float16: a "
                                        r"scene's values are float32 or float64"):
        dp.render(eqx.tree_at(lambda s: s.materials.kd, scene,
                              jnp.ones((2, 3), jnp.float16)))
    with pytest.raises(TypeError, match=r"scene\.camera\.eye = 'up': must be an array"):
        dp.render_aux(eqx.tree_at(lambda s: s.camera.eye, scene, "up"))
    for dtype in (jnp.float16, jnp.int32, jnp.bfloat16):
        with pytest.raises(TypeError, match=r"Scene\.astype\(.*\): scenes are float32 or "
                                            r"float64"):
            scene.astype(dtype)
    assert scene.astype(jnp.float32).camera.eye.dtype == jnp.float32


def test_a_camera_set_by_hand_is_checked_as_scene_files_are():
    """SPEC section 1's frame needs target != eye and an up not parallel to target - eye,
    and tan(fov_y / 2) a positive finite number: set by hand (replace_camera,
    eqx.tree_at), a target at the eye had rendered black, an up along the view an image of
    another up, and fov_y = 0, -45 or 200 images of no such camera, silently."""
    scene = helpers.example_scene(8, 6)  # eye (0, 1.5, 5), target (0, 0.5, 0)
    cases = [
        (dict(target=[0.0, 1.5, 5.0]), r"camera\.target = \[0(\.0)?, 1\.5, 5(\.0)?\]: must "
                                       r"differ from eye"),
        (dict(up=[0.0, -2.0, -10.0]), r"camera\.up = \[0(\.0)?, -2(\.0)?, -10(\.0)?\]: must be "
                                      r"non-zero and not parallel to target - eye"),
        (dict(up=[0.0, 0.0, 0.0]), r"camera\.up = .*: must be non-zero"),
    ] + [(dict(fov_y=v), rf"camera\.fov_y = {v:g}(\.0)?: must be in \(0, 180\)")
         for v in (0.0, 180.0, -45.0, 200.0)]
    for change, message in cases:
        bad = scene.replace_camera(**change)
        for call in (dp.render, dp.render_aux, dp.render_nojit, dp.render_planes):
            with pytest.raises(ValueError, match=rf"^scene\.{message}"):
                call(bad)
    # (set by eqx.tree_at, after radiance, which does not use the camera's frame, took it)
    bad = eqx.tree_at(lambda s: s.camera.target, scene, scene.camera.eye)
    d = jnp.asarray([[0.0, -0.2, -1.0]], scene.camera.eye.dtype)
    assert np.isfinite(np.asarray(dp.radiance(bad, bad.camera.eye, d)[0])).all()
    with pytest.raises(ValueError, match=r"camera\.target = .*: must differ from eye"):
        dp.render(bad)
    # a camera near the limit is one
    assert np.isfinite(np.asarray(dp.render(scene.replace_camera(fov_y=179.0)))).all()


def test_a_camera_is_checked_when_other_values_are_traced_and_in_its_own_float_type():
    """A gradient or jit of the materials alone leaves the camera concrete: it is checked
    (fov_y = 200 had rendered under jax.grad). A float32 camera under x64 renders in
    float32: an up 8e-9 rad off the view, parallel there, had been checked in float64 and
    rendered with a frame of rounding noise (r 20 degrees off float64's)."""
    scene = helpers.example_scene(8, 6)
    bad = scene.replace_camera(fov_y=200.0)

    def loss(kd):
        return dp.render(eqx.tree_at(lambda s: s.materials.kd, bad, kd)).sum()

    for f in (jax.grad(loss), jax.jit(loss)):
        with pytest.raises(ValueError, match=r"^scene\.camera\.fov_y = 200(\.0)?: must be in "):
            f(bad.materials.kd)
    eye = np.array([0.1, 1.3, 4.7], np.float32)
    target = np.array([0.3, 0.2, -0.1], np.float32)
    forward = target.astype(np.float64) - eye.astype(np.float64)
    up = (forward * 1.0000001 + np.array([3e-8, -2e-8, 1e-8])).astype(np.float32)
    near = scene.replace_camera(eye=eye.astype(np.float64), target=target.astype(np.float64),
                                up=up.astype(np.float64))
    dp.render(near)  # (float64: 8e-9 rad is a frame)
    with pytest.raises(ValueError, match=r"^scene\.camera\.up = .*: must be non-zero and not "
                                         r"parallel"):
        dp.render(near.astype(jnp.float32))


def test_lower_level_functions_check_their_arguments():
    scene = helpers.example_scene(16, 16)
    eye, d = scene.camera.eye, jnp.asarray([[0.0, -0.2, -1.0]], scene.camera.eye.dtype)
    hit = dp.intersect(eye, d, scene.spheres, scene.planes)
    # (JAX's indexing had clamped a 2-vector to (x, y, y) and dropped a fourth value)
    for call, name in ((lambda: dp.radiance(scene, eye, d[0, :2]), "direction"),
                       (lambda: dp.radiance(scene, eye, jnp.ones(4)), "direction"),
                       (lambda: dp.intersect(eye[:2], d, scene.spheres, scene.planes),
                        "origin"),
                       (lambda: dp.shade(scene, hit, jnp.ones((1, 2)), jnp.zeros(1, int)),
                        "ray_dir")):
        with pytest.raises(ValueError, match=rf"^{name} has shape \([\d, ]+\) and dtype "
                                             rf"\w+: must be an array of numbers whose last "
                                             rf"axis holds x, y, z"):
            call()
    with pytest.raises(TypeError, match="scene must be a diffphong.Scene, not str"):
        dp.radiance("examples/scene.toml", eye, d)
    with pytest.raises(TypeError, match=r"spheres must be a diffphong\.Spheres "
                                        r"\(scene\.spheres\), not Scene"):
        dp.intersect(eye, d, scene, scene.planes)
    with pytest.raises(TypeError, match=r"planes must be a diffphong\.Planes"):
        dp.intersect(eye, d, scene.spheres, scene.spheres)
    with pytest.raises(TypeError, match=r"camera must be a diffphong\.Camera "
                                        r"\(scene\.camera\), not Scene"):
        dp.camera_frame(scene)
    stacked = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), scene.camera)
    with pytest.raises(ValueError, match=r"camera\.eye has shape \(2, 3\), not \(3,\)"):
        dp.generate_rays(stacked)
    with pytest.raises(TypeError, match="material_index = red: must be integer indices"):
        dp.shade(scene, hit, d, "red")
    # the checked arguments still give what they gave: the primary ray of the centre
    # pixel's radiance equals the render's
    np.testing.assert_allclose(dp.shade(scene, hit, d, jnp.zeros(1, int)),
                               dp.radiance(scene, eye, d)[0])


def test_replace_camera_gives_the_scene_a_file_with_that_camera_gives():
    """Another view or size of a loaded scene (a review: width and height are static, so
    eqx.tree_at cannot set them, and replace_options does not take them)."""
    import pathlib

    src = (pathlib.Path(__file__).parents[1] / "examples" / "scene.toml").read_text()
    scene = dp.loads_scene(src)
    moved = scene.replace_camera(width=20, height=16, eye=[0.5, 2, 5], fov_y=40)
    edited = (src.replace("width = 160", "width = 20").replace("height = 120", "height = 16")
              .replace("eye = [0, 1.5, 5]", "eye = [0.5, 2, 5]")
              .replace("fov_y = 45", "fov_y = 40"))
    assert edited != src
    want = dp.loads_scene(edited)
    assert (moved.camera.width, moved.camera.height) == (20, 16)
    assert jax.tree_util.tree_structure(moved) == jax.tree_util.tree_structure(want)
    assert helpers.tree_allclose(moved, want, rtol=0, atol=0)
    assert moved.camera.eye.dtype == scene.camera.eye.dtype
    np.testing.assert_array_equal(np.asarray(dp.render(moved)), np.asarray(dp.render(want)))
    with pytest.raises(TypeError, match=r"replace_camera: unknown camera value\(s\) look_at"):
        scene.replace_camera(look_at=[0, 0, 0])
