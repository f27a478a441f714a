"""``dp.render`` against the independent numpy reference of ``tests/reference.py``.

The reference reads each scene file's TOML itself and evaluates SPEC sections 1-4 (with
README's stated choices) literally in float64; it never calls the renderer's helpers. The
scenes are seeded random ones (1-3 spheres, 0-2 planes of the three file forms, 1-4 lights
of every kind, random attenuation, cones, smooth bands, both models, every render switch)
and a few hand-made ones for what random scenes seldom reach (a camera and a light inside a
sphere, a shadow caster beyond the light or behind the camera, lights below the surface,
90-degree cones). Pixels with a sample near a threshold (silhouettes, shadow and cone edges,
``l . n = 0``; ``reference.render_reference``'s edge mask) are left out: every other pixel
must agree to 1e-9 in float64. Each scene is rendered once by each side and the result
reused.
"""

from __future__ import annotations

import functools
import tomllib

import jax.numpy as jnp
import numpy as np
import pytest

import diffphong as dp
from tests import reference

# (seed, width): heights are drawn with the scene (3/4, 1 or 4/3 of the width). Seeds 8, 51,
# 0 and 4 together cover every feature (test_random_scenes_cover_every_feature).
RANDOM = [(8, 18), (51, 18), (0, 18), (4, 18), (37, 18), (2026, 18)]
FLOAT32 = [(8, 18), (51, 18)]

_MATS = """
[materials.a]
ka = [0.2, 0.1, 0.3]
kd = [0.6, 0.5, 0.2]
ks = [0.7, 0.3, 0.5]
alpha = 12
ke = [0.01, 0.02, 0.0]

[materials.b]
ka = 0.1
kd = [0.2, 0.7, 0.4]
ks = 0.4
alpha = 0.7
"""


def _hand(eye, target, fov, render, body, width=20, height=16):
    camera = (
        f"[camera]\neye = {eye}\ntarget = {target}\nup = [0, 1, 0]\nfov_y = {fov}\n"
        f"width = {width}\nheight = {height}\n"
    )
    return camera + "\n[render]\n" + render + _MATS + body


HAND = {
    # The camera and a light inside a large sphere: two-sided normals, inward shadow offsets.
    "inside": _hand("[0.2, 0.1, 0.3]", "[0, 0, -1]", 90,
                    'shadows = true\nclamp = false\nmodel = "blinn-phong"\n', """
[[spheres]]
center = [0, 0, 0]
radius = 3
material = "a"
[[spheres]]
center = [0.5, -0.5, -1.5]
radius = 0.5
material = "b"
[[lights]]
type = "point"
position = [0.5, 1.5, -0.5]
diffuse = 3
specular = 3
attenuation = [0.5, 0.2, 0.3]
[[lights]]
type = "directional"
direction = [0, -1, -1]
diffuse = 0.5
specular = 0.5
"""),
    # A light inside a sphere over a floor given by points, and a smooth spot.
    "light_in_sphere": _hand("[0, 1.5, 5]", "[0, 0, 0]", 50,
                             "shadows = true\nambient_attenuation = true\n", """
[[spheres]]
center = [0, 1, 0]
radius = 0.8
material = "a"
[[planes]]
points = [[0, -0.5, 0], [0, -0.5, -1], [1, -0.5, 0]]
material = "b"
[[lights]]
type = "point"
position = [0, 1.2, 0.1]
ambient = 0.3
diffuse = 2
specular = 2
[[lights]]
type = "spot"
position = [1.5, 3, 1]
direction = [-1.5, -3.5, -1]
cutoff = 30
exponent = 2
smooth = 10
ambient = 0.2
diffuse = 8
specular = 8
"""),
    # A point light under the floor (l . n < 0 on its top), a 90-degree spot from above.
    "light_below": _hand("[0, 1.5, 5]", "[0, 0, 0]", 50, "samples = 2\n", """
[[spheres]]
center = [0, 0.5, 0]
radius = 0.7
material = "a"
[[planes]]
point = [0, -0.3, 0]
normal = [0, -2, 0]
material = "b"
[[lights]]
type = "point"
position = [1, -2, 1]
diffuse = 5
specular = 5
[[lights]]
type = "spot"
position = [0, 3, 0]
direction = [0, -1, 0]
cutoff = 90
exponent = 0
diffuse = 3
specular = 3
"""),
    # A sphere beyond the point light (no shadow under the light) and one behind the camera
    # (which shadows the directional light).
    "beyond_light": _hand("[0, 2, 4]", "[0, 0, 0]", 70,
                          "shadows = true\nglobal_ambient = 0.05\n", """
[[spheres]]
center = [0, 2.2, 0]
radius = 0.6
material = "a"
[[spheres]]
center = [0.5, 3.2, 3.5]
radius = 0.5
material = "a"
[[planes]]
equation = [0, 1, 0, 0]
material = "b"
[[lights]]
type = "point"
position = [0, 1, 0]
diffuse = 0.3
specular = 0.3
attenuation = [1, 0, 0]
[[lights]]
type = "directional"
direction = [0.1, -1, -0.6]
diffuse = 0.4
specular = 0.4
"""),
    # Hard and smooth 90-degree cones aimed sideways: half the scene behind each spot.
    "spot90_side": _hand("[0, 3, 4]", "[0, 0, 0]", 80,
                         'model = "blinn-phong"\nambient_attenuation = true\nclamp = false\n', """
[[spheres]]
center = [0.3, 0.5, 0]
radius = 0.5
material = "b"
[[planes]]
point = [0, 0, 0]
normal = [0, 1, 0]
material = "a"
[[lights]]
type = "spot"
position = [0.2, 0.3, 0.1]
direction = [1, 0, 0.2]
cutoff = 90
exponent = 0
ambient = 0.5
diffuse = 1
specular = 1
[[lights]]
type = "spot"
position = [-0.5, 0.2, 0.3]
direction = [-1, 0.3, 0]
cutoff = 90
exponent = 3
smooth = 90
ambient = 0.4
diffuse = 1
specular = 1
"""),
}


