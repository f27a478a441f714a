"""Scene files: the SPEC section 6 example, plane forms, exact round trips, every error."""

from __future__ import annotations

import math
import os
import re

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import diffphong as dp
from diffphong._scene_io import (
    SceneError,
    dumps_scene,
    load_scene,
    loads_scene,
    save_scene,
    scene_from_dict,
    scene_to_dict,
    shortest_floats,
)
from tests import helpers

EXAMPLE = """\
[camera]
eye = [0, 1.5, 5]
target = [0, 0.5, 0]
up = [0, 1, 0]
fov_y = 45
width = 160
height = 120

[render]                 # every key optional
model = "phong"          # or "blinn-phong"
clamp = true
shadows = false
samples = 1
background = [0, 0, 0]
global_ambient = [0.05, 0.05, 0.05]
ambient_attenuation = false

[materials.red]
ka = 0.1
kd = [0.7, 0.2, 0.2]
ks = 0.5
alpha = 32

[materials.floor]
ka = 0.1
kd = [0.3, 0.6, 0.3]
ks = 0.1
alpha = 8

[[spheres]]
center = [0, 0.5, 0]
radius = 1.0
material = "red"

[[planes]]
equation = [0, 1, 0, 0.5]
material = "floor"

[[lights]]
type = "point"
position = [3, 4, 3]
ambient = 0.1
diffuse = 20
specular = 20
attenuation = [0, 0, 1]

[[lights]]
type = "directional"
direction = [-1, -1, -0.5]
diffuse = [0.3, 0.3, 0.4]
specular = 0.2
"""

CAMERA = """\
[camera]
eye = [0, 1.5, 5]
target = [0, 0.5, 0]
up = [0, 1, 0]
fov_y = 45
width = 16
height = 12
"""

MATERIAL = """\
[materials.red]
ka = 0.1
kd = [0.7, 0.2, 0.2]
ks = 0.5
alpha = 32
"""


def a(x):
    return np.asarray(x)


def assert_leaves_identical(s1, s2):
    """Same tree structure (static fields included) and bit-identical float64 leaves."""
    l1, t1 = jax.tree_util.tree_flatten(s1)
    l2, t2 = jax.tree_util.tree_flatten(s2)
    assert t1 == t2
    assert len(l1) == len(l2)
    for x, y in zip(l1, l2):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype == np.float64
        assert x.shape == y.shape
        assert x.tobytes() == y.tobytes()


def light_scene(light_toml: str) -> dp.Scene:
    return loads_scene(CAMERA + "[[lights]]\n" + light_toml, "scene.toml")


def plane_scene(plane_toml: str) -> dp.Scene:
    return loads_scene(
        CAMERA + MATERIAL + '[[planes]]\nmaterial = "red"\n' + plane_toml, "scene.toml"
    )


def fails(text: str, pattern: str, source="scene.toml"):
    """Loading ``text`` raises a SceneError whose message contains ``pattern`` (literally)."""
    with pytest.raises(SceneError, match=re.escape(pattern)) as info:
        loads_scene(text, source)
    return str(info.value)


# --------------------------------------------------------------------------------------
# The SPEC example, value by value
# --------------------------------------------------------------------------------------


def test_example_every_value():
    s = loads_scene(EXAMPLE, "scene.toml")
    c = s.camera
    np.testing.assert_array_equal(a(c.eye), [0, 1.5, 5])
    np.testing.assert_array_equal(a(c.target), [0, 0.5, 0])
    np.testing.assert_array_equal(a(c.up), [0, 1, 0])
    assert float(c.fov_y) == 45.0
    assert (c.width, c.height) == (160, 120)
    assert isinstance(c.width, int) and isinstance(c.height, int)

    o = s.options
    assert o.model == "phong"
    assert o.clamp is True and o.shadows is False and o.ambient_attenuation is False
    assert o.samples == 1
    np.testing.assert_array_equal(a(o.background), [0, 0, 0])
    np.testing.assert_array_equal(a(o.global_ambient), [0.05, 0.05, 0.05])

    m = s.materials
    assert m.names == ("red", "floor")
    np.testing.assert_array_equal(a(m.ka), [[0.1] * 3, [0.1] * 3])
    np.testing.assert_array_equal(a(m.kd), [[0.7, 0.2, 0.2], [0.3, 0.6, 0.3]])
    np.testing.assert_array_equal(a(m.ks), [[0.5] * 3, [0.1] * 3])
    np.testing.assert_array_equal(a(m.alpha), [32, 8])
    np.testing.assert_array_equal(a(m.ke), np.zeros((2, 3)))

    assert len(s.spheres) == 1
    np.testing.assert_array_equal(a(s.spheres.center), [[0, 0.5, 0]])
    np.testing.assert_array_equal(a(s.spheres.radius), [1.0])
    assert s.spheres.material == (0,)

    assert len(s.planes) == 1
    np.testing.assert_array_equal(a(s.planes.equation), [[0, 1, 0, 0.5]])
    assert s.planes.material == (1,)

    L = s.lights
    assert L.kind == ("point", "directional")
    np.testing.assert_array_equal(a(L.position), [[3, 4, 3], [0, 0, 0]])
    np.testing.assert_array_equal(a(L.direction), [[0, 0, 0], [-1, -1, -0.5]])
    np.testing.assert_array_equal(a(L.ambient), [[0.1] * 3, [0, 0, 0]])
    np.testing.assert_array_equal(a(L.diffuse), [[20] * 3, [0.3, 0.3, 0.4]])
    np.testing.assert_array_equal(a(L.specular), [[20] * 3, [0.2] * 3])
    np.testing.assert_array_equal(a(L.attenuation), [[0, 0, 1], [0, 0, 1]])
    np.testing.assert_array_equal(a(L.cutoff), [90, 90])
    np.testing.assert_array_equal(a(L.exponent), [0, 0])
    np.testing.assert_array_equal(a(L.smooth), [0, 0])


def test_example_matches_python_api_scene():
    """The file and the scene built by hand in tests/helpers.py are the same pytree."""
    s = loads_scene(EXAMPLE)
    assert_leaves_identical(s, helpers.example_scene(width=160, height=120))


def test_example_renders():
    s = loads_scene(
        EXAMPLE.replace("width = 160", "width = 16").replace("height = 120", "height = 12")
    )
    img = np.asarray(dp.render(s))
    assert img.shape == (12, 16, 3)
    assert np.all(np.isfinite(img)) and img.max() > 0
    np.testing.assert_array_equal(img, np.asarray(dp.render(helpers.example_scene(16, 12))))


