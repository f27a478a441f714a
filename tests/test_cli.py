"""The diffphong command line: outputs, refusal to overwrite, one-line errors."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

import diffphong as dp
from diffphong.cli import _settings_mismatch, main

SCENE = """
[camera]
eye = [0, 1.5, 5]
target = [0, 0.5, 0]
up = [0, 1, 0]
fov_y = 45
width = 24
height = 20

[materials.red]
ka = 0.1
kd = [0.7, 0.2, 0.2]
ks = 0.5
alpha = 32

[[spheres]]
center = [0, 0.5, 0]
radius = 1.0
material = "red"

[[lights]]
type = "point"
position = [3, 4, 3]
ambient = 0.1
diffuse = 20
specular = 20
"""


@pytest.fixture
def scene_file(tmp_path):
    p = tmp_path / "scene.toml"
    p.write_text(SCENE)
    return p


def test_render_exr_matches_library_and_stores_scene(tmp_path, scene_file):
    out = tmp_path / "out.exr"
    assert main(["render", str(scene_file), "-o", str(out)]) == 0
    img = dp.load_image(out)
    expected = np.asarray(dp.render(dp.load_scene(scene_file)), dtype=np.float32)
    np.testing.assert_array_equal(img, expected)
    meta = dp.load_metadata(out)
    # The header holds the scene as TOML text, which loads back to the same scene.
    again = dp.loads_scene(meta["scene"])
    assert float(again.materials.alpha[0]) == 32.0
    assert "samples=1" in meta["render"]


def test_render_flags_change_options(tmp_path):
    """The flags reach the image, each of them (an audit: with --shadows, or all three,
    ignored, only the header had been checked): the EXR is the library's render with the
    three options, and differs from the renders with any one of them left out. The
    sphere over a floor, lit from above, casts a shadow on it."""
    scene_file = tmp_path / "floor.toml"
    scene_file.write_text(SCENE + '\n[materials.floor]\nka = 0.1\nkd = [0.3, 0.6, 0.3]\n'
                          'ks = 0.1\nalpha = 8\n\n[[planes]]\nequation = [0, 1, 0, 0.5]\n'
                          'material = "floor"\n')
    out = tmp_path / "out.exr"
    assert main(["render", str(scene_file), "-o", str(out), "--samples", "2",
                 "--model", "blinn-phong", "--shadows"]) == 0
    meta = dp.load_metadata(out)
    assert "model=blinn-phong" in meta["render"] and "samples=2" in meta["render"]
    scene = dp.load_scene(scene_file)
    flags = dict(samples=2, model="blinn-phong", shadows=True)
    img = dp.load_image(out)
    np.testing.assert_array_equal(img, np.asarray(dp.render(scene.replace_options(**flags)),
                                                  np.float32))
    for left_out, default in (("samples", 1), ("model", "phong"), ("shadows", False)):
        other = np.asarray(dp.render(scene.replace_options(**{**flags, left_out: default})))
        assert np.abs(other - img).max() > 1e-3, left_out


def test_render_refuses_to_overwrite(tmp_path, scene_file, capsys):
    out = tmp_path / "out.png"
    out.write_bytes(b"precious")
    assert main(["render", str(scene_file), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(out) in err and "--force" in err
    assert out.read_bytes() == b"precious"
    assert main(["render", str(scene_file), "-o", str(out), "--force"]) == 0
    assert dp.load_image(out).shape == (20, 24, 3)


def test_render_bad_scene_is_one_line_error(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(SCENE.replace("ka = 0.1", "ka = 1.5"))
    assert main(["render", str(bad), "-o", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "[materials.red] ka = 1.5" in err and "[0, 1]" in err
    assert not (tmp_path / "x.png").exists()


def test_render_checks_bits_and_half_before_rendering(tmp_path, scene_file, capsys,
                                                     monkeypatch):
    import diffphong._render

    def no_render(scene):
        raise AssertionError("rendered before the output options were checked")

    monkeypatch.setattr(diffphong._render, "render", no_render)
    for name, flags, message in (("a.jpg", ["--bits", "16"], ".jpg supports only 8 bits per "
                                                             "channel, got --bits 16"),
                                 ("a.png", ["--half"], "--half is only valid for .exr files"),
                                 ("a.exr", ["--bits", "8"], "--bits 8 is not valid for .exr")):
        out = tmp_path / name
        assert main(["render", str(scene_file), "-o", str(out)] + flags) == 2
        err = capsys.readouterr().err
        assert f"-o {out}: {message}" in err and len(err.strip().splitlines()) == 1, err
        assert not out.exists()


def test_render_bad_extension_and_missing_file(tmp_path, scene_file, capsys):
    assert main(["render", str(scene_file), "-o", str(tmp_path / "x.bmpx")]) == 2
    assert "unsupported extension" in capsys.readouterr().err
    assert main(["render", str(tmp_path / "nope.toml"), "-o", str(tmp_path / "x.png")]) == 2
    assert "nope.toml" in capsys.readouterr().err


def test_bad_flag_values_are_rejected(scene_file, capsys):
    with pytest.raises(SystemExit) as e:
        main(["render", str(scene_file), "-o", "x.png", "--samples", "0"])
    assert e.value.code == 2
    assert "--samples '0': must be >= 1" in capsys.readouterr().err


def test_fit_end_to_end(tmp_path, scene_file):
    truth = dp.load_scene(scene_file)
    target = tmp_path / "target.exr"
    dp.save_image(target, dp.render(truth))
    init = tmp_path / "init.toml"
    init.write_text(SCENE.replace("kd = [0.7, 0.2, 0.2]", "kd = [0.5, 0.3, 0.1]"))
    out, report, plot = tmp_path / "fit.toml", tmp_path / "r.json", tmp_path / "fit.png"
    rc = main(["fit", str(target), "--scene", str(init), "--free", "materials.red.kd",
               "-o", str(out), "--report", str(report), "--plot", str(plot)])
    assert rc == 0
    fitted = dp.load_scene(out)
    np.testing.assert_allclose(np.asarray(fitted.materials.kd[0]), [0.7, 0.2, 0.2], rtol=1e-4)
    rep = json.loads(report.read_text())
    p = rep["parameters"]["materials.red.kd"]
    assert p["initial"] == pytest.approx([0.5, 0.3, 0.1])
    assert p["value"] == pytest.approx([0.7, 0.2, 0.2], rel=1e-4)
    assert len(p["stderr"]) == 3
    for key in ("status", "iterations", "final_loss", "time_s"):
        assert key in rep
    assert plot.stat().st_size > 0


def test_fit_profile_intervals_are_printed_and_reported(tmp_path, scene_file, capsys):
    truth = dp.load_scene(scene_file)
    clean = np.asarray(dp.render(truth))
    noisy = clean + 0.01 * np.random.default_rng(0).standard_normal(clean.shape)
    target = tmp_path / "target.exr"
    dp.save_image(target, noisy.astype(np.float32))
    report = tmp_path / "r.json"
    rc = main(["fit", str(target), "--scene", str(scene_file), "--free", "materials.red.kd",
               "--sigma", "0.01", "--profile", "materials.red.kd[g]", "--level", "0.9",
               "-o", str(tmp_path / "fit.toml"), "--report", str(report)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "profile-likelihood intervals at 0.9:" in out and "fitted +- 1.64 stderr" in out
    rep = json.loads(report.read_text())
    p = rep["profiles"]["materials.red.kd[g]"]
    value = rep["parameters"]["materials.red.kd"]["value"][1]
    assert p["level"] == 0.9 and p["estimate"] == pytest.approx(value)
    assert p["lower"] < value < p["upper"]
    assert p["threshold"] == pytest.approx(1.6448536269514722**2)  # chi^2_1 at 0.9
    assert [line for line in out.splitlines() if line.startswith("materials.red.kd[g]")]
    # the reported loss and RMS, recomputed from the fitted scene: the sum of squared
    # residuals in sigmas, and sqrt(loss / n) (an audit: 0 and sqrt(loss) had passed)
    fitted = np.asarray(dp.render(dp.load_scene(tmp_path / "fit.toml")), np.float64)
    loss = float(np.sum(((fitted - noisy.astype(np.float32)) / 0.01) ** 2))
    assert rep["final_loss"] == pytest.approx(loss, rel=1e-4)
    assert rep["n_residuals"] == noisy.size
    assert rep["rms_residual"] == pytest.approx(np.sqrt(loss / noisy.size), rel=1e-4)


def test_fit_of_several_targets_writes_every_fitted_scene(tmp_path, scene_file):
    """-o had written the first scene only: a value free in the second alone was lost."""
    blue = '[materials.blue]\nka = 0.1\nkd = [0.1, 0.2, 0.8]\nks = 0.5\nalpha = 32\n\n'
    second = SCENE.replace("[materials.red]", blue + "[materials.red]").replace(
        'material = "red"', 'material = "blue"')
    truths = [dp.load_scene(scene_file), dp.loads_scene(second)]
    paths = []
    for k, (truth, text) in enumerate(zip(truths, (SCENE, second))):
        target = tmp_path / f"t{k}.exr"
        dp.save_image(target, dp.render(truth))
        init = tmp_path / f"init{k}.toml"
        init.write_text(text.replace("kd = [0.1, 0.2, 0.8]", "kd = [0.3, 0.3, 0.3]"))
        paths += ["--target", str(target), "--scene", str(init)]
    out, plot = tmp_path / "fit.toml", tmp_path / "fit.png"
    assert main(["fit", *paths, "--free", "materials.red.ks,materials.blue.kd", "-o", str(out),
                 "--plot", str(plot)]) == 0
    blue = dp.load_scene(tmp_path / "fit.1.toml").materials
    np.testing.assert_allclose(np.asarray(blue.kd[blue.names.index("blue")]), [0.1, 0.2, 0.8],
                               rtol=1e-3)
    assert "blue" not in dp.load_scene(out).materials.names
    assert plot.stat().st_size > 0 and (tmp_path / "fit.1.png").stat().st_size > 0
    # the positional target pairs where it stands (it had always been the first target:
    # here the red image's pair was fitted from the blue scene and the other way round)
    mixed = [*paths[:4], paths[5], paths[6], paths[7]]  # --target t0 --scene i0 t1 --scene i1
    assert mixed[4:] == [str(tmp_path / "t1.exr"), "--scene", str(tmp_path / "init1.toml")]
    assert main(["fit", *mixed, "--free", "materials.red.ks,materials.blue.kd", "-o",
                 str(tmp_path / "mixed.toml")]) == 0
    blue = dp.load_scene(tmp_path / "mixed.1.toml").materials
    np.testing.assert_allclose(np.asarray(blue.kd[blue.names.index("blue")]), [0.1, 0.2, 0.8],
                               rtol=1e-3)


def test_fit_errors(tmp_path, scene_file, capsys):
    target = tmp_path / "t.exr"
    dp.save_image(target, np.zeros((20, 24, 3), np.float32))
    out = tmp_path / "fit.toml"
    assert main(["fit", str(target), "--scene", str(scene_file), "--free",
                 "materials.blue.kd", "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "unknown parameter name 'materials.blue.kd'" in err and "materials.red.kd" in err
    small = tmp_path / "small.exr"
    dp.save_image(small, np.zeros((8, 8, 3), np.float32))
    assert main(["fit", str(small), "--scene", str(scene_file), "--free", "materials.red.kd",
                 "-o", str(out)]) == 2
    assert (f"{small} is 8x8 pixels, but {scene_file} renders 24x20"
            in capsys.readouterr().err)
    assert main(["fit", str(target), "--scene", str(scene_file), "--scene", str(scene_file),
                 "--free", "materials.red.kd", "-o", str(out)]) == 2
    assert "1 target image(s) but 2 --scene" in capsys.readouterr().err
    out.write_text("mine")
    assert main(["fit", str(target), "--scene", str(scene_file), "--free",
                 "materials.red.kd", "-o", str(out)]) == 2
    assert "--force" in capsys.readouterr().err and out.read_text() == "mine"
    # 1 / sigma below float64's smallest normal (2.2e-308): no data left to fit (it had
    # "succeeded" at the initial values); 1 / sigma = 1e300: the loss overflows
    fit = ["fit", str(target), "--scene", str(scene_file), "--free", "materials.red.kd",
           "-o", str(tmp_path / "s.toml")]
    assert main(fit + ["--sigma", "1e308"]) == 2
    assert ("error: sigma = 1e+308 (weights 1 / sigma): every weight (at most 1e-308) is 0 "
            "in float64" in capsys.readouterr().err)
    assert main(fit + ["--sigma", "1e-300"]) == 2
    assert "overflow float64 when squared and summed" in capsys.readouterr().err
    # a sensor record nested too deeply for the JSON parser (was a RecursionError)
    deep = tmp_path / "deep.json"
    deep.write_text('{"photons": ' + "[" * 3000 + "]" * 3000 + "}")
    assert main(fit + ["--sensor", str(deep)]) == 2
    assert f"--sensor {deep}: JSON nested too deeply to read" in capsys.readouterr().err
    # a sensor that is not JSON at all (a scene file): said so, not the parser's words alone
    assert main(fit + ["--sensor", str(scene_file)]) == 2
    assert (f"--sensor {scene_file}: not a JSON noise record (a synthetic dataset's "
            f"NNNNN_noise.json): Expecting value" in capsys.readouterr().err)
    png = tmp_path / "not_a_record.png"  # binary: not even UTF-8
    dp.save_image(png, np.zeros((4, 4, 3), np.float32))
    assert main(fit + ["--sensor", str(png)]) == 2
    assert (f"--sensor {png}: not a JSON noise record (a synthetic dataset's "
            f"NNNNN_noise.json): 'utf-8' codec can't decode" in capsys.readouterr().err)
    # a problem of one target's pixels names its file (save_image refuses NaN: OIIO)
    import OpenImageIO as oiio

    nan = np.zeros((20, 24, 3), np.float32)
    nan[2, 3, 1] = np.nan
    out_nan = oiio.ImageOutput.create(str(tmp_path / "nan.exr"))
    out_nan.open(str(tmp_path / "nan.exr"), oiio.ImageSpec(24, 20, 3, oiio.FLOAT))
    out_nan.write_image(nan)
    out_nan.close()
    for many in ([], ["--target", str(target), "--scene", str(scene_file)]):
        args = ["fit", "--target", str(target), "--scene", str(scene_file)] if many else \
            ["fit", str(tmp_path / "nan.exr"), "--scene", str(scene_file)]
        if many:
            args += ["--target", str(tmp_path / "nan.exr"), "--scene", str(scene_file)]
        assert main(args + ["--free", "materials.red.kd", "-o", str(tmp_path / "n.toml")]) == 2
        assert (f"error: {tmp_path / 'nan.exr'}: target image has 1 pixel with NaN"
                in capsys.readouterr().err)


def test_pgf_plots_only_where_latex_is_installed(tmp_path, scene_file, capsys, monkeypatch):
    """matplotlib lists .pgf, which needs LaTeX: without it a --plot fit.pgf had passed
    the output checks and failed with a traceback after the fit had written -o."""
    import shutil

    from diffphong import cli

    monkeypatch.setattr(shutil, "which", lambda name: None)
    assert ".pgf" not in cli._plot_extensions() and ".png" in cli._plot_extensions()
    target = tmp_path / "t.exr"
    dp.save_image(target, np.zeros((20, 24, 3), np.float32))
    assert main(["fit", str(target), "--scene", str(scene_file), "--free", "materials.red.kd",
                 "-o", str(tmp_path / "fit.toml"), "--plot", str(tmp_path / "p.pgf")]) == 2
    assert "unsupported extension '.pgf'" in capsys.readouterr().err
    assert not (tmp_path / "fit.toml").exists()
    monkeypatch.setattr(shutil, "which", lambda name: f"/usr/bin/{name}")
    assert ".pgf" in cli._plot_extensions()


def test_fit_checks_its_inputs_and_outputs_before_any_work(tmp_path, scene_file, capsys):
    target = tmp_path / "t.exr"
    dp.save_image(target, np.zeros((20, 24, 3), np.float32))
    (tmp_path / "taken.toml").mkdir()
    (tmp_path / "sensor.json").mkdir()
    fit = ["fit", str(target), "--scene", str(scene_file), "--free", "materials.red.kd"]
    o = str(tmp_path / "fit.toml")
    cases = [
        (["-o", str(tmp_path / "fit.png")],
         f"-o {tmp_path / 'fit.png'}: unsupported extension '.png' (supported: .toml)"),
        (["-o", o, "--report", str(tmp_path / "r.txt")],
         "--report " + str(tmp_path / "r.txt") + ": unsupported extension '.txt' "
         "(supported: .json)"),
        (["-o", o, "--plot", str(tmp_path / "p.xyz")], "unsupported extension '.xyz'"),
        (["-o", str(tmp_path / "nodir" / "fit.toml")],
         f"{tmp_path / 'nodir' / 'fit.toml'}: directory {tmp_path / 'nodir'} does not exist"),
        (["-o", str(tmp_path / "taken.toml"), "--force"],
         f"{tmp_path / 'taken.toml'}: is a directory"),
        (["-o", str(tmp_path / "taken.toml")], f"{tmp_path / 'taken.toml'}: is a directory"),
        (["-o", o, "--report", str(tmp_path / "nodir" / "r.json")], "does not exist"),
        (["-o", o, "--sensor", str(tmp_path / "sensor.json")],
         f"--sensor {tmp_path / 'sensor.json'}: is a directory"),
        (["-o", o, "--profile", "materials.red.ks"],
         "cannot profile 'materials.red.ks': not a free component of the fit"),
        (["-o", o, "--profile", "all", "--noise", "poisson"], "noise = 'poisson' reweights"),
        (["-o", o, "--profile", " , "], "--profile ' , ': give component or parameter names"),
        (["-o", o, "--sigma", "0.01", "--noise", "poisson"],
         "--sigma 0.01 is a Gaussian noise level: it does not go with --noise poisson"),
    ]
    for extra, message in cases:
        assert main(fit + extra) == 2, extra
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, (extra, err)
    # nothing to profile: a direction free as a whole has flat component profiles
    lit = tmp_path / "distant.toml"
    lit.write_text(SCENE.replace('type = "point"\nposition = [3, 4, 3]',
                                 'type = "directional"\ndirection = [-1, -1, -0.5]'))
    direction = ["fit", str(target), "--scene", str(lit), "--free", "lights.0.direction"]
    assert main(direction + ["-o", o, "--profile", "all"]) == 2
    assert capsys.readouterr().err.startswith(
        "diffphong fit: error: --profile all: every free value is a direction or plane "
        "equation free as a whole")
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "distant.toml", "scene.toml", "sensor.json", "t.exr", "taken.toml"]  # nothing written
    for flag, value, message in (("--seed", "-1", "--seed '-1': must be in [0, 2**32)"),
                                 ("--sigma", "inf", "--sigma 'inf': must be finite and > 0"),
                                 ("--max-steps", "10000000000",
                                  "--max-steps '10000000000': must be at most 100000000"),
                                 ("--starts", "1000000000",
                                  "--starts '1000000000': must be at most 100000"),
                                 ("--level", "1", "--level '1': must be a number in (0, 1)")):
        with pytest.raises(SystemExit) as e:
            main(fit + ["-o", o, flag, value])
        assert e.value.code == 2 and message in capsys.readouterr().err


def test_out_of_memory_is_a_one_line_error(tmp_path, scene_file, capsys, monkeypatch):
    from jax.errors import JaxRuntimeError

    import diffphong._render

    def exhausted(scene):
        raise JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 120000000000 "
                              "bytes.\n(more lines)")

    monkeypatch.setattr(diffphong._render, "render", exhausted)
    assert main(["render", str(scene_file), "-o", str(tmp_path / "x.exr")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("diffphong render: error: out of memory (RESOURCE_EXHAUSTED: Out of "
                   "memory allocating 120000000000 bytes.); try a smaller image, fewer "
                   "samples or fewer objects")


def test_render_size_limits(tmp_path, capsys):
    big = tmp_path / "big.toml"
    big.write_text(SCENE.replace("width = 24", "width = 99999999999999999999"))
    assert main(["render", str(big), "-o", str(tmp_path / "x.png")]) == 2
    assert ("[camera] width = 99999999999999999999: must be at most 16777216"
            in capsys.readouterr().err)
    with pytest.raises(ValueError, match=r"render.samples = 16777217: must be at most 16777216"):
        dp.RenderOptions(samples=2**24 + 1)


def test_demo_runs_in_float32_subprocess(tmp_path):
    """The main job, end to end, with the library's float32 default (no test conftest)."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    proc = subprocess.run(
        [sys.executable, "-m", "diffphong.cli", "demo", "--size", "32", "--out",
         str(tmp_path / "demo")],
        capture_output=True, text=True, env=env, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    assert "materials.red.alpha" in proc.stdout and "+-" in proc.stdout
    for name in ("target.exr", "fit.exr", "residual.exr", "fit.png", "fit.toml",
                 "report.json"):
        assert (tmp_path / "demo" / name).exists()
    assert dp.load_image(tmp_path / "demo" / "fit.exr").dtype == np.float32
    # A second run refuses to overwrite the outputs.
    again = subprocess.run(
        [sys.executable, "-m", "diffphong.cli", "demo", "--size", "32", "--out",
         str(tmp_path / "demo")],
        capture_output=True, text=True, env=env, timeout=600,
    )
    assert again.returncode == 2 and "--force" in again.stderr


