"""Synthetic datasets: configuration, sampler, sensor model, batch rendering, dataset I/O."""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import re
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import colour
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import data_synth as ds
import diffphong as dp
from data_synth import _cli, _noise, _sampler
from diffphong._colour import rgb_to_hsv, srgb_encode
from diffphong._image_io import load_image, save_image

REPO = Path(__file__).resolve().parents[1]

#: Tiny images, two spheres, mild noise, PNG observations; every dataset test uses it (and
#: CHUNK) so that one compiled batch renderer serves them all.
TINY = ds.SynthConfig(
    image=ds.ImageConfig(width=24, height=16),
    spheres=ds.SpheresConfig(count=2),
    noise=ds.SensorModel(photons=500.0, read_sigma=0.01, bits=8),
)
CHUNK = 3


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def tree_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): sha(p) for p in sorted(root.rglob("*")) if p.is_file()}


def generate(out, n=5, seed=0, config=TINY, **kw):
    return ds.generate_dataset(out, config, n=n, seed=seed, chunk=CHUNK, progress=False, **kw)


def leaves_equal(a, b) -> bool:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    same_structure = jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    return same_structure and all(np.array_equal(x, y) for x, y in zip(la, lb))


# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, message",
    [
        ("[spheres]\ncolour = 1", "spheres.colour = 1: unknown key"),
        ("[materials]\nks = [0.8, 0.2]", "materials.ks = [0.8, 0.2]: empty range (lo > hi)"),
        ("[spheres]\nradius = [0.5, 0.1]", "spheres.radius = [0.5, 0.1]: empty range"),
        ("[noise]\nread_sigma = -0.1", "noise.read_sigma = -0.1: must be >= 0"),
        ("[noise]\nphotons = -5", "noise.photons = -5: must be >= 0"),
        ("[noise]\nexposure = -1", "noise.exposure = -1: must be > 0"),
        ("[noise]\nexposure = 0", "noise.exposure = 0: must be > 0"),  # pure noise
        ("[noise]\nphotons = 'many'", 'noise.photons = "many": must be a number'),
        ("[noise]\nbits = true", "noise.bits = true: must be 0"),
        # beyond these, numpy's Poisson draw had failed with a traceback naming no key
        ("[noise]\nphotons = 1e14\nexposure = 100", "noise.photons = 100000000000000 at "
                                                    "exposure = 100: photons * exposure "
                                                    "must be <= 1e+15"),
        ("[noise]\nphotons = 1e300", "noise.photons = 1e+300: must be <= 4.61e+18"),
        # sampled scene files must load: the scene format's limit on coordinates
        ("[camera]\neye = [0, 1e30, 1e30]", "camera.eye = [0, 1e+30, 1e+30]: must lie within "
                                           "+-4.61e+18"),
        ("[plane]\nheight = 1e30", "plane.height = 1e+30: must lie within +-4.61e+18"),
        # (a number for a range or a colour is shown as written, not as [x, x] or
        # [x, x, x], a review)
        ("[spheres]\nradius = 1e30", "spheres.radius = 1e+30: must lie within"),
        ('[[lights]]\nkind = "point"\nintensity = 1e300', "lights[0].intensity = "
                                                          "1e+300: must lie within"),
        ("[image]\nbackground = -0.1", "image.background = -0.1: must be >= 0"),
        ("[image]\nbackground = [0, -0.1, 0]",
         "image.background = [0, -0.1, 0]: every component must be >= 0"),
        ("[plane]\nkd = 1.5", "plane.kd = 1.5: must be <= 1"),
        ("[camera]\neye_jitter = -1", "camera.eye_jitter = -1: must be >= 0"),
        ("[image]\nwidth = 40000000", "image.width = 40000000: must be <= 16777216"),
        # (had cited the +-4.61e+18 limit on positions)
        ("[camera]\nfov_y = 1e30", "camera.fov_y = 1e+30: must be <= 179"),
        # 1e8 had run for minutes and taken 15.7 GB before any check
        ("[spheres]\ncount = 100000000\nradius = [0.001, 0.002]",
         "spheres.count = 100000000: must be <= 256: every ray and shadow ray"),
        ("lights = []", "lights = []: give at least one light"),
        ("[noise]\nbits = 12", "noise.bits = 12: must be 0"),
        # (8.0 had been taken as 8, and 16.0 shown as 16 beside "must be an integer")
        ("[noise]\nbits = 8.0", "noise.bits = 8.0: must be 0"),
        ("[image]\nwidth = 16.0", "image.width = 16.0: must be an integer"),
        ("[noise]\ngain = 2", "noise.gain = 2: unknown key"),
        ("[bogus]\nx = 1", "bogus = {x = 1}: unknown table"),
        ("[materials]\nhue = [0.2, 1.5]", "materials.hue = [0.2, 1.5]: must lie at or below 1"),
        ("[image]\nwidth = 0", "image.width = 0: must be >= 1"),
        ('[[lights]]\nkind = "laser"\nintensity = 1', 'lights[0].kind = "laser"'),
        (
            '[[lights]]\nkind = "ambient"\nintensity = 0.1\n'
            '[[lights]]\nkind = "point"\nintensity = 1\ndirection = [0, -1, 0]',
            "lights[1].direction = [0, -1, 0]: unknown key",
        ),
        (
            '[[lights]]\nkind = "spot"\nintensity = [1, 2]\ncutoff = [40, 30]',
            "lights[0].cutoff = [40, 30]: empty range (lo > hi)",
        ),
        (
            '[[lights]]\nkind = "point"\nintensity = 1\nposition_min = [0, 5, 0]\n'
            "position_max = [1, 4, 1]",
            "empty range in y",
        ),
        ('[[lights]]\nkind = "point"', "lights[0].intensity: missing"),
        ("[spheres\n", "TOML syntax error"),
        ("[camera]\nup = [0, 0, 0]", "camera.up = [0, 0, 0]: must be non-zero and not parallel"),
        ("[camera]\nup = [0, 2, 10]", "camera.up = [0, 2, 10]: must be non-zero and not parallel"),
        # every ray misses a sphere of radius <= 1e-6 (its scene file would not load)
        ("[spheres]\nradius = [1e-7, 0.5]", "spheres.radius = [1e-07, 0.5]: must lie above 1e-06"),
        ("[spheres]\nradius = [1.00000001e-6, 0.5]", "must lie above 1e-06 (in float32)"),
        # a TOML integer beyond any float (had been an OverflowError traceback)
        ("[camera]\nfov_y = 1" + "0" * 400, "camera.fov_y = 1000"),
        ("[camera]\nup = [0, 1" + "0" * 400 + ", 0]", "must lie within +-"),
        ("[camera]\nfov_y = " + "9" * 5000, "TOML value not readable"),
        ("[camera]\nup = " + "[" * 3000 + "]" * 3000, "nested too deeply"),
    ],
)
def test_bad_configuration_is_named(text, message):
    with pytest.raises(ds.ConfigError) as info:
        ds.loads_config(text, source="c.toml")
    assert message in str(info.value)
    assert str(info.value).startswith("c.toml: ")


def test_config_file_errors_name_the_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[noise]\nread_sigma = -2\n")
    with pytest.raises(ds.ConfigError, match=r"bad\.toml: noise\.read_sigma = -2"):
        ds.load_config(path)
    with pytest.raises(ds.ConfigError, match="cannot read"):
        ds.load_config(tmp_path / "missing.toml")
    path.write_bytes(b"# caf\xe9\n[noise]\nread_sigma = 2\n")  # Latin-1, not UTF-8
    with pytest.raises(ds.ConfigError, match=r"bad\.toml: not UTF-8 text"):
        ds.load_config(path)
    path.write_bytes("\ufeff[noise]\nread_sigma = 2\n".encode())  # a byte-order mark
    assert ds.load_config(path).noise.read_sigma == 2.0
    with pytest.raises(ds.ConfigError, match="noise.read_sigma"):
        ds.SensorModel(read_sigma=-1.0)
    with pytest.raises(ds.ConfigError, match="must be >= 0"):
        ds.SensorModel(photons=-1.0)
    with pytest.raises(ds.ConfigError, match=r"noise\.photons = 1000.*: must be <= 4\.61e\+18"):
        ds.SensorModel(photons=10**400)  # a JSON integer beyond any float (OverflowError)


def test_config_defaults_round_trip_and_example_file():
    assert ds.load_config(None) == ds.SynthConfig()
    for config in (ds.SynthConfig(), TINY):
        again = ds.loads_config(config.dumps())
        assert again == config and again.sha256 == config.sha256
    example = ds.load_config(REPO / "examples" / "synth.toml")
    assert {light.kind for light in example.lights} == {"point", "directional", "spot", "ambient"}
    assert ds.loads_config(example.dumps()) == example
    assert ds.SynthConfig().sha256 != TINY.sha256