def test_defaults():
    s = loads_scene(
        CAMERA
        + MATERIAL
        + '[[lights]]\ntype = "point"\nposition = [1, 2, 3]\n'
        + '[[lights]]\ntype = "spot"\nposition = [0, 5, 0]\ndirection = [0, -1, 0]\n'
        + "cutoff = 30\n"
        + '[[lights]]\ntype = "ambient"\nambient = [0.1, 0.2, 0.3]\n'
    )
    o = s.options
    assert (o.model, o.clamp, o.shadows, o.samples, o.ambient_attenuation) == (
        "phong",
        True,
        False,
        1,
        False,
    )
    np.testing.assert_array_equal(a(o.background), [0, 0, 0])
    np.testing.assert_array_equal(a(o.global_ambient), [0, 0, 0])
    np.testing.assert_array_equal(a(s.materials.ke), [[0, 0, 0]])
    # the same defaults for keys missing from a [render] table that is there (SPEC 4)
    partial = loads_scene(CAMERA + MATERIAL + "[render]\nsamples = 2\n").options
    assert (partial.model, partial.clamp, partial.shadows, partial.samples,
            partial.ambient_attenuation) == ("phong", True, False, 2, False)
    L = s.lights
    assert L.kind == ("point", "spot", "ambient")
    np.testing.assert_array_equal(a(L.attenuation), [[0, 0, 1]] * 3)
    np.testing.assert_array_equal(a(L.ambient), [[0, 0, 0], [0, 0, 0], [0.1, 0.2, 0.3]])
    np.testing.assert_array_equal(a(L.diffuse), np.zeros((3, 3)))
    np.testing.assert_array_equal(a(L.specular), np.zeros((3, 3)))
    np.testing.assert_array_equal(a(L.cutoff), [90, 30, 90])
    np.testing.assert_array_equal(a(L.exponent), [0, 0, 0])
    np.testing.assert_array_equal(a(L.smooth), [0, 0, 0])
    assert len(s.spheres) == 0 and len(s.planes) == 0


def test_render_options_read():
    s = loads_scene(
        CAMERA
        + '[render]\nmodel = "blinn-phong"\nclamp = false\nshadows = true\nsamples = 3\n'
        + "background = 0.25\nglobal_ambient = [0.1, 0.2, 0.3]\nambient_attenuation = true\n"
    )
    o = s.options
    assert (o.model, o.clamp, o.shadows, o.samples, o.ambient_attenuation) == (
        "blinn-phong",
        False,
        True,
        3,
        True,
    )
    np.testing.assert_array_equal(a(o.background), [0.25] * 3)
    np.testing.assert_array_equal(a(o.global_ambient), [0.1, 0.2, 0.3])


def test_spot_light_values():
    s = light_scene(
        'type = "spot"\nposition = [1, 2, 3]\ndirection = [0, -1, 0]\ncutoff = 40\n'
        "exponent = 2.5\nsmooth = 10\nattenuation = [1, 0.5, 0.25]\ndiffuse = 3\n"
    )
    L = s.lights
    np.testing.assert_array_equal(a(L.position), [[1, 2, 3]])
    np.testing.assert_array_equal(a(L.direction), [[0, -1, 0]])
    np.testing.assert_array_equal(a(L.cutoff), [40])
    np.testing.assert_array_equal(a(L.exponent), [2.5])
    np.testing.assert_array_equal(a(L.smooth), [10])
    np.testing.assert_array_equal(a(L.attenuation), [[1, 0.5, 0.25]])
    np.testing.assert_array_equal(a(L.diffuse), [[3, 3, 3]])


def test_materials_kept_in_file_order_even_unused():
    s = loads_scene(
        CAMERA
        + "[materials.zeta]\nka = 0\nkd = 0\nks = 0\nalpha = 1\nke = [0.5, 0, 2]\n"
        + MATERIAL
        + "[materials.alpha]\nka = 1\nkd = 1\nks = 1\nalpha = 0.5\n"
        + '[[spheres]]\ncenter = [0, 0, 0]\nradius = 1\nmaterial = "alpha"\n'
    )
    assert s.materials.names == ("zeta", "red", "alpha")
    assert s.spheres.material == (2,)
    np.testing.assert_array_equal(a(s.materials.ke[0]), [0.5, 0, 2])


def test_empty_scene_no_objects_no_materials():
    s = loads_scene(CAMERA)
    assert len(s.spheres) == len(s.planes) == len(s.lights) == 0
    assert s.materials.names == ()
    assert a(s.materials.kd).shape == (0, 3)
    assert a(s.planes.equation).shape == (0, 4)
    assert_leaves_identical(loads_scene(dumps_scene(s)), s)


def test_scene_from_dict_accepts_tuples_and_arrays():
    d = {
        "camera": {
            "eye": (0, 0, 5),
            "target": np.array([0.0, 0.0, 0.0]),
            "up": [0, 1, 0],
            "fov_y": 60,
            "width": 8,
            "height": 6,
        }
    }
    s = scene_from_dict(d)
    np.testing.assert_array_equal(a(s.camera.eye), [0, 0, 5])


# --------------------------------------------------------------------------------------
# Plane forms
# --------------------------------------------------------------------------------------


def test_plane_equation_form_as_is():
    s = plane_scene("equation = [1, -2, 0.5, 3]\n")
    np.testing.assert_array_equal(a(s.planes.equation), [[1, -2, 0.5, 3]])


def test_plane_points_form():
    # p1 - p0 = (1, 0, 0), p2 - p0 = (0, 0, -1); cross = (0*-1 - 0*0, 0*0 - 1*-1, 1*0 - 0*0)
    # = (0, 1, 0): the +y floor through y = 0.
    s = plane_scene("points = [[0, 0, 0], [1, 0, 0], [0, 0, -1]]\n")
    np.testing.assert_array_equal(a(s.planes.equation), [[0, 1, 0, 0]])
    # The same, lifted to y = 2: n = (0, 1, 0), d = -n . p0 = -2.
    s = plane_scene("points = [[0, 2, 0], [1, 2, 0], [0, 2, -1]]\n")
    np.testing.assert_array_equal(a(s.planes.equation), [[0, 1, 0, -2]])


def test_plane_points_order_sets_orientation():
    # Swapping p1 and p2 flips the normal to (0, -1, 0); d = -n . p0 = 2.
    s = plane_scene("points = [[0, 2, 0], [0, 2, -1], [1, 2, 0]]\n")
    np.testing.assert_array_equal(a(s.planes.equation), [[0, -1, 0, 2]])


def test_plane_points_unnormalised_general():
    # p0 = (1, 0, 0), p1 = (0, 2, 0), p2 = (0, 0, 3): e1 = (-1, 2, 0), e2 = (-1, 0, 3);
    # cross = (2*3 - 0*0, 0*-1 - -1*3, -1*0 - 2*-1) = (6, 3, 2); d = -(6*1) = -6.
    s = plane_scene("points = [[1, 0, 0], [0, 2, 0], [0, 0, 3]]\n")
    np.testing.assert_array_equal(a(s.planes.equation), [[6, 3, 2, -6]])


def test_plane_point_normal_form():
    # n = (0, 0, 2), d = -n . (1, 2, 3) = -6.
    s = plane_scene("point = [1, 2, 3]\nnormal = [0, 0, 2]\n")
    np.testing.assert_array_equal(a(s.planes.equation), [[0, 0, 2, -6]])


def test_plane_points_written_back_as_equation():
    s = plane_scene("points = [[0, 2, 0], [1, 2, 0], [0, 2, -1]]\n")
    d = scene_to_dict(s)
    assert d["planes"] == [{"equation": [0.0, 1.0, 0.0, -2.0], "material": "red"}]
    assert "points" not in dumps_scene(s)


# --------------------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------------------