def test_demo_too_large_for_memory_is_a_one_line_error(tmp_path):
    """A 300000^2 demo (1 TB of pixels) is the out-of-memory error of ``render``: its
    failed image had aborted the process (a CHECK failure in XLA, exit 134) when read
    into numpy before it was waited for (a review)."""
    proc = subprocess.run(
        [sys.executable, "-m", "diffphong.cli", "demo", "--size", "300000", "--out",
         str(tmp_path / "demo")], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert proc.stderr.strip().startswith("diffphong demo: error: out of memory")
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "demo").exists()  # (the directory it made had stayed, empty)


def test_demo_out_empty_is_refused_and_a_directory_it_made_is_not_left(
        tmp_path, monkeypatch, capsys):
    """``--out ''`` had written the demo's outputs into the current directory; a demo
    that fails leaves no directory it made (one a user had is kept)."""
    import diffphong._demo as demo

    monkeypatch.chdir(tmp_path)
    assert main(["demo", "--out", ""]) == 2
    err = capsys.readouterr().err
    assert err == "diffphong demo: error: --out '': an empty path; give a directory\n"

    def fails(*args):
        raise OSError("disk full")

    monkeypatch.setattr(demo, "_fit_and_write", fails)
    assert main(["demo", "--out", "new"]) == 2
    assert "disk full" in capsys.readouterr().err
    assert main(["demo", "--out", os.path.join("a", "b", "c")]) == 2  # (its parents too)
    (tmp_path / "mine").mkdir()
    assert main(["demo", "--out", "mine"]) == 2
    assert sorted(os.listdir(tmp_path)) == ["mine"]