# --------------------------------------------------------------------------------------
# Sampler
# --------------------------------------------------------------------------------------

RANGES = ds.loads_config(
    """
[image]
width = 16
height = 16
[camera]
eye = [0, 2, 6]
eye_jitter = [0.4, 0.2, 0.3]
target_jitter = 0.1
[spheres]
count = 4
radius = [0.2, 0.6]
x = [-2, 2]
z = [-2, 1]
lift = [0, 0.3]
min_gap = 0.05
[plane]
height = 0.1
[materials]
ka = [0.02, 0.1]
ks = [0.2, 0.6]
alpha = [5, 50]
hue = [0.1, 0.4]
saturation = [0.5, 0.9]
value = [0.3, 0.8]
[[lights]]
kind = "point"
position_min = [-1, 3, 2]
position_max = [1, 4, 3]
intensity = [5, 10]
ambient = [0, 0.1]
[[lights]]
kind = "directional"
direction = [0, -1, -1]
cone = 15
intensity = [0.2, 0.5]
[[lights]]
kind = "spot"
position_min = [0, 5, 0]
position_max = [0, 5, 0]
aim = [0, 0, 0]
cone = 5
cutoff = [20, 30]
exponent = [1, 2]
smooth = 5
intensity = [10, 20]
[[lights]]
kind = "ambient"
intensity = [0.01, 0.02]
"""
)


def _within(x, lo, hi, tol=1e-6) -> bool:
    x, lo, hi = np.asarray(x), np.asarray(lo), np.asarray(hi)
    return bool(np.all(x >= lo - tol) and np.all(x <= hi + tol))


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    c = np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(np.clip(c, -1.0, 1.0)))


def test_no_scene_puts_the_eye_or_a_light_inside_a_sphere_or_under_the_floor():
    """A configuration whose boxes reach into the spheres' region and below the floor (an
    audit: 35-42 % of such draws had been an image of a sphere's inside, or black): every
    scene is drawn again until none of that holds; one that cannot avoid it is an error."""
    cfg = ds.SynthConfig(
        camera=ds.CameraConfig(eye=(0.0, 0.4, 0.0), eye_jitter=(1.5, 0.6, 1.5),
                               target=(0.0, 0.5, -3.0)),
        spheres=ds.SpheresConfig(count=2, radius=(0.5, 0.8), x=(-1.0, 1.0), z=(-1.0, 1.0)),
        lights=(ds.LightPrior(kind="point", intensity=(5.0, 10.0),
                              position_min=(-1.0, -0.5, -1.0), position_max=(1.0, 1.5, 1.0)),),
    )
    for s in ds.sample_scenes(cfg, seed=0, n=60):
        c = np.asarray(s.spheres.center, np.float64)
        r = np.asarray(s.spheres.radius, np.float64)
        for x in (np.asarray(s.camera.eye, np.float64), np.asarray(s.lights.position[0],
                                                                    np.float64)):
            assert x[1] > cfg.plane.height
            assert np.all(np.linalg.norm(c - x, axis=1) > r)
    trapped = dataclasses.replace(cfg, camera=ds.CameraConfig(
        eye=(0.0, -1.0, 0.0), eye_jitter=(0.0, 0.5, 0.0), target=(0.0, 0.5, -3.0)))
    with pytest.raises(ds.ConfigError, match="100 scenes drawn in a row had the camera's eye "
                                             "at or below the floor"):
        ds.sample_scenes(trapped, seed=0, n=1)


def test_a_config_refused_while_drawing_leaves_nothing_behind(tmp_path):
    """Spheres that cannot be placed are found while the first scenes are drawn: the run
    had left its config.toml and progress record, so that the corrected command was then
    refused as "a partial dataset with a different config" (a review)."""
    bad = TINY.replace(spheres=ds.SpheresConfig(count=2, radius=1.0, x=[0, 0.5], z=[0, 0.5]))
    new, mine = tmp_path / "new" / "deeper", tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    for out, force in ((new, False), (mine, True)):  # (beside a user's files: --force)
        with pytest.raises(ds.ConfigError, match="could not place 2 spheres"):
            generate(out, n=2, config=bad, force=force)
    assert not new.parent.exists()  # (the parent it made too)
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    generate(new, n=2)  # the corrected command
    ds.Dataset(new)
    # --force over that dataset with the bad configuration: refused before it is cleared
    before = tree_hashes(new)
    with pytest.raises(ds.ConfigError, match="could not place 2 spheres"):
        generate(new, n=2, config=bad, force=True)
    assert tree_hashes(new) == before


def test_an_output_directory_that_is_not_utf8_is_refused_before_writing(tmp_path):
    """OpenImageIO's binding takes UTF-8 names only: a directory named with a byte that is
    not UTF-8 had given its bare TypeError on the first sample (a review)."""
    out = Path(os.fsdecode(os.fsencode(tmp_path) + b"/data\xff"))
    with pytest.raises(ds.DatasetError, match=r"data\\xff: the path is not valid UTF-8"):
        generate(out, n=1)
    assert list(tmp_path.iterdir()) == []  # (nothing made)


def test_a_sample_file_without_a_checksum_is_refused(tmp_path):
    """The loader verifies the files of the manifest's "files": a sample file left out of
    them had been read unverified."""
    out = tmp_path / "d"
    generate(out, n=2)
    manifest = json.loads((out / "manifest.json").read_text())
    del manifest["files"]["00001_scene.toml"]
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ds.DatasetError, match=r"malformed manifest: '00001_scene.toml' has no "
                                              r"checksum in its \"files\""):
        ds.Dataset(out)


def test_a_damaged_complete_dataset_is_named_as_such(tmp_path):
    """A complete dataset with a sample file deleted had been refused as "already holds a
    complete dataset" alone (a review): the refusal names what is missing or changed."""
    out = tmp_path / "d"
    generate(out, n=4)
    (out / "00002_observed.png").unlink()
    (out / "00001_scene.toml").write_text("# edited\n")
    with pytest.raises(ds.DatasetExistsError) as e:
        generate(out, n=4)
    assert str(e.value) == (
        f"{out}: holds a complete dataset whose files are damaged (missing: "
        f"00002_observed.png; changed: 00001_scene.toml); pass --force (force=True) to "
        f"generate it again (its config, seed and n give the same files), or choose "
        f"another directory")
    # another dataset's command is not told that --force gives the same files
    with pytest.raises(ds.DatasetExistsError, match=r"already holds a complete dataset; pass "
                                                    r"--force \(force=True\) to overwrite"):
        generate(out, n=4, seed=7)
    generate(out, n=4, force=True)
    ds.Dataset(out)


def test_every_sphere_index_has_the_same_radius_distribution():
    """Spheres placed one after another had been returned in that order: the later ones
    are those that fit beside the earlier ones, so sphere i's radius (and with it material
    m<i>'s sphere) depended on i. Exchangeable spheres have one distribution at every
    index: the mean radius of the last is that of the first, within 4.5 standard errors
    of the difference (uniform over [0.25, 0.6]: sd 0.35 / sqrt(12) each). The old order
    gave 0.373 against 0.425 over 1000 layouts (16 standard errors of one mean)."""
    cfg = ds.SynthConfig(spheres=ds.SpheresConfig(count=6, radius=(0.25, 0.6),
                                                  x=(-1.6, 1.6), z=(-1.5, 0.8)))
    n = 500
    radii = np.array([_sampler._place_spheres(cfg, _noise.host_rng(i))[1] for i in range(n)],
                     np.float64)
    se_diff = math.sqrt(2.0) * (0.35 / math.sqrt(12.0)) / math.sqrt(n)
    means = radii.mean(axis=0)
    assert abs(means[-1] - means[0]) < 4.5 * se_diff, means
    assert abs(means[-2] - means[1]) < 4.5 * se_diff, means
    # each layout is still a valid one: the same spheres, any order
    one = _sampler._place_spheres(cfg, _noise.host_rng(0))
    c, r = (np.asarray(x, np.float64) for x in one)
    for i in range(6):
        for j in range(i):
            assert np.linalg.norm(c[i] - c[j]) >= r[i] + r[j] + cfg.spheres.min_gap