def awkward_scene() -> dp.Scene:
    """Every light type, equal and unequal channels, floats that need all 17 digits."""
    third = 1.0 / 3.0
    return dp.Scene(
        dp.Camera(
            [0.1 + 0.2, 1e-300, 5.000000000000001], [0, 0.5, -0.0], [0, 1, 0], math.pi * 10, 33, 17
        ),
        dp.Materials(
            ka=[[third] * 3, [0.1, 0.2, 0.30000000000000004]],
            kd=[[0.7, 0.2, 0.2], [2**-1074, 0.5, 1.0]],
            ks=[[0.5] * 3, [0.0, -0.0, 0.0]],
            alpha=[32.000000000000004, 1e-7],
            ke=[[0, 0, 0], [1e30, 0.25, third]],
            names=("red", "floor"),
        ),
        dp.Spheres([[0, 0.5, 0], [third, -third, 2 * third]], [1.0, 0.1 + 0.7], [0, 1]),
        dp.Planes([[0, 1, 0, 0.5], [third, 0.0, -2.0, 1e-12]], [1, 0]),
        dp.Lights(
            ("point", "directional", "spot", "ambient"),
            position=[[3, 4, 3], [0, 0, 0], [1.1, 2.2, 3.3], [0, 0, 0]],
            direction=[[0, 0, 0], [-1, -1, -0.5], [0, -1, third], [0, 0, 0]],
            ambient=[[0.1] * 3, [0] * 3, [third] * 3, [0.01, 0.02, 0.03]],
            diffuse=[[20] * 3, [0.3, 0.3, 0.4], [7.000000000000001] * 3, [0] * 3],
            specular=[[20] * 3, [0.2] * 3, [1e-5, 2e-5, 3e-5], [0] * 3],
            attenuation=[[0.1, 0.2, 0.7], [0, 0, 1], [1, 0, 1e-3], [0, 0, 1]],
            cutoff=[90, 90, 33.333333333333336, 90],
            exponent=[0, 0, 2.2, 0],
            smooth=[0, 0, third * 10, 0],
        ),
        dp.RenderOptions(
            background=[0.1, 0.2, 0.3],
            global_ambient=third,
            model="blinn-phong",
            clamp=False,
            shadows=True,
            samples=2,
            ambient_attenuation=True,
        ),
    )


def test_round_trip_bit_exact():
    s = awkward_scene()
    text = dumps_scene(s)
    back = loads_scene(text)
    assert_leaves_identical(back, s)
    assert dumps_scene(back) == text


def test_round_trip_through_dict_and_example():
    s = loads_scene(EXAMPLE)
    assert_leaves_identical(scene_from_dict(scene_to_dict(s)), s)
    assert_leaves_identical(loads_scene(dumps_scene(s)), s)


def test_round_trip_float32_scene():
    s32 = awkward_scene().astype(np.float32)
    text = dumps_scene(s32)
    back = loads_scene(text).astype(np.float32)
    for x, y in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(s32)):
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()


def test_float32_scene_written_in_short_decimals():
    """With ``short_floats`` (fitted scenes) a float32 scene's values are written as their
    shortest decimal forms: the example's text is the float64 scene's, not
    0.10000000149011612 for ka = 0.1 (an audit), and any float32 value reads back as
    itself in float32. By default they are written exactly (ground truth read in float64
    is the value rendered in float32)."""
    s64 = loads_scene(EXAMPLE)
    s32 = s64.astype(np.float32)
    assert dumps_scene(s32, short_floats=True) == dumps_scene(s64)
    assert "ka = 0.1\n" in dumps_scene(s32, short_floats=True)
    assert "ka = 0.10000000149011612\n" in dumps_scene(s32)
    assert dumps_scene(s64, short_floats=True) == dumps_scene(s64)  # float64 untouched
    bits = np.random.default_rng(0).integers(0, 2**32, 20000, dtype=np.uint64)
    x = bits.astype(np.uint32).view(np.float32)
    x = np.concatenate([x[np.isfinite(x)], np.float32([0.0, -0.0, 1e-45, 3.4028235e38])])
    back = shortest_floats(x).astype(np.float32)
    assert back.tobytes() == x.tobytes()


def test_written_form():
    text = dumps_scene(loads_scene(EXAMPLE))
    d = scene_to_dict(loads_scene(EXAMPLE))
    # Equal channels become a scalar; unequal stay a list.
    assert d["materials"]["red"]["ka"] == 0.1
    assert d["materials"]["red"]["kd"] == [0.7, 0.2, 0.2]
    # Lights carry only the keys of their type; [render] is complete.
    assert set(d["lights"][0]) == {
        "type",
        "position",
        "ambient",
        "diffuse",
        "specular",
        "attenuation",
    }
    assert set(d["lights"][1]) == {"type", "direction", "ambient", "diffuse", "specular"}
    assert set(d["render"]) == {
        "model",
        "clamp",
        "shadows",
        "samples",
        "background",
        "global_ambient",
        "ambient_attenuation",
    }
    assert "kd = [0.7, 0.2, 0.2]" in text
    assert isinstance(d["camera"]["width"], int)
    for v in jax.tree_util.tree_leaves(d):
        assert type(v) in (float, int, bool, str)
    ambient_only = scene_to_dict(light_scene('type = "ambient"\nambient = 0.5\n'))
    assert ambient_only["lights"] == [{"type": "ambient", "ambient": 0.5}]


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
unit = st.floats(0.0, 1.0)
positive = st.floats(min_value=1e-300, max_value=1e300)
# positions and radii: squared distances must stay finite (the loader's limit in float64,
# this test's precision, is sqrt(max) / 4 = 3.35e153)
coordinate = st.floats(-1e153, 1e153)


@settings(max_examples=30, deadline=None)
@given(
    eye=st.tuples(coordinate, coordinate, coordinate),
    ka=st.tuples(unit, unit, unit),
    alpha=positive,
    center=st.tuples(coordinate, coordinate, coordinate),
    radius=st.floats(min_value=1.000001e-6, max_value=1e153),  # files refuse <= 1e-6
    eq=st.tuples(st.floats(0.5, 2.0), finite, finite, finite),
    position=st.tuples(coordinate, coordinate, coordinate),
    att=st.tuples(positive, unit, unit),
    cutoff=st.floats(1e-6, 90.0),
)
def test_round_trip_property(eye, ka, alpha, center, radius, eq, position, att, cutoff):
    s = dp.Scene(
        # (the target one unit along x had been lost in large eyes, and 60 % of the
        # examples returned before any check: an audit)
        dp.Camera(eye, [eye[0] + max(1.0, abs(eye[0])), eye[1], eye[2]], [0, 1, 0], 40, 4, 3),
        dp.Materials(ka=[ka], kd=[ka], ks=[ka], alpha=[alpha], ke=[ka], names=("m",)),
        dp.Spheres([center], [radius], [0]),
        dp.Planes([eq], [0]),
        dp.Lights(
            ("spot",),
            position=[position],
            direction=[[0, -1, 0]],
            attenuation=[att],
            cutoff=[cutoff],
            smooth=[cutoff / 2],
        ),
        dp.RenderOptions(),
    )
    assert_leaves_identical(loads_scene(dumps_scene(s)), s)