def test_demo_does_not_count_unknown_parameters_as_recovered(tmp_path, capsys):
    """One pixel cannot determine 13 parameters: their standard errors are infinite, and the
    summary had said "13/13 parameters within 2 std. errors"."""
    assert main(["demo", "--size", "1", "--out", str(tmp_path / "d")]) == 0
    out = capsys.readouterr().out
    found = re.search(r"\((\d+)/13 parameters within 2 std. errors; (\d+) not identifiable "
                      r"from this image \(std. error infinite or 0\)\)", out)
    assert found, out
    within, unknown = int(found[1]), int(found[2])
    assert unknown >= 1 and within + unknown <= 13


def test_fit_warns_when_the_target_was_rendered_with_other_switches(tmp_path, scene_file,
                                                                     capsys):
    target = tmp_path / "t.exr"
    assert main(["render", str(scene_file), "-o", str(target), "--model", "blinn-phong",
                 "--samples", "2"]) == 0
    capsys.readouterr()
    # The warning comes before the fit (here stopped at once by an unknown name).
    assert main(["fit", str(target), "--scene", str(scene_file), "--free",
                 "materials.blue.kd", "-o", str(tmp_path / "fit.toml")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    warning = [x for x in lines if x.startswith("warning:")]
    assert len(warning) == 1
    assert ("model=blinn-phong, samples=2 (its header)" in warning[0]
            and f"{scene_file} with model=phong, samples=1;" in warning[0])
    assert "shadows" not in warning[0]  # only the switches that differ are named
    # The scene file set to the target's switches: nothing to warn about.
    same = tmp_path / "same.toml"
    same.write_text(SCENE + '\n[render]\nmodel = "blinn-phong"\nsamples = 2\n')
    assert _settings_mismatch(target, dp.load_image(target), dp.load_scene(same),
                              same) is None
    # A target without a header scene (written by save_image) is not compared.
    plain = tmp_path / "plain.exr"
    dp.save_image(plain, dp.load_image(target))
    assert _settings_mismatch(plain, dp.load_image(plain), dp.load_scene(scene_file),
                              scene_file) is None


def test_fit_clamp_warning_follows_the_targets_values(tmp_path, scene_file, capsys):
    """An audit: a PNG of a ``clamp = false`` render is clipped at 1 by its format. The
    warning had told a saturation-aware fit, which was right, to set clamp = false, and a
    fit that did so (unclamped, not saturation-aware) ended at kd 1 instead of 0.6 without
    a word."""
    hdr = tmp_path / "hdr.toml"
    bright = SCENE.replace("diffuse = 20", "diffuse = 60").replace("specular = 20",
                                                                    "specular = 60")
    hdr.write_text(bright + "\n[render]\nclamp = false\n")
    png, exr = tmp_path / "t.png", tmp_path / "t.exr"
    for out in (png, exr):
        assert main(["render", str(hdr), "-o", str(out)]) == 0
    import OpenImageIO as oiio

    codes = oiio.ImageBuf(str(png)).get_pixels(oiio.UINT8)[..., :3]
    n_255 = int(np.sum(codes == 255))
    assert n_255 > 0  # the scene's highlight is brighter than 1
    scene_file.write_text(bright)
    clamped, unclamped = dp.load_scene(scene_file), dp.load_scene(hdr)
    image = dp.load_image(png)

    def note(target, scene, path, aware=False):
        return _settings_mismatch(target, dp.load_image(target), scene, path, aware)

    # The PNG is a clamped image: a clamped or a saturation-aware fit is the same model.
    assert note(png, clamped, scene_file) is None
    assert note(png, clamped, scene_file, True) is None
    assert note(png, unclamped, hdr, True) is None
    # An unclamped fit compares the clipped values unclipped: warned, with their count.
    said = note(png, unclamped, hdr)
    assert said == (f"{png} holds {n_255} value(s) clipped at 1 by its .png format, but the "
                    f"fit renders {hdr} with clamp=False and compares them unclipped (set "
                    f"clamp = true, or use --saturation-aware); set [render] in {hdr} to "
                    f"fit the same model")
    # The same PNG values without a header: the same warning.
    plain = tmp_path / "plain.png"
    dp.save_image(plain, image)
    assert f"{plain} holds {n_255} value(s) clipped at 1" in note(plain, unclamped, hdr)
    # An EXR keeps values above 1: its header's clamp is compared, unless saturation-aware.
    assert "clamp=False (its header)" in note(exr, clamped, scene_file)
    assert note(exr, clamped, scene_file, True) is None
    assert note(exr, unclamped, hdr) is None
    # Through the command line: no warning for the saturation-aware fit of the PNG.
    assert main(["fit", str(png), "--scene", str(scene_file), "--free", "materials.blue.kd",
                 "--saturation-aware", "-o", str(tmp_path / "fit.toml")]) == 2
    assert "warning:" not in capsys.readouterr().err


def test_fit_clamp_warning_reads_the_pixel_format_and_the_mask(tmp_path, capsys):
    """The clipped-at-1 warning had judged a file by its extension (a float TIFF, which
    keeps values above 1, was warned about as clipped) and counted the pixels that the
    fit's mask leaves out."""
    import OpenImageIO as oiio

    hdr = tmp_path / "hdr.toml"
    hdr.write_text(SCENE + "\n[render]\nclamp = false\n")
    unclamped = dp.load_scene(hdr)
    h, w = unclamped.camera.height, unclamped.camera.width
    image = np.full((h, w, 3), 0.25, np.float32)
    image[:2, :3] = 1.0  # 6 pixels, 18 values at exactly 1
    # Float TIFF, written by OpenImageIO itself (save_image writes integer TIFFs only).
    tif = tmp_path / "float.tif"
    out = oiio.ImageOutput.create(str(tif))
    assert out.open(str(tif), oiio.ImageSpec(w, h, 3, oiio.FLOAT))
    assert out.write_image(image)
    out.close()
    assert dp.load_image(tif).dtype == np.float32
    assert _settings_mismatch(tif, dp.load_image(tif), unclamped, hdr) is None
    # The same values in a 16-bit TIFF are integers: 18 clipped values.
    int_tif = tmp_path / "int.tif"
    dp.save_image(int_tif, image, bits=16)
    loaded = dp.load_image(int_tif)
    assert "holds 18 value(s) clipped at 1" in _settings_mismatch(int_tif, loaded, unclamped,
                                                                     hdr)
    # A mask leaving out two of the six pixels: 12 are compared; leaving out all: none.
    mask = np.ones((h, w), bool)
    mask[0, :2] = False
    assert "holds 12 value(s) clipped at 1" in _settings_mismatch(
        int_tif, loaded, unclamped, hdr, mask=mask)
    mask[:2, :3] = False
    mask_file = tmp_path / "mask.png"
    dp.save_image(mask_file, np.repeat(mask[..., None], 3, axis=-1).astype(np.float32))
    assert _settings_mismatch(int_tif, loaded, unclamped, hdr, mask=mask_file) is None
    # Through the command line (stopped before the fit by an unknown name): --mask counts.
    for extra, warned in (([], True), (["--mask", str(mask_file)], False)):
        assert main(["fit", str(int_tif), "--scene", str(hdr), "--free", "materials.nope.kd",
                     "-o", str(tmp_path / "fit.toml"), *extra]) == 2
        assert ("holds 18 value(s) clipped" in capsys.readouterr().err) == warned


def test_fit_outputs_never_replace_its_inputs(tmp_path, scene_file, capsys):
    """``--force`` replaces earlier outputs, not the fit's inputs: ``-o`` the init scene
    and ``--plot`` the target had both been overwritten (a review)."""
    target = tmp_path / "t.png"
    assert main(["render", str(scene_file), "-o", str(target)]) == 0
    mask = tmp_path / "m.png"
    dp.save_image(mask, np.ones((20, 24, 3), np.float32))
    before = {p: p.read_bytes() for p in (target, scene_file, mask)}
    capsys.readouterr()
    base = ["fit", str(target), "--scene", str(scene_file), "--free", "materials.red.kd",
            "--force"]
    cases = [(["-o", str(scene_file)], f"-o {scene_file} is the input --scene {scene_file}"),
             (["-o", str(tmp_path / "f.toml"), "--plot", str(target)],
              f"--plot {target} is the input target {target}"),
             (["-o", str(tmp_path / "f.toml"), "--mask", str(mask), "--plot",
               str(tmp_path / "." / "m.png")], "is the input --mask"),
             ]
    for extra, message in cases:
        assert main(base + extra) == 2
        assert message in capsys.readouterr().err
    # through a hard link too
    linked = tmp_path / "linked.toml"
    os.link(scene_file, linked)
    assert main(base + ["-o", str(linked)]) == 2
    assert "is the input --scene" in capsys.readouterr().err
    assert all(p.read_bytes() == b for p, b in before.items())


def test_render_of_a_scene_whose_name_is_not_utf8(tmp_path, scene_file):
    """A scene file name with a byte that is not UTF-8 (0xff: '\\udcff' in Python) went into
    the header's source text and failed after the render with a bare RuntimeError (a
    review); the header holds it with U+FFFD instead."""
    odd = tmp_path / "sc\udcff.toml"
    odd.write_bytes(scene_file.read_bytes())
    out = tmp_path / "out.png"
    assert main(["render", str(odd), "-o", str(out)]) == 0
    assert dp.load_metadata(out)["source"].endswith("sc\ufffd.toml")


def test_fit_takes_every_repeated_free(tmp_path, scene_file, capsys):
    """``--free A --free B`` fits A and B: it had kept only B, without a word."""
    target = tmp_path / "t.exr"
    assert main(["render", str(scene_file), "-o", str(target)]) == 0
    capsys.readouterr()
    assert main(["fit", str(target), "--scene", str(scene_file), "--free", "materials.nope.kd",
                 "--free", "lights.0.position", "-o", str(tmp_path / "fit.toml")]) == 2
    err = capsys.readouterr().err
    assert "materials.nope.kd" in err and "unknown" in err.lower(), err


def test_output_names_too_long_or_under_a_file(tmp_path, scene_file, capsys):
    """A name that fits the file system but not with its temporary file's 18 more bytes
    had failed after the whole fit, naming the temporary file; a parent that is a file had
    been "directory ... does not exist"."""
    target = tmp_path / "t.exr"
    dp.save_image(target, np.zeros((20, 24, 3), np.float32))
    long_toml = tmp_path / ("a" * 246 + ".toml")  # 251 bytes: 251 + 18 > 255
    long_png = tmp_path / ("b" * 246 + ".png")
    afile = tmp_path / "afile"
    afile.write_text("mine")
    cases = [
        (["fit", str(target), "--scene", str(scene_file), "--free", "materials.red.kd",
          "-o", str(long_toml)],
         f"{long_toml}: file name too long (251 bytes; at most 237 here, since a temporary "
         f"file named after it is written first)"),
        (["render", str(scene_file), "-o", str(long_png)], f"{long_png}: file name too long"),
        (["render", str(scene_file), "-o", str(afile / "x.png")],
         f"{afile / 'x.png'}: {afile} is a file, not a directory"),
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
    assert not long_toml.exists() and not long_png.exists() and afile.read_text() == "mine"
    short = tmp_path / ("c" * 233 + ".png")  # 237 bytes: written
    assert main(["render", str(scene_file), "-o", str(short)]) == 0 and short.exists()


def test_output_directories_that_are_files_and_render_overflow(tmp_path, capsys):
    """--out naming a file is a one-line error (it was "[Errno 17] File exists"); bench's
    --seed is checked like fit's (it was a numpy traceback after the run began); a render
    whose values overflow is refused, naming the scene (clamp = false, ka = 1, emission
    and global ambient of 1e308 each: their sum, 2e308, is inf even in float64)."""
    afile = tmp_path / "afile"
    afile.write_text("mine")
    for command in (["demo", "--out", str(afile)],
                    ["bench", "--tiny", "--out", str(afile / "sub")]):
        assert main(command) == 2, command
        err = capsys.readouterr().err
        assert f"--out {afile}" in err and f"{afile} is a file, not a directory" in err, err
    assert afile.read_text() == "mine"
    with pytest.raises(SystemExit) as e:
        main(["bench", "--tiny", "--out", str(tmp_path / "b"), "--seed", "-1"])
    assert e.value.code == 2 and "--seed '-1': must be in [0, 2**32)" in capsys.readouterr().err
    hot = tmp_path / "hot.toml"
    hot.write_text(SCENE.replace("alpha = 32", "alpha = 32\nke = 1e308")
                   .replace("ka = 0.1", "ka = 1")
                   + "\n[render]\nclamp = false\nglobal_ambient = 1e308\n")
    assert main(["render", str(hot), "-o", str(tmp_path / "hot.exr")]) == 2
    err = capsys.readouterr().err
    assert f"{hot}: the render has" in err and "overflow float64; nothing written" in err
    assert "non-finite pixel(s) (NaN or inf)" in err
    assert not (tmp_path / "hot.exr").exists()


# ------------------------------------------------ fit flags, render formats, --x64, synth flags
#: The scene of the flag tests: 16 x 16, lit brightly enough that the highlight clips at 1.
BRIGHT = (SCENE.replace("width = 24", "width = 16").replace("height = 20", "height = 16")
          .replace("diffuse = 20", "diffuse = 40").replace("specular = 20", "specular = 40"))


@pytest.fixture(scope="module")
def fit_inputs(tmp_path_factory):
    """The inputs of the fit-flag tests, written once: a noisy target of BRIGHT (clipped to
    [0, 1], so values at 1 for --saturation-aware and none below 0 for --noise poisson),
    the same target with NaN pixels, a mask PNG and an initial scene with kd off."""
    import OpenImageIO as oiio

    d = tmp_path_factory.mktemp("fit_flags")
    truth = dp.loads_scene(BRIGHT)
    clean = np.asarray(dp.render(truth), np.float64)
    noisy = np.clip(clean + 0.02 * np.random.default_rng(3).standard_normal(clean.shape), 0, 1)
    target = d / "target.exr"
    dp.save_image(target, noisy.astype(np.float32))
    nan = noisy.astype(np.float32)
    nan[0, :5] = np.nan  # 5 pixels, one value each
    nan[9, 2, 1] = np.inf  # a 6th pixel (save_image refuses NaN: written by OIIO)
    out = oiio.ImageOutput.create(str(d / "nan.exr"))
    out.open(str(d / "nan.exr"), oiio.ImageSpec(16, 16, 3, oiio.FLOAT))
    out.write_image(nan)
    out.close()
    mask = np.ones((16, 16), bool)
    mask[:, :6] = False
    mask[12:, 10:] = False
    dp.save_image(d / "mask.png", np.repeat(mask[..., None], 3, axis=-1).astype(np.float32))
    init = d / "init.toml"
    init.write_text(BRIGHT.replace("kd = [0.7, 0.2, 0.2]", "kd = [0.5, 0.3, 0.1]"))
    return dict(dir=d, target=target, nan=d / "nan.exr", mask=d / "mask.png",
                n_mask=int(mask.sum()), n_nan=6, init=init, y=dp.load_image(target))


def _cli_fit(inputs, name, flags, target=None):
    """``diffphong fit`` of kd with ``flags``: its exit status, JSON report (without the
    time) and fitted scene."""
    out, report = inputs["dir"] / f"{name}.toml", inputs["dir"] / f"{name}.json"
    rc = main(["fit", str(target or inputs["target"]), "--scene", str(inputs["init"]),
               "--free", "materials.red.kd", "-o", str(out), "--report", str(report),
               "--force", *flags])
    assert rc in (0, 1), f"diffphong fit {' '.join(flags)}: exit status {rc}"
    rep = json.loads(report.read_text())
    rep.pop("time_s")
    return rc, rep, dp.load_scene(out)


def _library_fit(inputs, target=None, **options):
    """The report of the library's fit with ``options``, as the CLI writes it."""
    import fitting

    y = dp.load_image(target or inputs["target"])
    result = fitting.fit(y, dp.load_scene(inputs["init"]), "materials.red.kd", **options)
    rep = json.loads(result.to_json())
    rep.pop("time_s")
    return rep


def _srgb(x):
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


@pytest.fixture(scope="module")
def default_report(fit_inputs):
    """The report of the fit without any of the flags under test (the library's
    defaults), which each flag's report must differ from."""
    rc, rep, _ = _cli_fit(fit_inputs, "default", [])
    assert rc == 0 and rep == _library_fit(fit_inputs)
    assert rep["solver"] == "lm" and rep["starts"] is None and rep["n_residuals"] == 768
    return rep


def _check_solver(rep, inputs, fitted):
    assert rep["solver"] == "gn"


def _check_starts(rep, inputs, fitted):
    # three starts, the random ones drawn from --seed 7, not the default seed 0
    assert len(rep["starts"]["losses"]) == 3
    assert rep["starts"] != _library_fit(inputs, starts=3, seed=0)["starts"]


def _check_mask(rep, inputs, fitted):
    assert rep["n_residuals"] == 3 * inputs["n_mask"]  # the white pixels' values


def _check_space(rep, inputs, fitted):
    # the loss of the sRGB-encoded values (no sigma: unweighted), from the fitted scene
    pred = np.asarray(dp.render(fitted), np.float64)
    loss = np.sum((_srgb(pred) - _srgb(np.asarray(inputs["y"], np.float64))) ** 2)
    assert rep["final_loss"] == pytest.approx(loss, rel=1e-6)


def _check_nan(rep, inputs, fitted):
    assert rep["n_residuals"] == 3 * (256 - inputs["n_nan"])  # the non-finite pixels left out


def _check_max_steps(rep, inputs, fitted):
    assert rep["iterations"] <= 1 and rep["status"] == "nonlinear_max_steps_reached"
    assert not rep["success"]


def _check_poisson(rep, inputs, fitted):
    # residuals over sqrt(prediction): the loss, from the fitted scene (the weights are
    # refitted from the model's predictions, so they are close to, not at, the final ones)
    pred = np.asarray(dp.render(fitted), np.float64)
    y = np.asarray(inputs["y"], np.float64)
    loss = np.sum((pred - y) ** 2 / np.maximum(pred, 1e-3))
    assert rep["final_loss"] == pytest.approx(loss, rel=1e-2)


def _check_saturation(rep, inputs, fitted):
    # the values at 1 that the (unclamped) fitted render predicts at or above 1 are no
    # residuals: their residual min(pred - 1, 0) is 0
    pred = np.asarray(dp.render(fitted.replace_options(clamp=False)), np.float64)
    y = np.asarray(inputs["y"])
    censored = int(np.sum((y >= 1 - 1e-6) & (pred >= 1)))
    assert censored > 0 and rep["n_residuals"] == 768 - censored


FIT_FLAGS = {
    "solver": (["--solver", "gn"], dict(solver="gn"), _check_solver),
    "starts_seed": (["--starts", "3", "--seed", "7"], dict(starts=3, seed=7), _check_starts),
    "mask": (["--mask", "{mask}"], dict(mask="{mask}"), _check_mask),
    "space": (["--space", "srgb"], dict(space="srgb"), _check_space),
    "nan": (["--nan", "mask"], dict(nan_policy="mask"), _check_nan),
    "max_steps": (["--max-steps", "1"], dict(max_steps=1), _check_max_steps),
    "poisson": (["--noise", "poisson"], dict(noise="poisson"), _check_poisson),
    "saturation": (["--saturation-aware"], dict(saturation_aware=True), _check_saturation),
}


@pytest.mark.parametrize("case", list(FIT_FLAGS))
def test_fit_flags_reach_the_fit(fit_inputs, default_report, case):
    """Each fit flag reaches ``fitting.fit`` as its option: the report of ``diffphong fit``
    with the flag is the library's fit given the option (every entry: values, errors,
    iterations, residual count, solver, status, starts ...), differs from the default fit's
    and shows the flag's effect, derived independently where it can be (an audit: the
    options dict reduced to sigma and noise had passed every test)."""
    flags, options, check = FIT_FLAGS[case]
    flags = [f.format(mask=fit_inputs["mask"]) for f in flags]
    options = {k: v.format(mask=fit_inputs["mask"]) if isinstance(v, str) else v
               for k, v in options.items()}
    target = fit_inputs["nan"] if case == "nan" else None
    rc, rep, fitted = _cli_fit(fit_inputs, case, flags, target)
    assert rep == _library_fit(fit_inputs, target, **options)
    assert rc == (0 if rep["success"] else 1)
    assert rep != default_report
    check(rep, fit_inputs, fitted)


def test_render_bits_and_half_set_the_stored_pixel_type(tmp_path, scene_file):
    """``render --bits 16`` writes a 16-bit PNG and ``--half`` a half-float EXR, read back
    with OpenImageIO in their stored types (load_image decodes every file to float32, so a
    dropped flag had passed every test); the defaults are 8 bits and float32. The pixels
    are those of the library's save_image with the same option."""
    import OpenImageIO as oiio

    def stored(path):
        inp = oiio.ImageInput.open(str(path))
        assert inp is not None, oiio.geterror()
        pixels = inp.read_image(oiio.UNKNOWN)  # (the file's own pixel type)
        inp.close()
        return pixels

    image = dp.render(dp.load_scene(scene_file))
    for name, flags, option, dtype in (("a.png", [], {}, np.uint8),
                                       ("b.png", ["--bits", "16"], dict(bits=16), np.uint16),
                                       ("c.exr", [], {}, np.float32),
                                       ("d.exr", ["--half"], dict(half=True), np.float16)):
        out = tmp_path / name
        assert main(["render", str(scene_file), "-o", str(out), *flags]) == 0
        pixels = stored(out)
        assert pixels.dtype == dtype and pixels.shape == (20, 24, 3), (name, pixels.dtype)
        dp.save_image(tmp_path / f"lib_{name}", image, **option)
        np.testing.assert_array_equal(pixels, stored(tmp_path / f"lib_{name}"))


def test_render_half_beyond_its_range_names_the_flag(tmp_path, capsys):
    """An unclamped render above 65504 (the largest half float) with --half: the error had
    said "save as float32 (half=False)", the library's keyword, and wrote nothing."""
    bright = tmp_path / "bright.toml"
    bright.write_text(SCENE.replace("ka = 0.1", "ka = 0.1\nke = 1e5") + "[render]\nclamp = false\n")
    out = tmp_path / "b.exr"
    assert main(["render", str(bright), "-o", str(out), "--half"]) == 2
    err = capsys.readouterr().err.strip()
    n = int(np.sum(np.asarray(dp.render(dp.load_scene(bright))) > 65504))  # the sphere's
    assert n > 0 and err == (f"diffphong render: error: -o {out}: {n} value(s) exceed the "
                             f"half-float range (|x| > 65504.0); drop --half to save "
                             f"float32; nothing written")
    assert not out.exists()


def test_x64_flag_computes_in_float64(tmp_path):
    """``diffphong --x64 fit`` computes in float64, and without the flag in float32 (the
    library's default; a subprocess has no test conftest): float32 gives a final loss that
    is a float32 number and fitted values written in their shortest float32 forms (as the
    scene file is); float64 neither (its values are no float32 numbers). The two runs go
    side by side (each compiles its fit)."""
    small = SCENE.replace("width = 24", "width = 8").replace("height = 20", "height = 8")
    clean = np.asarray(dp.render(dp.loads_scene(small)), np.float64)
    noisy = clean + 0.01 * np.random.default_rng(0).standard_normal(clean.shape)
    dp.save_image(tmp_path / "t.exr", noisy.astype(np.float32))
    (tmp_path / "init.toml").write_text(small.replace("kd = [0.7, 0.2, 0.2]",
                                                      "kd = [0.5, 0.3, 0.1]"))
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    runs = {}
    for x64 in (False, True):
        # (--x64 after the command: it had been "unrecognized arguments: --x64" there)
        argv = [sys.executable, "-m", "diffphong.cli", "fit",
                str(tmp_path / "t.exr"), "--scene", str(tmp_path / "init.toml"), "--free",
                "materials.red.kd", "-o", str(tmp_path / f"fit{x64}.toml"), "--report",
                str(tmp_path / f"r{x64}.json"), *(["--x64"] if x64 else [])]
        runs[x64] = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env=env)
    for x64, proc in runs.items():
        _, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err
        rep = json.loads((tmp_path / f"r{x64}.json").read_text())
        loss, values = rep["final_loss"], rep["parameters"]["materials.red.kd"]["value"]
        assert len(values) == 3 and loss > 0
        is_f32 = [float(np.float32(loss)) == loss] + [
            float(np.format_float_scientific(np.float32(v))) == v for v in values]
        assert is_f32 == [not x64] * 4, (x64, loss, values)
        if x64:
            assert all(float(np.float32(v)) != v for v in values)


def test_x64_goes_before_or_after_the_command():
    from diffphong.cli import build_parser

    parser = build_parser()
    for command in (["render", "s.toml", "-o", "x.png"], ["fit", "t.exr", "--scene", "s.toml",
                    "--free", "materials.red.kd", "-o", "f.toml"], ["synth", "--out", "d"],
                    ["demo"], ["bench", "--tiny"]):
        assert parser.parse_args(command).x64 is False
        assert parser.parse_args(["--x64", *command]).x64 is True
        assert parser.parse_args([*command, "--x64"]).x64 is True


def test_synth_parses_chunk_and_quiet(tmp_path, monkeypatch):
    """``diffphong synth --chunk N --quiet`` reaches the dataset writer as chunk N without a
    progress bar (test_synth's test_cli_run sets both after parsing, so their parsing had
    gone untested); the defaults are 64 and a progress bar."""
    import data_synth._cli
    from diffphong.cli import build_parser

    parser = build_parser()
    args = parser.parse_args(["synth", "--out", "d", "--chunk", "5", "--quiet"])
    assert (args.chunk, args.quiet) == (5, True)
    args = parser.parse_args(["synth", "--out", "d"])
    assert (args.chunk, args.quiet) == (64, False)
    calls = []

    class Written:
        def summary(self):
            return "written"

    def generate(out, config, **kwargs):
        calls.append(kwargs)
        return Written()

    monkeypatch.setattr(data_synth._cli, "generate_dataset", generate)
    for extra, want in ((["--chunk", "5", "--quiet"], (5, False)), ([], (64, True))):
        assert main(["synth", "--n", "3", "--out", str(tmp_path / "d"), *extra]) == 0
        assert (calls[-1]["chunk"], calls[-1]["progress"]) == want


# ------------------------------------------------------------ a review: outputs checked first
def _unwritable(monkeypatch, directory):
    """``os.access`` says no writes in ``directory`` (as for a read-only mount: the tests
    may run as root, whom permission bits do not stop)."""
    real = os.access
    directory = os.path.realpath(directory)

    def access(path, mode, *args, **kwargs):
        if mode & os.W_OK and os.path.realpath(path) == directory:
            return False
        return real(path, mode, *args, **kwargs)

    monkeypatch.setattr(os, "access", access)


def test_outputs_in_an_unwritable_directory_are_refused_before_any_work(
        tmp_path, scene_file, capsys, monkeypatch):
    """An output directory that cannot be written had been found out only after the work
    (the render, the fit, the demo's fit), as an OSError naming the temporary file
    ("[Errno 30] Read-only file system: 'ro/.f.toml.1486a862e633.tmp'"), a fit's -o
    written before its --report failed."""
    target = tmp_path / "t.exr"
    dp.save_image(target, np.zeros((20, 24, 3), np.float32))
    ro = tmp_path / "ro"
    ro.mkdir()
    _unwritable(monkeypatch, ro)
    fit = ["fit", str(target), "--scene", str(scene_file), "--free", "materials.red.kd"]
    cases = [
        (["render", str(scene_file), "-o", str(ro / "x.exr")], f"-o {ro / 'x.exr'}: its "),
        ([*fit, "-o", str(ro / "f.toml")], f"-o {ro / 'f.toml'}: its "),
        ([*fit, "-o", str(tmp_path / "f.toml"), "--report", str(ro / "r.json")],
         f"--report {ro / 'r.json'}: its "),
        ([*fit, "-o", str(tmp_path / "f.toml"), "--plot", str(ro / "p.png")],
         f"--plot {ro / 'p.png'}: its "),
        (["demo", "--size", "8", "--out", str(ro)], f"--out {ro}: "),
        (["demo", "--size", "8", "--out", str(ro / "sub")], f"--out {ro / 'sub'}: its "),
        # (a grandparent had been called "its directory")
        (["demo", "--size", "8", "--out", str(ro / "a" / "b")],
         f"--out {ro / 'a' / 'b'}: {ro}, the nearest directory that exists, "),
        # (synth had failed as "[Errno 30] Read-only file system: 'ro/d/progress'")
        (["synth", "--n", "1", "--out", str(ro / "d"), "--quiet"], f"--out {ro / 'd'}: its "),
    ]
    for argv, head in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, err
        assert head in err[0] and "is not writable (no permission, or a read-only file " \
            "system)" in err[0], err
    assert sorted(os.listdir(tmp_path)) == ["ro", "scene.toml", "t.exr"]
    assert os.listdir(ro) == []
    with pytest.raises(dp.ImageIOError, match="is not writable"):
        dp.save_image(ro / "x.png", np.zeros((2, 2, 3), np.float32))


def test_a_mask_that_masks_everything_is_named(tmp_path, scene_file, capsys):
    """"every pixel is masked out" had not said which file did it."""
    target, mask = tmp_path / "t.exr", tmp_path / "m.png"
    dp.save_image(target, np.zeros((20, 24, 3), np.float32))
    dp.save_image(mask, np.zeros((20, 24, 3), np.float32))
    assert main(["fit", str(target), "--scene", str(scene_file), "--free",
                 "materials.red.kd", "--mask", str(mask), "-o", str(tmp_path / "f.toml")]) == 2
    assert capsys.readouterr().err.strip() == (
        f"diffphong fit: error: every pixel is masked out: nothing to fit (--mask {mask})")


def test_refusals_to_overwrite_name_the_flag_not_the_api_keyword(tmp_path, scene_file, capsys):
    """"pass --force (overwrite=True)" / "(force=True)": the Python keyword means nothing
    on the command line (a fresh-user review)."""
    out = tmp_path / "a.png"
    out.write_bytes(b"mine")
    assert main(["render", str(scene_file), "-o", str(out)]) == 2
    assert capsys.readouterr().err.strip() == (f"diffphong render: error: -o {out} already "
                                               f"exists; pass --force to replace it")
    data = tmp_path / "d"
    args = ["synth", "--n", "1", "--out", str(data), "--quiet"]
    assert main(args) == 0
    capsys.readouterr()
    assert main(args) == 2
    assert capsys.readouterr().err.strip() == (f"diffphong synth: error: {data}: already "
                                               f"holds a complete dataset; pass --force to "
                                               f"overwrite it, or choose another directory")
    assert out.read_bytes() == b"mine"


def test_a_commands_unknown_flag_gets_the_commands_usage(scene_file, capsys):
    """``fit ... --bogus`` had printed the top level's usage (``diffphong [-h] [--x64]
    ... COMMAND``), which does not show fit's flags (a fresh-user review)."""
    with pytest.raises(SystemExit) as info:
        main(["render", str(scene_file), "-o", "x.png", "--bogus", "1"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: diffphong render ") and err.strip().endswith(
        "diffphong render: error: unrecognized arguments: --bogus 1")


def test_an_output_name_the_system_refuses_is_named_with_its_flag(tmp_path, scene_file,
                                                                 capsys):
    """A name longer than any file system's 255 bytes fails its stat (ENAMETOOLONG) before
    check_output's own checks: it had read "-o [Errno 36] File name too long: '...'"."""
    out = tmp_path / ("a" * 300 + ".png")
    assert main(["render", str(scene_file), "-o", str(out)]) == 2
    assert capsys.readouterr().err.strip() == (
        f"diffphong render: error: -o {out}: File name too long")


def test_render_never_replaces_its_scene(tmp_path, capsys):
    """A scene file named like an image (render checked no inputs): ``render s.png -o s.png
    --force`` had rendered over its own scene."""
    scene = tmp_path / "s.png"
    scene.write_text(SCENE)
    assert main(["render", str(scene), "-o", str(scene), "--force"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"diffphong render: error: -o {scene} is the input SCENE {scene}: an "
                   f"output never replaces an input, even with --force; give another name")
    assert scene.read_text() == SCENE


def test_demo_and_bench_outputs_that_are_directories_are_refused_first(
        tmp_path, capsys, monkeypatch):
    """With --force, an output that is a directory (demo's report.json, bench's
    results.json) had failed after all the work, the other outputs written (bench: as
    "[Errno 21] Is a directory: '.../results.json'")."""
    import benchmarks.suite

    demo = tmp_path / "demo"
    (demo / "report.json").mkdir(parents=True)
    assert main(["demo", "--size", "8", "--out", str(demo), "--force"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"diffphong demo: error: {demo / 'report.json'}: is a directory"]
    assert os.listdir(demo) == ["report.json"]

    monkeypatch.setattr(benchmarks.suite, "render_speed", lambda lv, log=print: {})
    bench = tmp_path / "bench"
    (bench / "results.json").mkdir(parents=True)
    assert main(["bench", "--tiny", "--sections", "render_speed", "--out", str(bench),
                 "--force"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"diffphong bench: error: {bench / 'results.json'}: is a directory"
    assert os.listdir(bench) == ["results.json"]


def test_synth_out_of_memory_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    """A dataset too large for memory fails where its batch is read into numpy, as
    "INTERNAL: Error dispatching computation: Out of memory ..." (no RESOURCE_EXHAUSTED):
    it had been a traceback (``diffphong synth`` with [image] width = height = 20000)."""
    from jax.errors import JaxRuntimeError

    import data_synth._cli

    def generate(out, config, **kwargs):
        raise JaxRuntimeError("INTERNAL: Error dispatching computation: Out of memory "
                              "allocating 38400000000 bytes.")

    monkeypatch.setattr(data_synth._cli, "generate_dataset", generate)
    assert main(["synth", "--n", "1", "--out", str(tmp_path / "d"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("diffphong synth: error: out of memory (INTERNAL: Error dispatching "
                   "computation: Out of memory allocating 38400000000 bytes.); try a "
                   "smaller image, fewer samples or fewer objects")


def test_fit_mask_errors_name_the_flag_once(tmp_path, scene_file, capsys):
    """A missing or wrong-sized --mask is named by its flag and path once (it had read
    "mask = 'm.png': m.png: file does not exist", the API's keyword)."""
    target = tmp_path / "t.exr"
    dp.save_image(target, np.zeros((20, 24, 3), np.float32))
    fit = ["fit", str(target), "--scene", str(scene_file), "--free", "materials.red.kd",
           "-o", str(tmp_path / "f.toml")]
    missing = tmp_path / "nomask.png"
    assert main(fit + ["--mask", str(missing)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"diffphong fit: error: --mask {missing}: file does not exist"
    wrong = tmp_path / "m.png"
    dp.save_image(wrong, np.ones((8, 8, 3), np.float32))
    assert main(fit + ["--mask", str(wrong)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"diffphong fit: error: --mask {wrong}: shape (8, 8) does not match the "
                   f"target image (20, 24)")
    assert not (tmp_path / "f.toml").exists()


def test_render_non_utf8_output_name_is_one_line_error_before_rendering(
        tmp_path, scene_file, capsys, monkeypatch):
    # (a name with a byte that is not UTF-8 had been pybind11's TypeError, a traceback
    # after the render: OpenImageIO's Python binding takes UTF-8 text only)
    import diffphong._render

    def no_render(scene):
        raise AssertionError("rendered before the output name was checked")

    monkeypatch.setattr(diffphong._render, "render", no_render)
    out = os.fsdecode(os.fsencode(str(tmp_path)) + b"/\xff.exr")
    assert main(["render", str(scene_file), "-o", out]) == 2
    err = capsys.readouterr().err
    assert "\\xff.exr: the path is not valid UTF-8" in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert not os.path.lexists(out)


def test_interrupt_while_loading_is_one_line(monkeypatch, capsys):
    """Ctrl-C before the command runs (its modules load for seconds) had been a traceback
    (main's imports and build_parser were outside its try)."""
    import diffphong.cli as cli

    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "build_parser", interrupted)
    assert main(["render", "s.toml", "-o", "x.png"]) == 130
    assert capsys.readouterr().err == "diffphong render: interrupted\n"


def test_interrupt_in_gc_callback_is_delivered_again(monkeypatch):
    """A KeyboardInterrupt raised in JAX's garbage-collector callback is swallowed
    ("Exception ignored in _xla_gc_callback") and the command had run on, writing its
    outputs with status 0: the handler sends the signal again instead of raising there."""
    import signal
    import threading
    import types

    import diffphong.cli as cli

    started = []

    class Timer:
        def __init__(self, delay, fn, args):
            started.append((fn, args))
            self.waiting = False

        def start(self):
            self.waiting = True

        def is_alive(self):
            return self.waiting

        def cancel(self):
            self.waiting = False

    monkeypatch.setattr(threading, "Timer", Timer)
    gc_frame = types.SimpleNamespace(f_code=types.SimpleNamespace(co_name="_xla_gc_callback"))
    cli._on_sigint(signal.SIGINT, gc_frame)  # (no exception: it would be lost there)
    assert started == [(os.kill, (os.getpid(), signal.SIGINT))]
    with pytest.raises(KeyboardInterrupt):
        cli._on_sigint(signal.SIGINT, sys._getframe())
    # A command that ends before the signal comes again is reported as interrupted, and
    # the signal is not sent after main has returned (a KeyboardInterrupt in its caller).
    timer = cli._REDELIVERY[0]
    monkeypatch.setattr(cli, "_main", lambda argv: 0)
    assert main(["render", "s.toml", "-o", "x.png"]) == 130
    assert not timer.waiting and cli._REDELIVERY == []
    assert main(["render", "s.toml", "-o", "x.png"]) == 0


def test_plot_interrupted_leaves_no_partial_file(tmp_path, monkeypatch):
    """plot_fit had saved to the final name itself: interrupted midway, a partial plot
    stayed there (and --force had truncated the earlier one first)."""
    from matplotlib.figure import Figure

    from fitting._plot import plot_fit

    def partial(self, fname, **kwargs):
        (fname.write if hasattr(fname, "write") else open(fname, "wb").write)(b"\x89PNG")
        raise KeyboardInterrupt

    monkeypatch.setattr(Figure, "savefig", partial)
    image = np.zeros((4, 4, 3), np.float32)
    out = tmp_path / "fit.png"
    out.write_bytes(b"earlier plot")
    with pytest.raises(KeyboardInterrupt):
        plot_fit(image, image, out)
    assert out.read_bytes() == b"earlier plot"
    assert sorted(os.listdir(tmp_path)) == ["fit.png"]
    monkeypatch.undo()
    with pytest.raises(FileExistsError):
        plot_fit(image, image, out, overwrite=False)
    plot_fit(image, image, out)
    assert out.read_bytes()[:4] == b"\x89PNG"
    assert sorted(os.listdir(tmp_path)) == ["fit.png"]


@pytest.mark.parametrize("how", ["raised", "returned"])
def test_interrupted_program_ends_without_the_interpreter_shutdown(monkeypatch, capsys, how):
    """Run as the program (``argv`` None), an interrupted command ends with os._exit(130):
    the interpreter's shutdown, with XLA's threads still busy, had crashed with a
    segmentation fault (-11), also after synth's own handling (it returns 130; a review).
    Called with an argv list (in-process), it returns 130."""
    import diffphong.cli as cli

    def command(argv):
        if how == "raised":
            raise KeyboardInterrupt
        return 130

    exits = []

    def fake_exit(code):
        exits.append(code)
        raise SystemExit(code)

    monkeypatch.setattr(cli, "_main", command)
    monkeypatch.setattr(cli.os, "_exit", fake_exit)
    monkeypatch.setattr(sys, "argv", ["diffphong", "synth", "--out", "d"])
    with pytest.raises(SystemExit):
        cli.main()
    assert exits == [130]
    assert cli.main(["synth", "--out", "d"]) == 130
    assert exits == [130]  # (not again)
    err = capsys.readouterr().err
    if how == "raised":
        assert err == "diffphong synth: interrupted\n" * 2