def test_sampled_scenes_respect_ranges_and_never_intersect():
    cfg = RANGES
    scenes = ds.sample_scenes(cfg, seed=3, n=200)
    sc, mp, h = cfg.spheres, cfg.materials, cfg.plane.height
    gaps, lows = [], []
    for s in scenes:
        c = np.asarray(s.spheres.center, np.float64)
        r = np.asarray(s.spheres.radius, np.float64)
        assert c.shape == (4, 3) and s.materials.names == ("m0", "m1", "m2", "m3", "floor")
        assert _within(r, *sc.radius) and _within(c[:, 0], *sc.x) and _within(c[:, 2], *sc.z)
        # Resting on or above the floor y = h, never cutting it: exact, no tolerance.
        assert np.all(c[:, 1] - r >= h)
        assert np.all(c[:, 1] - r - h <= sc.lift[1] + 1e-6)
        lows.append(np.min(c[:, 1] - r - h))
        for i in range(4):
            for j in range(i):
                gap = np.linalg.norm(c[i] - c[j]) - r[i] - r[j]
                assert gap >= sc.min_gap
                gaps.append(gap)
        np.testing.assert_array_equal(np.asarray(s.planes.equation[0]), [0, 1, 0, np.float32(-h)])
        m = s.materials
        ka, ks = np.asarray(m.ka)[:4], np.asarray(m.ks)[:4]
        assert _within(ka, *mp.ka) and _within(ks, *mp.ks)
        assert np.all(ka == ka[:, :1]) and np.all(ks == ks[:, :1])  # grey
        assert _within(np.asarray(m.alpha)[:4], *mp.alpha, tol=1e-4)
        hsv = rgb_to_hsv(np.asarray(m.kd, np.float64)[:4])
        assert _within(hsv[:, 0], *mp.hue, tol=1e-5)
        assert _within(hsv[:, 1], *mp.saturation, tol=1e-5)
        assert _within(hsv[:, 2], *mp.value, tol=1e-5)
        eye = np.asarray(s.camera.eye)
        jitter = np.array(cfg.camera.eye_jitter)
        assert _within(eye - np.asarray(cfg.camera.eye), -jitter, jitter)
        assert s.lights.kind == ("point", "directional", "spot", "ambient")
        L = jax.tree_util.tree_map(np.asarray, s.lights)
        assert _within(L.position[0], [-1, 3, 2], [1, 4, 3])
        assert _within(L.diffuse[0], 5, 10) and _within(L.ambient[0], 0, 0.1)
        np.testing.assert_array_equal(L.diffuse[0], L.specular[0])
        assert _angle_deg(L.direction[1], [0, -1, -1]) <= 15 + 1e-3
        assert _within(L.diffuse[1], 0.2, 0.5)
        assert _angle_deg(L.direction[2], [0, -5, 0]) <= 5 + 1e-3
        assert _within(L.cutoff[2], 20, 30) and _within(L.exponent[2], 1, 2)
        assert L.smooth[2] == 5
        assert _within(L.ambient[3], 0.01, 0.02) and np.all(L.diffuse[3] == 0)
    # The priors are really explored, not just respected.
    assert min(lows) < 0.02 and max(lows) > 0.1
    assert min(gaps) < 0.3


def test_sample_depends_only_on_seed_and_index():
    a = ds.sample_scenes(TINY, seed=7, n=6)
    b = ds.sample_scenes(TINY, seed=7, indices=[4, 1])
    assert leaves_equal(a[4], b[0]) and leaves_equal(a[1], b[1])
    c = ds.sample_scenes(TINY, seed=8, n=2)
    assert not np.array_equal(a[0].spheres.center, c[0].spheres.center)
    assert not np.array_equal(a[0].spheres.center, a[1].spheres.center)
    key = jax.random.fold_in(jax.random.key(7), 4)
    assert leaves_equal(ds.sample_scene(TINY, jax.random.fold_in(key, 0)), a[4])
    with pytest.raises(ds.ConfigError, match="seed"):
        ds.sample_scenes(TINY, seed=-1, n=1)
    # (1.7 had been sample 1, and n = -1 no samples)
    with pytest.raises(ValueError, match=r"sample indices must be integers, got \[1.7\]"):
        ds.sample_scenes(TINY, seed=7, indices=[1.7])
    with pytest.raises(ValueError, match="n = -1: must be an integer >= 0"):
        ds.sample_scenes(TINY, seed=7, n=-1)
    with pytest.raises(ValueError, match="n = -1: must be an integer >= 0"):  # (np.int64(-1))
        ds.sample_scenes(TINY, seed=7, n=np.int64(-1))
    with pytest.raises(ds.ConfigError, match=r"seed = -1: must be an integer in \[0, 2\*\*32\)"):
        ds.sample_scenes(TINY, seed=np.int64(-1), n=1)
    assert leaves_equal(ds.sample_scenes(TINY, seed=7, indices=[4.0])[0], a[4])


def test_tiny_and_huge_light_directions_are_directions():
    """A direction of length 1e-300 (whose square underflows) had given NaN directions and
    a traceback from the noise; scaled by its largest component, it is the x axis."""
    half = float(np.float32(np.sqrt(0.5)))
    for direction, unit in [((1e-300, 0.0, 0.0), [1.0, 0.0, 0.0]),
                            ((-1e-300, 1e-300, 0.0), [-half, half, 0.0])]:
        cfg = TINY.replace(lights=(ds.LightPrior(kind="directional", intensity=(1.0, 1.0),
                                                 direction=direction, cone=0.0),))
        (scene,) = ds.sample_scenes(cfg, seed=0, n=1)
        np.testing.assert_allclose(np.asarray(scene.lights.direction[0]), unit, rtol=1e-7)


def test_impossible_layout_is_a_config_error():
    # two spheres of radius 1 fit by volume (box 2.52 x 2.02 x 2.52 against balls of
    # radius 1.01: 12.83 / 4.32 = 2.97), but their centres, 2.02 apart, not in a square of
    # side 0.5 (diagonal 0.71): found by the placement
    cfg = TINY.replace(spheres=ds.SpheresConfig(count=2, radius=1.0, x=[0, 0.5], z=[0, 0.5]))
    with pytest.raises(ds.ConfigError, match="could not place 2 spheres"):
        ds.sample_scenes(cfg, seed=0, n=1)
    # three do not fit by volume: refused by the configuration, before any placement
    with pytest.raises(ds.ConfigError, match=r"spheres.count = 3: no more than 2 spheres of "
                                             r"radius >= 1 with min_gap 0.02 fit in x \[0, "
                                             r"0.5\], z \[0, 0.5\] \(by volume, with lift "
                                             r"\[0, 0\]\)"):
        ds.SpheresConfig(count=3, radius=1.0, x=[0, 0.5], z=[0, 0.5])
    # the default ranges: (3.6 + 0.62)(0.4 + 0.62)(2.5 + 0.62) / (4/3 pi 0.31^3) = 107.6
    ds.SpheresConfig(count=107)
    with pytest.raises(ds.ConfigError, match="no more than 107 spheres"):
        ds.SpheresConfig(count=108)


# --------------------------------------------------------------------------------------
# Sensor model
# --------------------------------------------------------------------------------------

N_PIX = 200 * 200 * 3


def test_hdr_values_beyond_the_sensor(tmp_path):
    """With ``clamp = false`` a render may exceed 1 by any factor: 2e16 at 1e6 photons is
    2e22 photons (numpy's Poisson draw had failed with "lam value too large"): beyond 1e15
    photons the shot noise (3e-8 relative) is below float32's resolution, and the value is
    kept. 1e30 at exposure 1e10 is 1e40, beyond float32 (had been inf in the observed
    image): an error."""
    img = np.full((2, 2, 3), 0.5)
    img[0, 0, 0] = 2e16
    sensor = ds.SensorModel(photons=1e6, read_sigma=0.0, clip=False, bits=0)
    observed, _ = ds.apply_noise(img, sensor, np.random.default_rng(0))
    assert observed[0, 0, 0] == np.float32(2e16)
    # the others are shot noise: Poisson(5e5) / 1e6, sigma sqrt(5e5) / 1e6 = 7.1e-4
    assert np.all(np.abs(observed.ravel()[1:] - 0.5) < 5 * 7.1e-4)
    # and an image without such values is drawn exactly as numpy draws it (datasets of
    # earlier versions unchanged)
    plain = np.random.default_rng(0).poisson(np.full((2, 2, 3), 5e5)) / 1e6
    observed, _ = ds.apply_noise(np.full((2, 2, 3), 0.5), sensor, np.random.default_rng(0))
    np.testing.assert_array_equal(observed, plain.astype(np.float32))
    # integer codes are no linear values (200 had been taken as linear, then clipped to 1)
    with pytest.raises(ValueError, match=re.escape("image of dtype uint8: must be linear "
                                                   "float values")):
        ds.apply_noise(np.full((2, 2, 3), 200, np.uint8), sensor, np.random.default_rng(0))
    img[0, 0, 0] = 1e30
    with pytest.raises(ValueError, match=re.escape(
            "the observed image holds values up to 1e+40, beyond float32")):
        ds.apply_noise(img, ds.SensorModel(exposure=1e10, photons=0, clip=False, bits=0),
                       np.random.default_rng(0))
    img[0, 0, 0] = 1e3  # an HDR value within both limits
    observed, _ = ds.apply_noise(img, ds.SensorModel(photons=1e6, clip=False, bits=0),
                                 np.random.default_rng(0))
    assert abs(observed[0, 0, 0] - 1e3) < 1.0  # 1e9 photons: relative noise 3e-5
    # a dataset of such values (the audit's configuration): written
    cfg = TINY.replace(image=ds.ImageConfig(width=8, height=6, clamp=False),
                       lights=(ds.LightPrior(kind="point", intensity=(1e18, 1e18)),),
                       noise=ds.SensorModel(photons=1e6, read_sigma=0.0, clip=False, bits=0))
    (sample,) = ds.Dataset(generate(tmp_path / "hdr", n=1, config=cfg).path)
    bright = sample.clean * 1e6 > 1e15
    assert bright.any()
    np.testing.assert_array_equal(sample.observed[bright], sample.clean[bright])