# --------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------


def test_save_and_load(tmp_path):
    s = awkward_scene()
    path = tmp_path / "scene.toml"
    save_scene(s, path)
    assert_leaves_identical(load_scene(path), s)
    assert os.listdir(tmp_path) == ["scene.toml"]


def test_save_refuses_to_overwrite(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text("keep me")
    with pytest.raises(FileExistsError, match=re.escape(str(path))) as info:
        save_scene(loads_scene(EXAMPLE), path)
    assert "--force" in str(info.value)
    assert path.read_text() == "keep me"
    save_scene(loads_scene(EXAMPLE), path, overwrite=True)
    assert_leaves_identical(load_scene(str(path)), loads_scene(EXAMPLE))
    assert os.listdir(tmp_path) == ["scene.toml"]


def test_save_refuses_a_scene_that_would_not_load(tmp_path):
    """A review: values the constructors do not check (a negative radius, alpha 0, NaN) had
    been written into files that load_scene refuses."""
    import equinox as eqx

    good = loads_scene(EXAMPLE)
    path = tmp_path / "scene.toml"
    for edit, message in (
            (lambda s: eqx.tree_at(lambda q: q.spheres.radius, s, -s.spheres.radius),
             r"\[\[spheres\]\] #0 radius = -1(\.0)?: must be > 0"),
            (lambda s: eqx.tree_at(lambda q: q.materials.alpha, s, 0 * s.materials.alpha),
             r"alpha = 0(\.0)?: must be > 0"),
            (lambda s: eqx.tree_at(lambda q: q.camera.fov_y, s, s.camera.fov_y * np.nan),
             r"fov_y = nan")):
        with pytest.raises(SceneError, match=rf"^{re.escape(str(path))}: not written: .*"
                                             rf"{message}.*\(load_scene would refuse"):
            save_scene(edit(good), path)
        assert not path.exists()
    with pytest.raises(TypeError, match=re.escape("save_scene(scene, path): the arguments "
                                                  "are the other way round")):
        save_scene(path, good)


def test_save_checks_the_file_written_also_for_a_scene_the_loader_returned(tmp_path):
    """save_scene reads back the text it writes: a scene that loaded need not load again
    (a float64 scene's 1e39, x64 switched off since; a review: it had been written, and
    load_scene refused the file). And a float32 fov_y that rounds to 180 is refused where
    it is read (it had loaded as 180.0, and its image had been of tan(fov_y / 2) < 0)."""
    path = tmp_path / "scene.toml"
    s = loads_scene(EXAMPLE.replace("diffuse = 20", "diffuse = 1e39", 1))  # (x64: float64)
    with jax.enable_x64(False):
        with pytest.raises(SceneError, match=r"not written: .*diffuse = 1e\+39: must lie "
                                             r"within float32's range"):
            save_scene(s, path)
        assert not path.exists()
        text = re.sub(r"fov_y = .*", "fov_y = 179.999999", EXAMPLE)
        with pytest.raises(SceneError, match=r"\[camera\] fov_y = 179\.999999: must be in "
                                             r"\(0, 180\) \(180\.0 as a float32\)"):
            loads_scene(text)
        loads_scene(re.sub(r"fov_y = .*", "fov_y = 179.99999", EXAMPLE))  # (179.99998)
    assert float(loads_scene(text).camera.fov_y) == 179.999999  # (float64: not 180)


def test_save_into_a_directory_or_a_missing_one_is_a_clear_error(tmp_path):
    (tmp_path / "d.toml").mkdir()
    for overwrite in (False, True):  # not "pass --force", which could not help
        with pytest.raises(IsADirectoryError, match=re.escape(f"{tmp_path / 'd.toml'}: is a "
                                                              "directory")):
            save_scene(loads_scene(EXAMPLE), tmp_path / "d.toml", overwrite=overwrite)
    missing = tmp_path / "nodir" / "s.toml"
    with pytest.raises(FileNotFoundError, match=re.escape(
            f"{missing}: directory {tmp_path / 'nodir'} does not exist")):
        save_scene(loads_scene(EXAMPLE), missing)
    assert os.listdir(tmp_path) == ["d.toml"]


def test_save_failure_leaves_no_temp_file(tmp_path, monkeypatch):
    path = tmp_path / "scene.toml"

    def broken_replace(src, dst):
        raise OSError("disk on fire")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk on fire"):
        save_scene(loads_scene(EXAMPLE), path)
    assert os.listdir(tmp_path) == []


def test_missing_file(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(SceneError, match=re.escape(f"{path}: no such file")):
        load_scene(path)


def test_file_errors_name_the_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(EXAMPLE.replace("ka = 0.1\nkd = [0.7", "ka = 1.5\nkd = [0.7"))
    with pytest.raises(SceneError, match=re.escape(f"{path}: [materials.red] ka = 1.5")):
        load_scene(path)


# --------------------------------------------------------------------------------------
# Errors: one test each; the message names the table, the key and the value
# --------------------------------------------------------------------------------------


def test_error_toml_syntax():
    msg = fails("[camera\neye = [0, 0, 0]\n", "scene.toml: TOML syntax error: ")
    assert "line 1" in msg


def test_error_unknown_key_lists_allowed():
    fails(
        EXAMPLE.replace("alpha = 32", "alpha = 32\nshine = 3"),
        "scene.toml: [materials.red] shine = 3: unknown key (allowed: ka, kd, ks, alpha, ke)",
    )
    fails(
        EXAMPLE.replace("fov_y = 45", "fov_y = 45\nfov = 3"),
        "[camera] fov = 3: unknown key (allowed: eye, target, up, fov_y, width, height)",
    )
    fails(
        EXAMPLE.replace("samples = 1", "samples = 1\nspp = 4"),
        "[render] spp = 4: unknown key (allowed: model, clamp, shadows, samples,",
    )
    fails(
        EXAMPLE.replace("radius = 1.0", "radius = 1.0\nradii = 2"),
        "[[spheres]] #0 radii = 2: unknown key (allowed: center, radius, material)",
    )


def test_error_unknown_top_level_table():
    fails(
        EXAMPLE + "\n[cameras]\nx = 1\n",
        "scene.toml: [cameras]: unknown table (allowed: camera, render, materials, spheres,"
        " planes, lights)",
    )
    fails(EXAMPLE + "\n[[sphere]]\nx = 1\n", "[[sphere]]: unknown table (allowed: camera")


def test_error_key_not_used_by_light_type():
    fails(
        light_scene_text('type = "directional"\ndirection = [0, -1, 0]\nposition = [1, 2, 3]\n'),
        "[[lights]] #2 (directional) position = [1, 2, 3]: not used by a directional light "
        "(allowed for a directional light: type, direction, ambient, diffuse, specular)",
    )


def test_error_ambient_light_rejects_diffuse():
    fails(
        light_scene_text('type = "ambient"\nambient = 0.2\ndiffuse = 1\n'),
        "[[lights]] #2 (ambient) diffuse = 1: not used by an ambient light "
        "(allowed for an ambient light: type, ambient)",
    )


def test_error_wrong_type_string_for_number():
    fails(
        EXAMPLE.replace("radius = 1.0", 'radius = "big"'),
        '[[spheres]] #0 radius = "big": must be a number, not a string',
    )


def test_error_wrong_type_2_vector():
    fails(
        EXAMPLE.replace("eye = [0, 1.5, 5]", "eye = [0, 1.5]"),
        "[camera] eye = [0, 1.5]: must be a list of 3 numbers, not 2",
    )
    fails(
        EXAMPLE.replace("kd = [0.7, 0.2, 0.2]", 'kd = "red"'),
        '[materials.red] kd = "red": must be a number or a list of 3 numbers (RGB)',
    )


def test_error_wrong_type_table():
    fails("spheres = 3\n" + CAMERA, "scene.toml: spheres = 3: must be an array of tables")
    fails('camera = "here"\n', 'scene.toml: camera = "here": must be a table ([camera])')


def test_error_ka_above_one():
    fails(
        EXAMPLE.replace("ka = 0.1\nkd = [0.7", "ka = 1.5\nkd = [0.7"),
        "scene.toml: [materials.red] ka = 1.5: must be in [0, 1]",
    )
    fails(
        EXAMPLE.replace("kd = [0.7, 0.2, 0.2]", "kd = [0.7, -0.2, 0.2]"),
        "[materials.red] kd = [0.7, -0.2, 0.2]: must be in [0, 1]",
    )


def test_error_alpha_not_positive():
    fails(EXAMPLE.replace("alpha = 32", "alpha = 0"), "[materials.red] alpha = 0: must be > 0")
    fails(
        EXAMPLE.replace("alpha = 8", "alpha = -1.5"), "[materials.floor] alpha = -1.5: must be > 0"
    )


def test_error_missing_material_key():
    fails(
        EXAMPLE.replace("alpha = 32\n", ""),
        "[materials.red] alpha missing (required keys: ka, kd, ks, alpha)",
    )


def test_error_radius_not_positive():
    fails(EXAMPLE.replace("radius = 1.0", "radius = 0"), "[[spheres]] #0 radius = 0: must be > 0")
    fails(
        EXAMPLE.replace("radius = 1.0", "radius = -2.5"),
        "[[spheres]] #0 radius = -2.5: must be > 0",
    )


def test_error_attenuation_all_zero():
    fails(
        EXAMPLE.replace("attenuation = [0, 0, 1]", "attenuation = [0, 0, 0]"),
        "[[lights]] #0 (point) attenuation = [0, 0, 0]: must not be all zero",
    )


def test_error_attenuation_negative():
    fails(
        EXAMPLE.replace("attenuation = [0, 0, 1]", "attenuation = [1, -0.5, 1]"),
        "[[lights]] #0 (point) attenuation = [1, -0.5, 1]: must be >= 0",
    )


def test_error_negative_light_component():
    fails(
        EXAMPLE.replace("specular = 0.2", "specular = -0.2"),
        "[[lights]] #1 (directional) specular = -0.2: must be >= 0",
    )


SPOT = 'type = "spot"\nposition = [0, 5, 0]\ndirection = [0, -1, 0]\n'


def light_scene_text(light: str) -> str:
    return EXAMPLE + "\n[[lights]]\n" + light  # the new light is #2


def test_error_cutoff_out_of_range():
    fails(
        light_scene_text(SPOT + "cutoff = 120\n"),
        "scene.toml: [[lights]] #2 (spot) cutoff = 120: must be in (0, 90]",
    )
    fails(light_scene_text(SPOT + "cutoff = 0\n"), "[[lights]] #2 (spot) cutoff = 0: must be in")
    # 90 itself is allowed.
    s = loads_scene(light_scene_text(SPOT + "cutoff = 90\n"))
    assert float(s.lights.cutoff[2]) == 90.0


def test_error_cutoff_missing():
    fails(
        light_scene_text(SPOT),
        "[[lights]] #2 (spot) cutoff missing (required keys: position, direction, cutoff)",
    )


def test_error_smooth_above_cutoff():
    fails(
        light_scene_text(SPOT + "cutoff = 20\nsmooth = 30\n"),
        "[[lights]] #2 (spot) smooth = 30: must be in [0, cutoff] = [0, 20]",
    )


def test_error_exponent_negative():
    fails(
        light_scene_text(SPOT + "cutoff = 20\nexponent = -1\n"),
        "[[lights]] #2 (spot) exponent = -1: must be >= 0",
    )


def test_error_zero_light_direction():
    fails(
        EXAMPLE.replace("direction = [-1, -1, -0.5]", "direction = [0, 0, 0]"),
        "[[lights]] #1 (directional) direction = [0, 0, 0]: must not be zero",
    )


def test_error_dangling_material():
    fails(
        EXAMPLE.replace('material = "red"', 'material = "blue"'),
        'scene.toml: [[spheres]] #0 material = "blue": no such material (defined: floor, red)',
    )
    fails(
        EXAMPLE.replace('material = "floor"', 'material = "wood"'),
        '[[planes]] #0 material = "wood": no such material (defined: floor, red)',
    )


def test_error_collinear_plane_points():
    fails(
        CAMERA + MATERIAL + '[[planes]]\nmaterial = "red"\n'
        "points = [[0, 0, 0], [1, 1, 1], [2, 2, 2]]\n",
        "[[planes]] #0 points = [[0, 0, 0], [1, 1, 1], [2, 2, 2]]: the three points are collinear",
    )
    fails(
        CAMERA + MATERIAL + '[[planes]]\nmaterial = "red"\n'
        "points = [[1, 0, 0], [1, 0, 0], [0, 0, 1]]\n",
        "[[planes]] #0 points = [[1, 0, 0], [1, 0, 0], [0, 0, 1]]: the three points are collinear",
    )


def test_error_zero_plane_normal():
    fails(
        CAMERA + MATERIAL + '[[planes]]\nmaterial = "red"\npoint = [0, 0, 0]\nnormal = [0, 0, 0]\n',
        "[[planes]] #0 normal = [0, 0, 0]: must not be zero",
    )
    fails(
        EXAMPLE.replace("equation = [0, 1, 0, 0.5]", "equation = [0, 0, 0, 1]"),
        "[[planes]] #0 equation = [0, 0, 0, 1]: (a, b, c) must not be all zero",
    )


def test_error_plane_forms_not_exactly_one():
    fails(
        EXAMPLE.replace(
            "equation = [0, 1, 0, 0.5]",
            "equation = [0, 1, 0, 0.5]\npoint = [0, 0, 0]\nnormal = [0, 1, 0]",
        ),
        "[[planes]] #0 give exactly one of equation, points, or point + normal "
        "(got equation, point, normal)",
    )
    fails(
        EXAMPLE.replace("equation = [0, 1, 0, 0.5]", "point = [0, 0, 0]"),
        "[[planes]] #0 point = [0, 0, 0]: needs normal as well",
    )
    fails(
        EXAMPLE.replace("equation = [0, 1, 0, 0.5]\n", ""),
        "[[planes]] #0 no plane given: give exactly one of",
    )


def test_error_missing_camera():
    fails(
        EXAMPLE[EXAMPLE.index("[render]") :],
        "scene.toml: [camera] missing (required keys: eye, target, up, fov_y, width, height)",
    )
    fails(MATERIAL, "scene.toml: [camera] missing (required keys: eye, target, up,")


def test_error_missing_camera_key():
    fails(
        EXAMPLE.replace("fov_y = 45\n", ""),
        "[camera] fov_y missing (required keys: eye, target, up, fov_y, width, height)",
    )


def test_error_camera_eye_equals_target():
    fails(
        EXAMPLE.replace("target = [0, 0.5, 0]", "target = [0, 1.5, 5]"),
        "[camera] target = [0, 1.5, 5]: must differ from eye = [0.0, 1.5, 5.0]",
    )


def test_error_camera_up_parallel():
    fails(
        EXAMPLE.replace("up = [0, 1, 0]", "up = [0, -2, -10]"),
        "[camera] up = [0, -2, -10]: must be non-zero and not parallel to target - eye",
    )


def test_values_are_checked_against_the_working_float_type():
    """This process computes in float64 (conftest): its limits are float64's; the float32
    ones are checked in a float32 process below."""
    limit = math.sqrt(np.finfo(np.float64).max) / 4  # squared distances stay finite
    fails(EXAMPLE.replace("radius = 1.0", "radius = 1e200"),
          f"[[spheres]] #0 radius = 1e+200: must lie within +-{limit:.3g} (squared "
          "distances overflow float64 beyond)")
    fails(EXAMPLE.replace("direction = [-1, -1, -0.5]", "direction = [0, -1e-320, 0]"),
          "direction = [0, -1e-320, 0]: is zero in float64")
    # A sine of 2e-16 between up and target - eye is rounding noise in float64, and 2e-13
    # below the renderer's floor for the right vector (1e-12: it is zero there) ...
    fails(EXAMPLE.replace("up = [0, 1, 0]", "up = [1e-15, -1, -5]"), "not parallel")
    fails(EXAMPLE.replace("up = [0, 1, 0]", "up = [1e-12, -1, -5]"), "not parallel")
    # ... 2e-11 is not, and neither are float32-sized differences (3.8e-7, rejected in a
    # float32 process), nor a radius of 1e39 or lengths of 1e-30 and 1e-40.
    for old, new in (("up = [0, 1, 0]", "up = [1e-10, -1, -5]"),
                     ("up = [0, 1, 0]", "up = [0, -1, -5.00001]"),
                     ("radius = 1.0", "radius = 1e39"),
                     ("direction = [-1, -1, -0.5]", "direction = [0, -1e-40, 0]"),
                     ("equation = [0, 1, 0, 0.5]", "equation = [0, 1e-30, 0, 0.5]")):
        loads_scene(EXAMPLE.replace(old, new))


FLOAT32_CHECKS = """
import sys
from diffphong import loads_scene
from diffphong._scene_io import SceneError
text = sys.stdin.read()
for old, new in [("radius = 1.0", "radius = 1e39"),
                 ("position = [3, 4, 3]", "position = [3e19, 4, 3]"),
                 ("up = [0, 1, 0]", "up = [0, -1, -5.00001]"),
                 ("eye = [0, 1.5, 5]", "eye = [0, 0.5, 1e-46]"),
                 ("direction = [-1, -1, -0.5]", "direction = [0, -1e-40, 0]"),
                 ("equation = [0, 1, 0, 0.5]", "equation = [0, 1e-46, 0, 0.5]"),
                 ("equation = [0, 1, 0, 0.5]", "equation = [0, 1e-30, 0, 0.5]"),
                 ("alpha = 32", "alpha = 1e-50"),
                 ("radius = 1.0", "radius = 1e-40"),
                 ("attenuation = [0, 0, 1]", "attenuation = [1e-50, 0, 0]"),
                 ("fov_y = 45", "fov_y = 1e-39"),
                 ("radius = 1.0", "radius = 1.00000001e-6")]:
    try:
        loads_scene(text.replace(old, new))
        print("accepted")
    except SceneError as e:
        print(e)
"""


def test_float32_limits_in_a_float32_process():
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    proc = subprocess.run([sys.executable, "-c", FLOAT32_CHECKS], input=EXAMPLE, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    f32 = np.finfo(np.float32)
    assert lines[0].endswith(f"radius = 1e+39: must lie within float32's range (|x| <= "
                             f"{float(f32.max):.4g})")
    assert lines[1].endswith(f"position = [3e+19, 4, 3]: must lie within "
                             f"+-{math.sqrt(float(f32.max)) / 4:.3g} (squared distances "
                             f"overflow float32 beyond)")
    assert "up = [0, -1, -5.00001]: must be non-zero and not parallel" in lines[2]
    # 1e-46 is below float32's smallest subnormal: eye == target there
    assert "[camera] target = [0, 0.5, 0]: is too close to eye" in lines[3]
    assert f"zero in float32 (no component of at least {float(f32.tiny):.3g}" in lines[3]
    assert "direction = [0, -1e-40, 0]: is zero in float32" in lines[4]  # subnormal
    assert "equation = [0, 1e-46, 0, 0.5]: (a, b, c) is zero in float32" in lines[5]
    assert lines[6] == "accepted"  # the plane y = -5e29, normalised by the renderer
    # > 0 in float64 but 0 (1e-50) or subnormal (1e-40, 1e-39: flushed to 0 in XLA's
    # arithmetic) in float32: rejected, the smallest normal float32 named (audit: alpha =
    # 1e-50 was stored as 0 and failed later as "outside its bounds (0, 1000]")
    positive = f"must be > 0 as a float32 (at least {float(f32.tiny):.3g}; this value is 0"
    assert "[materials.red] alpha = 1e-50: " + positive in lines[7]
    assert "[[spheres]] #0 radius = 1e-40: must be > 1e-06 (9.99994610" in lines[8]
    assert ("attenuation = [1e-50, 0, 0]: must not be all zero as float32 (one at least "
            f"{float(f32.tiny):.3g})") in lines[9]
    assert "[camera] fov_y = 1e-39: " + positive in lines[10]
    # above 1e-6 in float64, 9.99999997e-07 in float32: a sphere every ray misses (review)
    assert ("[[spheres]] #0 radius = 1.00000001e-06: must be > 1e-06 (9.99999997"
            in lines[11])


def test_error_camera_fov_and_size():
    fails(EXAMPLE.replace("fov_y = 45", "fov_y = 180"), "[camera] fov_y = 180: must be in (0, 180)")
    fails(EXAMPLE.replace("width = 160", "width = 0"), "[camera] width = 0: must be a positive")
    fails(
        EXAMPLE.replace("height = 120", "height = 120.0"),
        "[camera] height = 120.0: must be an integer, not a number",
    )


def test_error_bad_light_type():
    fails(
        EXAMPLE.replace('type = "point"', 'type = "area"'),
        '[[lights]] #0 type = "area": must be one of "ambient", "point", "directional", "spot"',
    )
    fails(
        EXAMPLE.replace('type = "point"\n', ""),
        "[[lights]] #0 type missing (required keys: type;",
    )


def test_error_bool_as_number():
    fails(
        EXAMPLE.replace("fov_y = 45", "fov_y = true"),
        "[camera] fov_y = true: must be a number, not a boolean",
    )
    fails(
        EXAMPLE.replace("width = 160", "width = true"),
        "[camera] width = true: must be an integer, not a boolean",
    )
    fails(
        EXAMPLE.replace("center = [0, 0.5, 0]", "center = [0, true, 0]"),
        "[[spheres]] #0 center = [0, true, 0]: must be a list of 3 numbers",
    )
    fails(
        EXAMPLE.replace("ks = 0.5", "ks = false"),
        "[materials.red] ks = false: must be a number or a list of 3 numbers (RGB)",
    )


def test_error_nan_and_inf():
    fails(
        EXAMPLE.replace("ks = 0.5", "ks = nan"),
        "[materials.red] ks = nan: must be a finite number",
    )
    fails(
        EXAMPLE.replace("position = [3, 4, 3]", "position = [3, inf, 3]"),
        "[[lights]] #0 (point) position = [3, inf, 3]: must be a list of 3 numbers, all finite",
    )


def test_smooth_may_equal_the_cutoff():
    """The documented range is [0, cutoff]: its end is allowed (a mutation audit)."""
    scene = loads_scene(light_scene_text(SPOT + "cutoff = 20\nsmooth = 20\n"))
    assert float(scene.lights.smooth[2]) == 20.0


def test_error_render_values():
    fails(
        EXAMPLE.replace('model = "phong"', 'model = "lambert"'),
        '[render] model = "lambert": must be one of "phong", "blinn-phong"',
    )
    for key, old in (("background", "[0, 0, 0]"), ("global_ambient", "[0.05, 0.05, 0.05]")):
        fails(EXAMPLE.replace(f"{key} = {old}", f"{key} = [0, -0.1, 0]"),
              f"[render] {key} = [0, -0.1, 0]: must be >= 0")
    fails(EXAMPLE.replace("samples = 1", "samples = 0"), "[render] samples = 0: must be an integer")
    fails(
        EXAMPLE.replace("clamp = true", "clamp = 1"),
        "[render] clamp = 1: must be true or false, not an integer",
    )


def test_a_sphere_every_ray_would_miss_is_an_error():
    """A discriminant of at most r^2 below 1e-12 is a grazing miss: r = 1e-6 (by hand:
    1e-12, not above it) rendered nothing, silently (audit); just above it loads."""
    fails(EXAMPLE.replace("radius = 1.0", "radius = 1e-6"),
          "[[spheres]] #0 radius = 1e-06: must be > 1e-06: every ray misses a smaller sphere")
    assert float(loads_scene(EXAMPLE.replace("radius = 1.0", "radius = 1.1e-6"))
                 .spheres.radius[0]) == 1.1e-6


def test_error_bad_material_name():
    # each of these would break a parameter name (materials.<name>.kd[r]) or a
    # comma-separated list of them (audit: "a,b" loaded, then --free could not name it)
    for name in ("a.b", "a,b", "a[r]", "b]", " a", "a "):
        fails(
            CAMERA + f'[materials."{name}"]\nka = 0\nkd = 0\nks = 0\nalpha = 1\n',
            f'[materials."{name}"] invalid material name',
        )
    assert loads_scene(CAMERA + '[materials."a b-2"]\nka = 0\nkd = 0\nks = 0\nalpha = 1\n'
                       ).materials.names == ("a b-2",)


def test_error_values_python_cannot_read_as_floats_or_toml_cannot_parse():
    """A TOML integer has no size limit: one beyond any float is out of range (it had been
    an OverflowError traceback), as is one of more digits than Python converts; arrays
    nested too deeply for the parser, datetimes and non-finite points get messages too; a
    UTF-8 byte-order mark is skipped."""
    big = "1" + "0" * 400
    msg = fails(EXAMPLE.replace("fov_y = 45", f"fov_y = {big}"), "[camera] fov_y = 1000")
    assert msg.endswith(f"must lie within float64's range (|x| <= "
                        f"{float(np.finfo(np.float64).max):.4g})")
    fails(EXAMPLE.replace("eye = [0, 1.5, 5]", f"eye = [0, {big}, 5]"),
          "must be a list of 3 numbers, all within float64's range")
    fails(EXAMPLE.replace("alpha = 32", f"alpha = {big}"), "[materials.red] alpha = 1000")
    fails(EXAMPLE.replace("fov_y = 45", "fov_y = " + "9" * 5000),
          "scene.toml: TOML value not readable: an integer of 5000 digits (Python converts "
          "integers of at most 4300 digits)")
    fails(EXAMPLE.replace("eye = [0, 1.5, 5]", "eye = " + "[" * 3000 + "]" * 3000),
          "scene.toml: TOML arrays or tables nested too deeply to read")
    fails(EXAMPLE.replace("fov_y = 45", "fov_y = 1979-05-27T07:32:00Z"),
          "[camera] fov_y = 1979-05-27T07:32:00+00:00: must be a number, not a datetime")
    fails(EXAMPLE.replace("equation = [0, 1, 0, 0.5]",
                          "points = [[0, 0, 0], [1, nan, 0], [0, 0, 1]]"),
          "points = [[0, 0, 0], [1, nan, 0], [0, 0, 1]]: must be a list of 3 points, each a "
          "list of 3 numbers; point 1 must be a list of 3 numbers, all finite")
    assert loads_scene("\ufeff" + EXAMPLE).camera.width == 160


def test_error_messages_show_huge_and_deep_values_shortened():
    """A value a dictionary holds need not come from TOML: a list nested 3000 deep had been
    a RecursionError in the message's formatting, and a message shows 120 characters of
    any value, however long."""
    d = scene_to_dict(loads_scene(EXAMPLE))
    deep = []
    inner = deep
    for _ in range(3000):
        inner.append([])
        inner = inner[0]
    d["camera"]["eye"] = deep
    with pytest.raises(SceneError) as info:
        scene_from_dict(d)
    assert str(info.value) == ("<dict>: [camera] eye = " + "[" * 117 + "...: must be a list "
                               "of 3 numbers, not 1")
    d["camera"]["eye"] = list(range(10**6))
    with pytest.raises(SceneError) as info:
        scene_from_dict(d)
    assert str(info.value).startswith("<dict>: [camera] eye = [0, 1, 2, 3, ")
    assert str(info.value).endswith("...: must be a list of 3 numbers, not 1000000")
    assert len(str(info.value)) == len("<dict>: [camera] eye = ") + 120 + len(
        ": must be a list of 3 numbers, not 1000000")


def test_error_source_names():
    with pytest.raises(SceneError, match=re.escape("<string>: [camera] missing")):
        loads_scene("")
    with pytest.raises(SceneError, match=re.escape("<dict>: [camera] missing")):
        scene_from_dict({})
    with pytest.raises(SceneError) as info:
        loads_scene(EXAMPLE.replace("radius = 1.0", "radius = 0"), "x.toml")
    e = info.value
    assert isinstance(e, ValueError)
    assert (e.source, e.table, e.key) == ("x.toml", "[[spheres]] #0", "radius")


def test_an_up_nearer_the_view_than_the_renderers_floor_is_refused_in_float64():
    """The camera's right vector normalises cross(f, up) of unit vectors, which the
    renderer counts as zero below 1e-12; float64's 64 epsilons (1.4e-14) had let an up
    5e-13 rad off the view through, whose image was of another frame (a review)."""
    f = np.array([0.0, -1.0, -5.0]) / math.sqrt(26.0)  # the example's target - eye
    for angle, ok in ((5e-13, False), (1e-11, True)):
        up = [float(x) for x in f + angle * np.array([1.0, 0.0, 0.0])]
        text = re.sub(r"up = .*", f"up = [{up[0]!r}, {up[1]!r}, {up[2]!r}]", EXAMPLE)
        if ok:
            # r = normalize(cross(f, up)) = normalize(cross(f, x)): (0, -5, 1) / sqrt(26)
            r = dp.camera_frame(loads_scene(text).camera)[1]
            np.testing.assert_allclose(np.asarray(r), np.array([0.0, -5.0, 1.0]) / math.sqrt(26),
                                       atol=1e-6)
        else:
            with pytest.raises(SceneError, match=r"\[camera\] up = .*: must be non-zero and "
                                                 r"not parallel to target - eye"):
                loads_scene(text)


# --------------------------------------------------------------------------------------
# Review (scene IO): derived plane equations in range; array scalars in dicts
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype, form, key", [
    ("float32", "point = [0, -1e9, 0]\nnormal = [0, 1e30, 0]\n", "normal"),
    ("float32", "points = [[0, -1e13, 0], [0, -1e13, 1e13], [1e13, -1e13, 0]]\n", "points"),
    ("float64", "point = [0, -1e150, 0]\nnormal = [0, 1e200, 0]\n", "normal"),
])
def test_error_derived_plane_equation_beyond_range(dtype, form, key):
    # d = -n . p0 (1e39, 1e350) is beyond the float type, each given value within its
    # limits: it had loaded as d = inf and rendered no such plane (save_scene then refused
    # the scene load_scene had returned)
    from diffphong._scene_io import working_as

    with working_as(dtype):
        msg = fails(CAMERA + MATERIAL + '[[planes]]\nmaterial = "red"\n' + form,
                    f"[[planes]] #0 {key} = ")
        assert f"does not lie within {dtype}'s range" in msg
        assert "equation = [0.0, 1.0, 0.0, " in msg  # the same plane, which loads
        s = plane_scene(re.search(r"(equation = \[[^\]]*\])", msg).group(1) + "\n")
    assert np.isfinite(a(s.planes.equation)).all()


def test_dict_values_may_be_array_scalars():
    # a 0-d array (np.asarray(scene.camera.fov_y)) had been "must be a number, not a list",
    # and as an RGB a bare TypeError; a JAX array "not a ArrayImpl"
    d = scene_to_dict(loads_scene(EXAMPLE))
    d["camera"]["fov_y"] = np.asarray(45.0)
    d["camera"]["width"] = np.asarray(16)
    d["materials"]["red"]["ka"] = np.asarray(0.25)
    d["materials"]["red"]["kd"] = jax.numpy.asarray([0.5, 0.25, 0.125])
    d["spheres"][0]["center"] = [np.asarray(1.0), 0.5, 0.0]
    s = scene_from_dict(d)
    assert float(s.camera.fov_y) == 45.0 and s.camera.width == 16
    np.testing.assert_array_equal(a(s.materials.ka[0]), [0.25, 0.25, 0.25])
    np.testing.assert_array_equal(a(s.materials.kd[0]), [0.5, 0.25, 0.125])
    np.testing.assert_array_equal(a(s.spheres.center[0]), [1.0, 0.5, 0.0])
    d["materials"]["red"]["ka"] = np.asarray(1.5)
    with pytest.raises(SceneError, match=re.escape("[materials.red] ka = 1.5: must be in [0, 1]")):
        scene_from_dict(d)


def test_dict_material_name_not_a_string():
    d = scene_to_dict(loads_scene(EXAMPLE))
    d["materials"][5] = d["materials"]["red"]
    with pytest.raises(SceneError, match=re.escape(
            "<dict>: [materials] 5: a material name must be a string, not an integer")):
        scene_from_dict(d)


# --------------------------------------------------------------------------------------
# Review (scene IO): plane offsets beyond the float type; directions of extreme length
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype, equation, quotient", [
    ("float32", "[0, 1e-30, 0, 1e10]", "1e+40"),   # y = -1e40: beyond float32's 3.4e38
    ("float32", "[1e-20, 0, 0, -1e19]", "-1e+39"),
    ("float64", "[0, 1e-300, 0, 1e10]", "inf"),    # y = -1e310: beyond float64
])
def test_error_plane_equation_offset_beyond_range(dtype, equation, quotient):
    # the renderer divides an equation by its largest |a|, |b|, |c| (Planes.rescaled): d
    # there is d / 1e-30 = 1e40, inf in float32, and such a plane had loaded and rendered
    # as no plane at all (a black image)
    from diffphong._scene_io import working_as

    with working_as(dtype):
        msg = fails(CAMERA + MATERIAL + '[[planes]]\nmaterial = "red"\nequation = '
                    + equation + "\n", "[[planes]] #0 equation = ")
    assert f"d / max(|a|, |b|, |c|) = {quotient} must lie within {dtype}'s range" in msg