def _text(key):
    return reference.random_scene_toml(*key) if isinstance(key, tuple) else HAND[key]


@functools.cache
def _reference(key, margin):
    return reference.render_reference(_text(key), margin=margin)


@functools.cache
def _rendered(key, dtype):
    scene = dp.loads_scene(_text(key)).astype(dtype)
    return np.asarray(dp.render(scene), dtype=np.float64)


def _check(key, dtype, margin, rtol):
    ref, edge = _reference(key, margin)
    img = _rendered(key, dtype)
    assert img.shape == ref.shape
    assert edge.mean() < 0.1, f"{edge.sum()} edge pixels"
    err = np.abs(img - ref) / np.maximum(1.0, np.abs(ref))
    err = np.where(edge[..., None], 0.0, err)
    worst = np.unravel_index(np.argmax(err), err.shape)
    assert err.max() <= rtol, (
        f"pixel {worst[:2]} channel {worst[2]}: render {img[worst]!r}, reference {ref[worst]!r}"
    )


@pytest.mark.parametrize("key", RANDOM, ids=[f"seed{s}-w{w}" for s, w in RANDOM])
def test_random_scene_matches_reference(key):
    _check(key, jnp.float64, margin=1e-6, rtol=1e-9)


@pytest.mark.parametrize("key", list(HAND))
def test_hand_made_scene_matches_reference(key):
    _check(key, jnp.float64, margin=1e-6, rtol=1e-9)


@pytest.mark.parametrize("key", FLOAT32, ids=[f"seed{s}-w{w}" for s, w in FLOAT32])
def test_float32_render_matches_reference(key):
    # Edges widened to float32's resolution; values to float32 rounding, which a specular
    # power of alpha ~ 100 amplifies to ~3e-5 (seen in a scan of 30 random scenes).
    _check(key, jnp.float32, margin=1e-3, rtol=1e-4)


def test_random_scenes_cover_every_feature():
    """The fixed seeds exercise every switch, light kind and plane form of the file."""
    seen = set()
    for key in RANDOM:
        data = tomllib.loads(_text(key))
        r = data["render"]
        seen |= {("model", r["model"]), ("clamp", r["clamp"]), ("shadows", r["shadows"]),
                 ("samples", r["samples"]), ("ambient_attenuation", r["ambient_attenuation"])}
        seen |= {("light", li["type"]) for li in data["lights"]}
        seen |= {("smooth", li.get("smooth", 0) > 0) for li in data["lights"]
                 if li["type"] == "spot"}
        seen |= {("plane", next(k for k in p if k != "material")) for p in data.get("planes", [])}
        seen |= {("ke", "ke" in m) for m in data["materials"].values()}
        seen |= {("square", key[1] == data["camera"]["height"])}
    wanted = {("model", "phong"), ("model", "blinn-phong"), ("samples", 1), ("samples", 2),
              ("samples", 3), ("plane", "equation"), ("plane", "points"), ("plane", "point"),
              ("smooth", True), ("smooth", False), ("ke", True), ("square", False)}
    wanted |= {(k, v) for k in ("clamp", "shadows", "ambient_attenuation") for v in (True, False)}
    wanted |= {("light", k) for k in ("ambient", "point", "directional", "spot")}
    assert wanted <= seen, sorted(wanted - seen)


@pytest.mark.parametrize("key", ["beyond_light", "light_in_sphere"])
def test_reference_scenes_have_shadows(key):
    """The shadow checks are not vacuous: turning shadows off changes many pixels."""
    on, _ = _reference(key, 1e-6)
    off, _ = reference.render_reference(
        _text(key).replace("shadows = true", "shadows = false"), margin=1e-6
    )
    assert np.mean(np.abs(on - off).max(axis=-1) > 1e-3) > 0.02