def test_gaussian_read_noise_statistics():
    x, sigma = 0.5, 0.05
    img = np.full((200, 200, 3), x)
    sensor = ds.SensorModel(photons=0, read_sigma=sigma, clip=False, bits=0)
    obs, record = ds.apply_noise(img, sensor, jax.random.key(0))
    assert obs.dtype == np.float32 and obs.shape == img.shape
    assert record["steps"] == ["read"]
    v = obs.astype(np.float64).ravel()
    n = v.size
    # Mean: standard error sigma / sqrt(n). Variance: se(s^2) = sigma^2 sqrt(2 / (n - 1)).
    assert abs(v.mean() - x) < 5 * sigma / math.sqrt(n)
    assert abs(v.var(ddof=1) - sigma**2) < 5 * sigma**2 * math.sqrt(2 / (n - 1))


def test_poisson_shot_noise_statistics():
    x, k = 0.3, 200.0
    img = np.full((200, 200, 3), x)
    sensor = ds.SensorModel(photons=k, read_sigma=0, clip=False, bits=0)
    obs, record = ds.apply_noise(img, sensor, jax.random.key(1))
    assert record["steps"] == ["shot"]
    v = obs.astype(np.float64).ravel()
    n = v.size
    # observed = N / k with N ~ Poisson(lam), lam = k x: mean x, variance x / k.
    lam = k * x
    mu2 = lam / k**2
    mu4 = (lam + 3 * lam**2) / k**4  # fourth central moment of Poisson, scaled
    se_var = math.sqrt((mu4 - mu2**2 * (n - 3) / (n - 1)) / n)
    assert abs(v.mean() - x) < 5 * math.sqrt(mu2 / n)
    assert abs(v.var(ddof=1) - x / k) < 5 * se_var
    # Counts are integers: every value is a multiple of 1 / k.
    np.testing.assert_allclose(v * k, np.rint(v * k), atol=1e-3)


def test_srgb_decode_slope_matches_colour_science():
    s = np.linspace(0.0, 1.0, 41)[1:-1]
    s = s[np.abs(s - 0.04045) > 1e-3]  # the kink
    h = 1e-6
    from diffphong._colour import srgb_decode

    numeric = (srgb_decode(s + h) - srgb_decode(s - h)) / (2 * h)
    np.testing.assert_allclose(_noise.srgb_decode_slope(s), numeric, rtol=1e-6)


@pytest.mark.parametrize(
    "sensor, x",
    [
        (ds.SensorModel(photons=4000.0, read_sigma=0.002, bits=16), 0.4),
        (ds.SensorModel(photons=500.0, read_sigma=0.01, bits=8), 0.5),
        (ds.SensorModel(photons=1000.0, read_sigma=0.002, bits=0), 0.05),
        # quantisation-dominated: without its step^2/12 term the variance is 27 % low
        (ds.SensorModel(photons=0.0, read_sigma=0.004, bits=8), 0.7),
    ],
)
def test_sensor_variance_matches_the_simulated_noise(sensor, x):
    obs, _ = ds.apply_noise(np.full((300, 300, 3), x), sensor, jax.random.key(4))
    v = obs.astype(np.float64).ravel()
    n = v.size
    want = float(sensor.variance(x))
    # The sample variance of near-Gaussian values has standard error var sqrt(2 / (n - 1));
    # the quantisation term is a linearisation (allowance: 1 % of the variance).
    assert abs(v.var(ddof=1) - want) < 5 * want * math.sqrt(2 / (n - 1)) + 0.01 * want
    np.testing.assert_allclose(sensor.weights(np.full(3, x)), 1 / math.sqrt(want))


def test_sensor_weights_need_noise_and_come_from_the_record(tmp_path):
    with pytest.raises(ValueError, match="adds no noise"):
        ds.SensorModel(photons=0, read_sigma=0, bits=0).weights(np.ones(3))
    # Non-finite values (masked or rejected by the fit's nan_policy) get weight 0; a value
    # observed as 0 is weighted as one photon's worth, 1 / 100.
    w = ds.SensorModel(photons=100.0, read_sigma=0.0, bits=0).weights([np.nan, 0.25, 0.0])
    np.testing.assert_allclose(w, [0.0, 1 / math.sqrt(0.25 / 100), 100.0])
    # 1e-300 photons: a value observed as 0 has variance (1 / 1e-300) / 1e-300 = 1e600,
    # beyond float64 (every weight had been 0, and a fit said "every pixel is masked out")
    with pytest.raises(ValueError, match=re.escape("photons = 1e-300: the shot-noise variance "
                                                   "of these values")):
        ds.SensorModel(photons=1e-300, read_sigma=0.0, bits=0).weights([0.0, 0.5])
    generate(tmp_path / "d", n=1)
    data = ds.Dataset(tmp_path / "d")
    assert data.sensor(0) == TINY.noise


def test_sensor_fit_inputs_undo_the_exposure():
    sensor = ds.SensorModel(exposure=2.0, photons=1000.0, read_sigma=0.01, bits=0)
    obs = np.array([0.0, 0.2, 0.8])
    target, w = sensor.fit_inputs(obs)
    # observed = 2 x render + noise: the render-scale target is obs / 2, whose noise
    # sigma is half the observed one, sqrt(obs / 1000 + 0.01^2) / 2 (obs at least one
    # photon, 1 / 1000).
    np.testing.assert_allclose(target, obs / 2)
    np.testing.assert_allclose(w, 2 / np.sqrt(np.array([1e-3, 0.2, 0.8]) / 1000 + 1e-4))
    with pytest.raises(ValueError, match="exposure = 0"):
        ds.SensorModel(exposure=0.0).fit_inputs(obs)
    with pytest.raises(ds.ConfigError, match="noise record has no photons, read_sigma"):
        ds.SensorModel.from_record({"exposure": 1.0, "clip": True, "bits": 8})


def test_cli_fit_weights_by_a_sample_sensor(tmp_path, capsys):
    import fitting
    from diffphong.cli import main

    generate(tmp_path / "d", n=1)
    data = ds.Dataset(tmp_path / "d")
    files = data.files(0)
    observed, _, scene = data[0]
    report = tmp_path / "r.json"
    free = "materials.m0.kd"
    argv = ["fit", str(files["observed"]), "--scene", str(files["scene"]), "--free", free,
            "-o", str(tmp_path / "fit.toml"), "--report", str(report)]
    assert main(argv + ["--sensor", str(files["noise"])]) == 0
    got = json.loads(report.read_text())
    target, _ = data.sensor(0).fit_inputs(observed)
    want = fitting.fit(target, scene, free, variance=data.sensor(0).target_variance)
    np.testing.assert_allclose(got["parameters"][free]["stderr"], want.stderr[free], rtol=1e-4)
    plain = fitting.fit(observed, scene, free)  # pooled variance: different errors
    assert not np.allclose(plain.stderr[free], want.stderr[free], rtol=0.05)
    capsys.readouterr()

    # --profile holds the weights at the fit's predictions: its interval is the profile
    # of that fixed-weight fit (it had been refused), and contains the fitted value
    assert main(argv + ["--force", "--sensor", str(files["noise"]), "--profile",
                        f"{free}[g]"]) == 0
    got = json.loads(report.read_text())
    held = 1 / np.sqrt(data.sensor(0).target_variance(np.asarray(dp.render(want.scene))))
    fixed = fitting.profile(target, want.scene, free, [f"{free}[g]"], weights=held,
                            scale_covariance=False)[f"{free}[g]"]
    prof = got["profiles"][f"{free}[g]"]
    np.testing.assert_allclose([prof["lower"], prof["upper"]], [fixed.lower, fixed.upper],
                               rtol=1e-4)
    assert prof["lower"] < float(np.ravel(want.value[free])[1]) < prof["upper"]
    capsys.readouterr()

    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    for extra, message in [(["--sensor", str(files["noise"]), "--sigma", "0.1"],
                            "--sensor sets the noise model"),
                           (["--sensor", str(files["noise"]), "--space", "srgb"],
                            "--sensor gives the noise of linear values: it does not go with "
                            "--space srgb"),
                           (["--sensor", str(bad)], f"--sensor {bad}: "),
                           (["--sensor", str(tmp_path / "none.json")], "no such file")]:
        assert main(argv + ["--force"] + extra) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err