def test_plane_equation_offset_within_range_loads():
    # d / max(|a|, |b|, |c|) = 0.5 / 1e-30 = 5e29 and 3e8 / 1e-30 = 3e38: within float32
    from diffphong._scene_io import working_as

    with working_as("float32"):
        for eq in ([0, 1e-30, 0, 0.5], [0, 1e-30, 0, 3e8]):
            s = plane_scene(f"equation = [{eq[0]}, {eq[1]}, {eq[2]}, {eq[3]}]\n")
            assert a(s.planes.equation)[0].tolist() == eq


@pytest.mark.parametrize("up", ["[0, 1e-200, 0]", "[0, 1e200, 0]", "[0, 3e307, 0]"])
def test_float64_up_of_extreme_length_is_not_parallel(up):
    # (x64, as in every test here) |up|^2 under- or overflows float64 for these, which had
    # made the parallel test 0 <= 0 or inf <= inf ("up must be non-zero and not
    # parallel"), though each is the y axis, as [0, 1, 0] is, and the renderer divides up by
    # its largest component. The camera's right vector: f = (0, -1, -5) /
    # sqrt(26), r = normalize(cross(f, y)) = normalize((5, 0, 0) / sqrt(26)) = (1, 0, 0).
    assert jax.config.jax_enable_x64
    s = loads_scene(CAMERA.replace("up = [0, 1, 0]", f"up = {up}"))
    r = dp.camera_frame(s.camera)[1]
    np.testing.assert_allclose(np.asarray(r), [1.0, 0.0, 0.0], atol=1e-12)


def test_float64_plane_points_close_together_are_not_collinear():
    # edges (1e-100, 0, 0) and (0, 0, 1e-100): cross = (0, -1e-200, 0), a normal float64
    # (|cross|^2 = 1e-400 underflows: it had read "the three points are collinear")
    assert jax.config.jax_enable_x64
    s = plane_scene("points = [[0, 0, 0], [1e-100, 0, 0], [0, 0, 1e-100]]\n")
    assert a(s.planes.equation)[0].tolist() == [0.0, -1e-200, 0.0, 0.0]