def test_sensor_weighted_fits_have_calibrated_standard_errors():
    """Shot noise makes highlights noisier than shadows: fits weighted by the sensor's
    variance at the model's predictions report standard errors that match the spread over
    repeated noise draws, and are unbiased. (Weights from the observed values, the plug-in
    that the command line's --sensor had used: kd's green and blue means 2.0 and 1.9 of
    their standard errors low over these draws, and 1.8 over 200.)"""
    import fitting
    from tests import helpers

    free = ["materials.red.kd", "materials.red.ks", "materials.red.alpha"]
    truth = helpers.example_scene(width=32, height=32).astype(jnp.float64)
    clean = np.asarray(dp.render(truth))
    sensor = ds.SensorModel(photons=300.0, read_sigma=0.002, clip=False, bits=0)
    start = eqx_replace_material(truth, kd=0.5, ks=0.3, alpha=20.0)
    draws = 40
    values, stderrs = [], []
    for k in range(draws):
        obs, _ = ds.apply_noise(clean, sensor, jax.random.key(100 + k))
        res = fitting.fit(obs, start, free, variance=sensor.target_variance)
        assert res.success
        values.append(np.concatenate([np.ravel(res.value[n]) for n in free]))
        stderrs.append(np.concatenate([np.ravel(res.stderr[n]) for n in free]))
    values, stderrs = np.array(values), np.array(stderrs)
    # The sample std of n draws has relative standard deviation ~ 1 / sqrt(2 (n - 1)).
    ratio = values.std(axis=0, ddof=1) / stderrs.mean(axis=0)
    assert np.all(np.abs(ratio - 1.0) < 3.0 / np.sqrt(2 * (draws - 1))), ratio
    # The mean of n standard normal z-scores has standard deviation 1 / sqrt(n). Left out:
    # ks's red component, whose highlight clamps at 1 in 3 values (the clip bias, README).
    m = truth.materials
    true = np.concatenate([np.ravel(np.asarray(x)) for x in (m.kd[0], m.ks[0], m.alpha[0])])
    z = ((values - true) / stderrs).mean(axis=0)
    assert np.all(np.abs(np.delete(z, 3)) < 3.0 / np.sqrt(draws)), z


def eqx_replace_material(scene, *, kd, ks, alpha):
    """``scene`` with material 0's kd, ks (grey) and alpha replaced."""
    import equinox as eqx

    m = scene.materials
    return eqx.tree_at(lambda s: (s.materials.kd, s.materials.ks, s.materials.alpha), scene,
                       (m.kd.at[0].set(kd), m.ks.at[0].set(ks), m.alpha.at[0].set(alpha)))


def test_exposure_scales_the_signal_before_the_shot_and_read_noise():
    """SPEC's order: exposure e, then Poisson(k e x) / k (variance e x / k, values on the
    1/k lattice), then read noise of variance sigma^2 whatever e (not e^2 x / k, e sigma)."""
    x, e, k = 0.2, 2.0, 100.0
    obs, _ = ds.apply_noise(np.full((100, 100, 3), x),
                            ds.SensorModel(exposure=e, photons=k, read_sigma=0, clip=False,
                                           bits=0), jax.random.key(3))
    v = obs.astype(np.float64).ravel()
    np.testing.assert_allclose(v * k, np.rint(v * k), atol=1e-3)
    bound = 5 * math.sqrt(2 / (v.size - 1))  # of the sample variance, relative
    assert abs(v.mean() - e * x) < 5 * math.sqrt(e * x / k / v.size)
    assert abs(v.var(ddof=1) / (e * x / k) - 1) < bound
    obs, _ = ds.apply_noise(np.full((100, 100, 3), 0.3),
                            ds.SensorModel(exposure=3.0, photons=0, read_sigma=0.05, clip=False,
                                           bits=0), jax.random.key(4))
    v = obs.astype(np.float64).ravel()
    assert abs(v.var(ddof=1) / 0.05**2 - 1) < bound


def test_noise_is_seeded_exposure_clips_and_quantises(tmp_path):
    img = np.random.default_rng(0).uniform(0, 1, (8, 8, 3))
    sensor = ds.SensorModel(exposure=1.5, photons=100, read_sigma=0.02, bits=8)
    a, rec = ds.apply_noise(img, sensor, jax.random.key(5))
    b, _ = ds.apply_noise(img, sensor, jax.random.key(5))
    c, _ = ds.apply_noise(img, sensor, jax.random.key(6))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert rec["steps"] == ["exposure", "shot", "read", "clip", "quantise8"]
    assert rec["clipped_high"] > 0.2  # exposure 1.5 saturates a third of the values
    assert a.min() >= 0 and a.max() <= 1
    codes = srgb_encode(a.astype(np.float64)) * 255
    np.testing.assert_allclose(codes, np.rint(codes), atol=1e-3)
    save_image(tmp_path / "o.png", a)  # the PNG holds exactly these codes
    np.testing.assert_allclose(load_image(tmp_path / "o.png"), a, rtol=0, atol=1e-6)
    plain, rec = ds.apply_noise(img, ds.SensorModel(photons=0, read_sigma=0, bits=0), 0)
    assert rec["steps"] == ["clip"]
    np.testing.assert_array_equal(plain, img.astype(np.float32))
    # without the clip step nothing is clipped (the record had said ~25 % each)
    raw, rec = ds.apply_noise(img, ds.SensorModel(exposure=1.5, read_sigma=0.1, clip=False,
                                                  bits=0), 0)
    assert "clip" not in rec["steps"] and raw.max() > 1 and raw.min() < 0
    assert rec["clipped_low"] == rec["clipped_high"] == 0
    # quantisation rounds to the nearest code: linear 0.5 encodes to 0.73536 (187.52 of
    # 255), so code 188, decoded by colour-science (floor's 187 is 0.4982; an audit)
    q, _ = ds.apply_noise(np.full((4, 4, 3), 0.5), ds.SensorModel(photons=0, read_sigma=0,
                                                                   bits=8), 0)
    expected = colour.cctf_decoding(188 / 255, function="sRGB")
    np.testing.assert_allclose(q, np.float32(expected), rtol=0, atol=0)
    # the record's clipped fractions: a third of the values below 0, a sixth above 1
    x = np.full((6, 2, 3), 0.5)
    x[:2], x[2] = -1.0, 2.0
    _, rec = ds.apply_noise(x, ds.SensorModel(photons=0, read_sigma=0, bits=0), 0)
    assert rec["clipped_low"] == pytest.approx(1 / 3)
    assert rec["clipped_high"] == pytest.approx(1 / 6)


# --------------------------------------------------------------------------------------
# Batch rendering
# --------------------------------------------------------------------------------------


def test_render_batch_matches_single_renders():
    scenes = [s.astype(jnp.float32) for s in ds.sample_scenes(TINY, seed=2, n=5)]
    batch = ds.render_batch(scenes, chunk=CHUNK)
    assert batch.shape == (5, 16, 24, 3)
    for s, img in zip(scenes, batch):
        np.testing.assert_allclose(img, np.asarray(dp.render(s)), rtol=0, atol=1e-5)
    stacked = ds.stack_scenes(scenes)
    assert stacked.spheres.center.shape == (5, 2, 3)
    np.testing.assert_array_equal(ds.render_batch(stacked, chunk=CHUNK), batch)
    # The default chunk (by rays per call: all 5 tiny scenes in one call) and a generator.
    assert ds.auto_chunk(scenes[0]) == 64
    np.testing.assert_allclose(ds.render_batch(iter(scenes)), batch, rtol=0, atol=1e-6)
    assert leaves_equal(ds.index_scene(stacked, 3), scenes[3])
    assert leaves_equal(ds.index_scene(stacked, np.int64(-1)), scenes[4])
    # 0-d integer arrays and traced indices too (the review: they had been refused)
    assert leaves_equal(ds.index_scene(stacked, jnp.array(2)), scenes[2])
    np.testing.assert_array_equal(
        jax.jit(lambda i: ds.index_scene(stacked, i).camera.eye)(np.array(1)),
        scenes[1].camera.eye)
    # (7 of 5 had been scene 4; a single scene's batch size its eye's 3, then an IndexError)
    with pytest.raises(IndexError, match=r"i = 7: must be an integer in \[-5, 5\)"):
        ds.index_scene(stacked, 7)
    with pytest.raises(ValueError, match=r"a single scene, not a stacked one \(its "
                                         r"camera.eye has shape \(3,\)"):
        ds.render_batch(scenes[0])
    with pytest.raises(ValueError, match="chunk = 2.5: must be an integer >= 1"):
        ds.render_batch(scenes, chunk=2.5)
    other = ds.sample_scenes(TINY.replace(spheres=ds.SpheresConfig(count=3)), seed=2, n=1)
    with pytest.raises(ValueError, match="scene 1 has a different structure"):
        ds.stack_scenes([scenes[0], other[0]])
    # render_stacked traced (review: the host padding had made it a TracerArrayConversion)
    np.testing.assert_allclose(jax.jit(ds.render_stacked)(stacked), batch, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="render_stacked: no scenes given"):
        ds.render_stacked(jax.tree_util.tree_map(lambda x: x[:0], stacked))
    with pytest.raises(ValueError, match="NaN or infinite"):
        ds.apply_noise(np.full((2, 2, 3), np.nan), TINY.noise, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"image of shape \(4, 3\): must be \(H, W, 3\)"):
        ds.apply_noise(np.zeros((4, 3)), TINY.noise, np.random.default_rng(0))
    # also without shot noise (it had said "values up to nan, beyond float32")
    with pytest.raises(ValueError, match=r"the image holds 12 NaN or infinite value\(s\)"):
        ds.apply_noise(np.full((2, 2, 3), np.nan), ds.SensorModel(photons=0),
                       np.random.default_rng(0))


# --------------------------------------------------------------------------------------
# Dataset on disk
# --------------------------------------------------------------------------------------


def test_same_seed_gives_bit_identical_datasets(tmp_path):
    r1 = generate(tmp_path / "a", n=5, seed=11)
    generate(tmp_path / "b", n=5, seed=11)
    a, b = tree_hashes(tmp_path / "a"), tree_hashes(tmp_path / "b")
    assert a == b
    names = {f"0000{i}_{r}" for i in range(5) for r in ("clean.exr", "observed.png")}
    names |= {f"0000{i}_{r}" for i in range(5) for r in ("scene.toml", "noise.json")}
    assert set(a) == names | {"manifest.json", "config.toml"}
    assert (r1.n, r1.written, r1.skipped) == (5, 5, 0)
    assert "5 samples" in r1.summary() and "images/s" in r1.summary()
    c = tree_hashes(generate(tmp_path / "c", n=5, seed=12).path)
    for i in range(5):
        for role in ("clean.exr", "observed.png", "scene.toml"):
            assert a[f"0000{i}_{role}"] != c[f"0000{i}_{role}"]


def test_manifest_and_loader(tmp_path):
    out = generate(tmp_path / "d", n=4, seed=3).path
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["generator_version"] == dp.__version__
    assert manifest["seed"] == 3 and manifest["n"] == 4
    assert ds.SynthConfig.from_dict(manifest["config"]) == TINY
    assert manifest["files"]["00002_scene.toml"] == sha(out / "00002_scene.toml")
    assert len(manifest["files"]) == 4 * 4 + 1

    data = ds.Dataset(out)
    assert len(data) == 4 and data.config == TINY and data.seed == 3
    scenes = ds.sample_scenes(TINY, seed=3, n=4)
    for i, (observed, clean, scene) in enumerate(data):
        assert observed.shape == clean.shape == (16, 24, 3) and observed.dtype == np.float32
        assert leaves_equal(scene, scenes[i])  # the scene file holds the sampled values exactly
        np.testing.assert_allclose(
            clean, np.asarray(dp.render(scene.astype(jnp.float32))), rtol=0, atol=1e-5
        )
        assert 0.003 < np.sqrt(np.mean((observed - clean) ** 2)) < 0.2
    noise = data.noise(1)
    assert noise["steps"] == ["shot", "read", "clip", "quantise8"] and noise["index"] == 1
    batch = data.load_batch()
    assert batch.observed.shape == (4, 16, 24, 3) and batch.clean.shape == (4, 16, 24, 3)
    assert batch.scene.spheres.center.shape == (4, 2, 3)
    assert leaves_equal(ds.index_scene(batch.scene, 2), data[2].scene)
    np.testing.assert_array_equal(data.load_batch([3, 0]).observed[1], batch.observed[0])
    with pytest.raises(TypeError, match=re.escape("config must be a SynthConfig, got str "
                                                  "(data_synth.load_config reads")):
        ds.generate_dataset(tmp_path / "other", "examples/synth.toml")
    # a slice selects from range(n) (had been "'slice' object is not iterable")
    np.testing.assert_array_equal(data.load_batch(slice(1, None, 2)).observed,
                                  batch.observed[1::2])


def test_loader_names_corrupted_and_missing_files(tmp_path):
    out = generate(tmp_path / "d", n=3).path
    png = out / "00000_observed.png"
    data = bytearray(png.read_bytes())
    data[len(data) // 2] ^= 0xFF
    png.write_bytes(bytes(data))
    (out / "00002_scene.toml").unlink()
    (out / "00001_noise.json").write_text("{}")
    with pytest.raises(ds.DatasetError) as info:
        ds.Dataset(out)
    msg = str(info.value)
    assert str(out) in msg and "3 of 13 files failed verification" in msg
    assert "missing: 00002_scene.toml" in msg
    assert "checksum mismatch: 00000_observed.png, 00001_noise.json" in msg
    assert msg.endswith("(diffphong synth with the dataset's config, seed and n and --force "
                        "generates it again)")
    assert len(ds.Dataset(out, verify=False)) == 3
    with pytest.raises(ds.DatasetError, match="no manifest.json"):
        ds.Dataset(tmp_path)


def test_loader_names_malformed_manifests_and_bad_indices(tmp_path):
    out = generate(tmp_path / "d", n=2).path
    good = json.loads((out / "manifest.json").read_text())
    data = ds.Dataset(out)
    for index in (slice(0, 2), "0", 1.0, True):
        with pytest.raises(TypeError, match="a sample index must be an integer"):
            data[index]

    def edited(change):
        m = json.loads(json.dumps(good))
        change(m)
        (out / "manifest.json").write_text(json.dumps(m))

    for change, message in ((lambda m: m.pop("seed"), "malformed manifest: no 'seed'"),
                            (lambda m: m["samples"][0].pop("clean"),
                             "malformed manifest: sample 0 has no clean"),
                            (lambda m: m["files"].update({"../x.toml": "0" * 64}),
                             "'../x.toml' is not a file name in the dataset directory"),
                            # (audit: a version this code does not know had been read)
                            (lambda m: m.update(format_version=99),
                             "manifest.json: format_version = 99: this diffphong reads "
                             "version 1 datasets")):
        edited(change)
        with pytest.raises(ds.DatasetError, match=re.escape(message)):
            ds.Dataset(out)
    # nested too deeply for json (audit: a RecursionError traceback)
    (out / "manifest.json").write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(ds.DatasetError, match=re.escape(
            "manifest.json: unreadable manifest: JSON nested too deeply to read")):
        ds.Dataset(out)
    (out / "manifest.json").write_text(json.dumps(good))
    noise = out / good["samples"][0]["noise"]
    noise.write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(ds.DatasetError, match=re.escape(
            f"{noise}: unreadable noise record: JSON nested too deeply to read")):
        ds.Dataset(out, verify=False).sensor(0)
    with pytest.raises(ds.DatasetError, match="config.toml: not a directory"):
        ds.Dataset(out / "config.toml")


@pytest.mark.parametrize("shadows", [False, True])
def test_samples_do_not_depend_on_n_or_chunk(tmp_path, shadows):
    """One vmap over a whole chunk was fused differently for each batch size, so a
    sample's last float32 bits depended on --n and --chunk (audits: 486 of 2304 values of
    sample 0 between --n 1 and --n 4 with shadows, 306 of 1152 between batches of 8 and
    64 without). Sample 0 of n = 1, of n = 11 in chunks of 3 and 11, and of a run resumed
    with another chunk: the same bytes."""
    cfg = TINY.replace(image=ds.ImageConfig(width=24, height=16, shadows=shadows),
                       noise=ds.SensorModel(photons=500.0, read_sigma=0.01, bits=0))
    runs = {"one": dict(n=1), "chunk3": dict(n=11), "chunk11": dict(n=11, chunk=11)}
    files = {}
    for name, kw in runs.items():
        out = ds.generate_dataset(tmp_path / name, cfg, progress=False,
                                  **{"chunk": CHUNK, **kw}).path
        files[name] = ds.Dataset(out).files(0)
    for name in runs:
        for role in ("clean", "observed", "scene", "noise"):
            assert files[name][role].read_bytes() == files["one"][role].read_bytes(), (name,
                                                                                     role)
    with pytest.raises(KeyboardInterrupt):
        generate(tmp_path / "part", n=11, config=cfg, on_sample=_stop_after(4))
    resumed = ds.generate_dataset(tmp_path / "part", cfg, n=11, chunk=5, progress=False)
    assert resumed.skipped >= 1
    assert tree_hashes(resumed.path) == tree_hashes(tmp_path / "chunk3")


def test_numpy_integers_are_integers(tmp_path):
    # (np.int64(2) had been "n = 2: must be an integer >= 1")
    assert ds.generate_dataset(tmp_path / "np", TINY, n=np.int64(1), chunk=np.int32(2),
                               progress=False).n == 1


def _stop_after(k):
    done = []

    def callback(i):
        done.append(i)
        if len(done) == k:
            raise KeyboardInterrupt

    return callback


def test_interrupted_generation_resumes_bit_identically(tmp_path):
    ref = generate(tmp_path / "ref", n=7).path
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        generate(out, n=7, on_sample=_stop_after(4))
    assert not (out / "manifest.json").exists() and (out / "progress" / "header.json").exists()
    with pytest.raises(ds.DatasetError, match="incomplete dataset"):
        ds.Dataset(out)
    # Damage one finished sample and leave a temporary file, as a kill mid-write would.
    (out / "00001_clean.exr").write_bytes(b"truncated")
    (out / ".00004_clean.exr.dead.tmp").write_bytes(b"partial")
    result = generate(out, n=7)
    assert (result.written, result.skipped) == (4, 3)
    assert tree_hashes(out) == tree_hashes(ref)
    assert not any(p.name.startswith(".") for p in out.rglob("*"))
    ds.Dataset(out)


def test_killed_process_resumes_bit_identically(tmp_path):
    """A real SIGKILL of a `python -c` generator (float32 mode) part-way, then a resume."""
    ref = generate(tmp_path / "ref", n=6, seed=4).path
    out = tmp_path / "run"
    script = textwrap.dedent(
        f"""
        import sys, time
        import data_synth as ds
        cfg = ds.loads_config({TINY.dumps()!r})
        def tick(i):
            print(i, flush=True)
            time.sleep(0.3)
        ds.generate_dataset({str(out)!r}, cfg, n=6, seed=4, chunk={CHUNK}, progress=False,
                            on_sample=tick)
        """
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, cwd=REPO
    )
    try:
        lines = [proc.stdout.readline() for _ in range(3)]
        assert [int(s) for s in lines] == [0, 1, 2]
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    assert not (out / "manifest.json").exists()
    result = generate(out, n=6, seed=4)
    assert result.skipped >= 3 and result.written + result.skipped == 6
    assert tree_hashes(out) == tree_hashes(ref)


def test_refuses_to_overwrite_without_force(tmp_path):
    out = generate(tmp_path / "d", n=3).path
    before = tree_hashes(out)
    with pytest.raises(ds.DatasetExistsError) as info:
        generate(out, n=3)
    assert str(out) in str(info.value) and "--force" in str(info.value)
    with pytest.raises(ds.DatasetExistsError, match="--force"):
        generate(out, n=3, seed=5)
    assert tree_hashes(out) == before
    result = generate(out, n=3, seed=5, force=True)
    assert result.written == 3 and ds.Dataset(out).seed == 5

    partial = tmp_path / "p"
    with pytest.raises(KeyboardInterrupt):
        generate(partial, n=4, on_sample=_stop_after(1))
    with pytest.raises(ds.DatasetExistsError, match="different seed"):
        generate(partial, n=4, seed=1)
    with pytest.raises(ds.DatasetExistsError, match="different config"):
        generate(partial, n=4, config=TINY.replace(noise=ds.SensorModel(bits=16)))
    # begun under another JAX (its bits may differ): not resumed either
    header = partial / "progress" / "header.json"
    record = json.loads(header.read_text())
    assert record["jax_version"] == jax.__version__
    header.write_text(json.dumps({**record, "jax_version": "0.0.1"}))
    with pytest.raises(ds.DatasetExistsError, match=r"a partial dataset with a different "
                                                    r"jax_version \(not resumable\)"):
        generate(partial, n=4)

    other = tmp_path / "o"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(ds.DatasetExistsError) as info:
        generate(other, n=3)
    # (had said "to overwrite it": nothing is overwritten there)
    assert str(info.value) == (f"{other}: directory is not empty and holds no diffphong "
                               f"dataset; pass --force (force=True) to write the dataset "
                               f"beside its files (they stay), or choose another directory")
    generate(other, n=3, force=True)
    assert (other / "notes.txt").read_text() == "keep me"

    foreign = tmp_path / "f"
    foreign.mkdir()
    (foreign / "manifest.json").write_text("not json")
    with pytest.raises(ds.DatasetExistsError,
                       match="holds a manifest.json that is not a diffphong dataset's"):
        generate(foreign, n=3)
    (tmp_path / "file").write_text("mine")
    with pytest.raises(ds.DatasetExistsError, match="exists and is not a directory"):
        generate(tmp_path / "file", n=3, force=True)
    assert (tmp_path / "file").read_text() == "mine"


def test_dataset_without_its_manifest_is_not_replaced(tmp_path):
    """A complete dataset whose manifest.json was removed: nothing shows its files are a
    dataset's, so --force refuses to replace them; the error had called them "not a
    diffphong dataset's", and it now says what to do."""
    out = generate(tmp_path / "d", n=3).path
    (out / "manifest.json").unlink()
    before = tree_hashes(out)
    with pytest.raises(ds.DatasetExistsError) as info:
        generate(out, n=3, force=True)
    msg = str(info.value)
    assert msg.startswith(f"{out}: directory is not empty and holds no diffphong dataset; "
                          "00000_clean.exr, 00000_noise.json")
    assert msg.endswith("would be replaced, and nothing there says they are a dataset's (if "
                        "its manifest.json was removed, delete its files yourself): choose an "
                        "empty or new directory")
    assert "not a diffphong dataset's" not in msg
    assert tree_hashes(out) == before


def test_force_replaces_only_a_diffphong_dataset(tmp_path):
    """--force had deleted a foreign manifest, a user's config.toml, files named like
    samples and a user folder progress/ (it deleted by name)."""
    foreign = tmp_path / "f"
    (foreign / "progress" / "run1").mkdir(parents=True)
    files = {"manifest.json": '{"name": "my web app"}', "config.toml": "mine = 1",
             "2023_scene.toml": "x", "progress/run1/log.txt": "log", "notes.txt": "n"}
    for name, text in files.items():
        (foreign / name).write_text(text)
    before = tree_hashes(foreign)
    with pytest.raises(ds.DatasetExistsError, match=re.escape(
            "2023_scene.toml, config.toml, manifest.json, progress/ would be replaced, and "
            "they are not a diffphong dataset's: choose an empty or new directory")):
        generate(foreign, n=3, force=True)
    assert tree_hashes(foreign) == before
    # a dataset's own files go; a user's beside them stay, even if named like samples
    out = generate(tmp_path / "d", n=3).path
    (out / "notes.txt").write_text("keep")
    (out / "123_scene.toml").write_text("keep")  # not this dataset's index width
    (out / "progress").mkdir()
    (out / "progress" / "mine.txt").write_text("keep")
    generate(out, n=2, seed=4, force=True)
    for name in ("notes.txt", "123_scene.toml", "progress/mine.txt"):
        assert (out / name).read_text() == "keep"
    assert not (out / "00002_scene.toml").exists()  # the old dataset's third sample
    assert ds.Dataset(out).seed == 4


def test_cli_run(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    _cli.add_arguments(parser)
    cfg = tmp_path / "c.toml"
    cfg.write_text(TINY.dumps())
    out = tmp_path / "d"
    args = parser.parse_args(["--config", str(cfg), "--n", "3", "--seed", "1", "--out", str(out)])
    args.chunk, args.quiet = CHUNK, True
    assert _cli.run(args) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 and "3 samples" in lines[0] and "images/s" in lines[0]
    assert len(ds.Dataset(out)) == 3

    assert _cli.run(args) == 2  # exists, no --force
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--force" in err[0]

    cfg.write_text("[noise]\nread_sigma = -1\n")
    assert _cli.run(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "noise.read_sigma = -1" in err[0]

    bad = parser.parse_args(["--n", "0", "--out", str(tmp_path / "e")])
    assert _cli.run(bad) == 2 and "--n 0" in capsys.readouterr().err
    # 2**32 + 1: sample indices are 32-bit (this had been a MemoryError traceback for 1e12,
    # after config.toml was written)
    bad = parser.parse_args(["--n", str(2**32 + 1), "--out", str(tmp_path / "e")])
    assert _cli.run(bad) == 2
    assert capsys.readouterr().err.strip() == (
        "diffphong synth: error: --n 4294967297: must be in [1, 2**32] (sample indices are "
        "32-bit)")
    with pytest.raises(ValueError, match=r"n = 4294967297: must be an integer in \[1, 2\*\*32\]"):
        ds.generate_dataset(tmp_path / "e", TINY, n=2**32 + 1, progress=False)
    assert not (tmp_path / "e").exists()


def test_recover_dataset_example_keeps_a_dataset_it_did_not_write(tmp_path, capsys):
    """``examples/recover_dataset.py --out DIR`` had replaced any dataset in DIR (it passed
    force=True): now that needs --force, and the refusal is one line."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "recover_dataset", REPO / "examples" / "recover_dataset.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    mine = tmp_path / "mine"
    generate(mine, n=2)
    before = tree_hashes(mine)
    assert example.main(["--n", "1", "--size", "16", "--out", str(mine)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"recover_dataset.py: error: {mine}: already holds a complete dataset; "
                   f"pass --force (force=True) to overwrite it, or choose another directory"]
    assert tree_hashes(mine) == before
    # bad arguments are one line too (--n 0 and --size 0 had been tracebacks)
    for argv, message in ((["--n", "0"], "--n '0': must be an integer >= 1"),
                          (["--size", "0"], "--size '0': must be an integer >= 1")):
        with pytest.raises(SystemExit) as e:
            example.main(argv)
        assert e.value.code == 2 and message in capsys.readouterr().err
    assert example.main(["--n", "1", "--size", "8", "--seed", "-1"]) == 2
    assert capsys.readouterr().err.strip() == ("recover_dataset.py: error: seed = -1: must be "
                                               "an integer in [0, 2**32)")
    # and it runs: one sample at 16^2, fitted with the background masked out
    assert example.main(["--n", "1", "--size", "16", "--out", str(tmp_path / "run")]) == 0
    out = capsys.readouterr().out
    assert "recovered 1 samples in" in out
    for name in example.FREE:
        assert re.search(rf"^  {re.escape(name)} +median \|error\| [0-9.]+, median "
                         rf"\|error\|/stderr [0-9.]+$", out, re.M), out


def test_batched_renders_check_each_camera_as_render_does():
    """dp.render refuses a camera scene files refuse; render_batch and render_stacked had
    rendered one silently (a target at the eye: a black image; a review). Each is named by
    its place in the batch; cameras near the limits (fov_y 179.5, up 1e-5 off the view in
    float64) take the exact check and render."""
    scene = dp.load_scene("examples/scene.toml").replace_camera(width=8, height=6)
    for bad, message in ((scene.replace_camera(target=scene.camera.eye), "target = .*: must "
                          "differ from eye"),
                         (scene.replace_camera(fov_y=180.0), r"fov_y = 180(\.0)?: must be in"),
                         (scene.replace_camera(up=[0.0, -2.0, -10.0]), "up = .*: must be "
                          "non-zero and not parallel")):
        with pytest.raises(ValueError, match=rf"^scenes\[2\]\.camera\.{message}"):
            ds.render_batch([scene, scene, bad])
        with pytest.raises(ValueError, match=rf"^scenes\[1\]\.camera\.{message}"):
            ds.render_stacked(ds.stack_scenes([scene, bad]))
    f = np.array([0.0, -1.0, -5.0]) / math.sqrt(26.0)
    near = [scene.replace_camera(fov_y=179.5),
            scene.replace_camera(up=list(f + 1e-5 * np.array([1.0, 0.0, 0.0])))]
    images = ds.render_batch([scene] + near)
    for k, s in enumerate(near, start=1):
        np.testing.assert_allclose(images[k], np.asarray(dp.render(s)), atol=1e-6)


def test_hidden_user_files_are_neither_deleted_nor_ignored(tmp_path):
    """Any hidden name containing ".tmp" had been taken for a temporary file of the
    dataset's: a directory holding only ``.env.tmpl`` counted as empty, was written into
    without --force and lost the file (and --force deleted such files beside a dataset).
    Only the names of the dataset's own atomic writes are its temporary files."""
    mine = {".env.tmpl": "SECRET=1", ".notes.tmp": "keep", ".tmpfile": "keep"}
    user = tmp_path / "u"
    user.mkdir()
    for name, text in mine.items():
        (user / name).write_text(text)
    with pytest.raises(ds.DatasetExistsError, match="directory is not empty"):
        generate(user, n=2)
    assert {p.name for p in user.iterdir()} == set(mine)
    generate(user, n=2, force=True)  # beside them: they stay
    generate(user, n=2, seed=1, force=True)  # replacing the dataset: they still stay
    for name, text in mine.items():
        assert (user / name).read_text() == text
    # the dataset's own leftovers (each writer's pattern) are still cleaned up
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        generate(out, n=3, on_sample=_stop_after(1))
    stale = [".00002_clean.0a1b2c3d.tmp.exr", ".00002_observed.tmp-0a1b2c3d.png",
             ".00002_scene.toml.0123456789ab.tmp", ".manifest.json.0123456789ab.tmp",
             "progress/.00002.json.0123456789ab.tmp"]
    for name in stale:
        (out / name).write_bytes(b"partial")
    generate(out, n=3)
    assert not [name for name in stale if (out / name).exists()]
    ds.Dataset(out)


def test_force_keeps_user_files_named_like_samples_of_other_types(tmp_path):
    """--force removed every ``<index>_<role>.<any letters>`` below the old n, so a user's
    ``00000_observed.jpg`` (a figure), ``00001_scene.bak`` or ``00001_noise.txt`` beside
    the dataset was deleted; the dataset writes only .exr, .png, .toml and .json."""
    out = generate(tmp_path / "d", n=2).path
    mine = {"00000_observed.jpg": "figure", "00001_scene.bak": "edited", "00001_noise.txt": "n",
            "00000_clean.tiff": "t"}
    for name, text in mine.items():
        (out / name).write_text(text)
    generate(out, n=2, seed=3, force=True)
    for name, text in mine.items():
        assert (out / name).read_text() == text
    assert ds.Dataset(out).seed == 3
    # and in a directory that holds no dataset they are not a clash (nothing replaces them)
    other = tmp_path / "o"
    other.mkdir()
    (other / "00000_observed.jpg").write_text("figure")
    generate(other, n=1, force=True)
    assert (other / "00000_observed.jpg").read_text() == "figure"


def test_loader_refuses_a_manifest_inconsistent_with_itself(tmp_path):
    """The manifest's own content was not checked: a sample table whose sample 1 named
    sample 2's observed image (one character changed) loaded, pairing sample 2's image
    with sample 1's scene, and a config value changed under its config_sha256 became
    ``Dataset.config``."""
    out = generate(tmp_path / "d", n=3).path
    path = out / "manifest.json"
    good = json.loads(path.read_text())

    def load_with(change):
        m = json.loads(json.dumps(good))
        change(m)
        path.write_text(json.dumps(m, indent=1, sort_keys=True) + "\n")
        return ds.Dataset(out)

    with pytest.raises(ds.DatasetError, match=r"sample 1 .*00002_observed\.png"):
        load_with(lambda m: m["samples"][1].update(observed="00002_observed.png"))
    with pytest.raises(ds.DatasetError, match="sample 0"):
        load_with(lambda m: m["samples"][0].update(index=2))
    with pytest.raises(ds.DatasetError, match=r"n = 2 .* 3 samples"):
        load_with(lambda m: m.update(n=2))
    with pytest.raises(ds.DatasetError, match="config_sha256"):
        load_with(lambda m: m["config"]["noise"].update(photons=808.0))
    data = load_with(lambda m: None)
    assert data.config == TINY and len(data) == 3
