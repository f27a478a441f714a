"""The benchmark suite: its smallest level end to end, its CLI, and its Cramér-Rao bound
against the closed form of a Lambertian plane."""

from __future__ import annotations

import argparse
import importlib.util
import json
import math

import numpy as np
import pytest

import diffphong as dp
from benchmarks import _problem, _report, suite


def _leaves(x, path=""):
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _leaves(v, f"{path}.{k}")
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _leaves(v, f"{path}[{i}]")
    else:
        yield path, x


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    lines = []
    suite.run_suite(str(out), level="tiny", log=lines.append)
    return out, json.loads((out / "results.json").read_text()), "\n".join(map(str, lines))


def test_tiny_level_writes_every_section_with_finite_numbers(tiny):
    out, results, log = tiny
    for name in suite.SECTIONS:
        assert isinstance(results[name], dict) and results[name], name
        assert "error" not in results[name], (name, results[name].get("error"), log)
        numbers = [(p, v) for p, v in _leaves(results[name])
                   if isinstance(v, int | float) and not isinstance(v, bool)]
        assert numbers, name
        bad = [(p, v) for p, v in numbers if not math.isfinite(v)]
        assert not bad, bad
        # Non-finite floats would have been written as strings.
        assert not [p for p, v in _leaves(results[name]) if v in ("inf", "-inf", "nan")]
    meta = results["meta"]
    assert meta["device"] and meta["cpu_count"] >= 1 and meta["level"] == "tiny"
    assert set(meta["section_s"]) == set(suite.SECTIONS)
    if importlib.util.find_spec("mitsuba") is None:
        assert results["render_speed"]["mitsuba"] == "not installed"
    assert {"fwd_vs_pixels_no_shadows", "fwd_vs_lights_x_objects_no_shadows"} <= set(
        results["render_speed"]["exponents"])
    rec = results["recovery"]
    assert set(rec["solvers"]) == set(suite.LEVELS["tiny"].solvers) >= {"lm", "adam"}
    for s in rec["solvers"].values():
        assert [lv["noise"] for lv in s["levels"]] == [0.0, 0.01, 0.02, 0.05]
        assert set(s["levels"][0]["groups"]) == set(_problem.GROUPS)
        assert len(s["time_to_accuracy"]) >= 2
    assert len(results["efficiency"]["params"]) == 13
    assert all(t["name"] and (t["passed"] is None or isinstance(t["passed"], bool))
               for t in results["targets"])
    # targets measured at other sizes than theirs are n/a, not pass or fail (a 12^2 batch
    # had passed the 64^2 target, a 32^2 render failed the 512^2 one: a review)
    marks = {t["name"].split(" (")[0].split(" at ")[0]: t["passed"]
             for t in results["targets"]}
    assert marks["render forward speed-up over numpy"] is None
    assert marks["batch fits / s"] is None


def test_tiny_level_writes_report_and_plots(tiny):
    out, results, _ = tiny
    report = (out / "report.md").read_text()
    for heading in ("## Targets", "## 1. Render speed", "## 2. Gradient cost",
                    "## 3. Recovery accuracy", "## 4. Statistical efficiency",
                    "## 5. Batch throughput", results["meta"]["device"]):
        assert heading in report
    for name in _report.PLOTS.values():
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    readme = _report.readme_sections(results)
    assert readme.startswith("## Performance") and "## Recovery accuracy" in readme


def _tick_labels(fig, axis):
    """The drawn tick labels of ``axis`` (major and minor, within the view) as boxes."""
    fig.canvas.draw()
    lo, hi = sorted(axis.get_view_interval())
    return [t.label1.get_window_extent() for t in axis.get_major_ticks() + axis.get_minor_ticks()
            if lo <= t.get_loc() <= hi and t.label1.get_visible() and t.label1.get_text()]


def test_plots_label_only_what_they_show_and_their_ticks_do_not_overlap(tiny):
    """The throughput plot's legend had listed shadowed series for a level that renders
    none, and the log axes' minor tick labels, over spans under a decade, had overlapped
    (a review)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    _, results, _ = tiny
    figs = {}
    _report._plot_render(plt, results, lambda fig, kind: figs.setdefault(kind, fig))
    _report._plot_recovery(plt, results, lambda fig, kind: figs.setdefault(kind, fig))
    rows = results["render_speed"]["resolution"]
    legend = [t.get_text() for t in figs["throughput"].axes[0].get_legend().get_texts()]
    assert {label.rsplit(", ", 1)[1] for label in legend} == {
        "shadows" if r["shadows"] else "no shadows" for r in rows}
    for kind in ("throughput", "tta"):
        for axis in (figs[kind].axes[0].xaxis, figs[kind].axes[0].yaxis):
            boxes = _tick_labels(figs[kind], axis)
            assert len(boxes) >= 2, (kind, axis)
            for i, a in enumerate(boxes):
                assert not any(a.overlaps(b) for b in boxes[i + 1:]), (kind, axis)
    plt.close("all")


def test_existing_results_are_not_overwritten_without_force(tiny):
    out, _, _ = tiny
    with pytest.raises(FileExistsError, match="--force"):
        suite.run_suite(str(out), level="tiny", sections=["throughput"], log=lambda *a: None)


def test_outputs_of_an_earlier_run_are_not_overwritten_without_force(tmp_path):
    (tmp_path / "report.md").write_text("my notes")  # no results.json
    with pytest.raises(FileExistsError, match=r"report\.md exists; pass --force"):
        suite.run_suite(str(tmp_path), level="tiny", sections=["throughput"],
                        log=lambda *a: None)
    assert (tmp_path / "report.md").read_text() == "my notes"
    # --force replaces an earlier run's outputs: its plots that this run does not make
    # (the throughput section makes none) had stayed beside the new report
    stale = tmp_path / _report.PLOTS["throughput"]
    stale.write_bytes(b"an earlier plot")
    (tmp_path / _report.PLOTS["noise"]).mkdir()  # not a plot: stays (it had been a crash)
    suite.run_suite(str(tmp_path), level="tiny", sections=["throughput"], force=True,
                    log=lambda *a: None)
    assert not stale.exists() and (tmp_path / "results.json").exists()
    assert (tmp_path / _report.PLOTS["noise"]).is_dir()
    assert _report.PLOTS["throughput"] not in (tmp_path / "report.md").read_text()


def test_cli_options(capsys):
    parser = argparse.ArgumentParser()
    suite.add_arguments(parser)
    args = parser.parse_args(["--quick", "--out", "d", "--sections", "recovery,efficiency"])
    assert args.quick and not args.tiny and args.out == "d"
    assert args.sections == ["recovery", "efficiency"]
    assert parser.parse_args([]).out == "bench_out"
    for argv, message in ((["--sections", "nope"], "--sections 'nope': choose from "
                                                    "render_speed, gradient_cost, recovery"),
                          (["--quick", "--tiny"], "argument --tiny: not allowed with "
                                                  "argument --quick")):
        with pytest.raises(SystemExit) as e:
            parser.parse_args(argv)
        assert e.value.code == 2 and message in capsys.readouterr().err

    from diffphong.cli import build_parser

    bench = build_parser().parse_args(["bench", "--tiny", "--force"])
    assert bench.tiny and bench.force and bench.func.__name__ == "_cmd_bench"


def _lambertian_plane(kd, light_diffuse, direction, width=8, height=6):
    """A plane y = 0 filling the view of a camera looking straight down; ka = ks = 0, one
    directional light and nothing else, so I = kd * Ld * (n . l) at every pixel."""
    cam = dp.Camera([0.0, 3.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, -1.0], 45, width, height)
    mats = dp.Materials(ka=0.0, kd=[kd], ks=0.0, alpha=1.0, ke=0.0, names=("floor",))
    lights = dp.Lights(("directional",), direction=[direction], diffuse=[light_diffuse])
    return dp.Scene(cam, mats, dp.Spheres([], [], []), dp.Planes([[0, 1, 0, 0]], [0]),
                    lights, dp.RenderOptions())


def test_cramer_rao_bound_of_a_lambertian_plane_matches_the_closed_form():
    kd, ld, direction = [0.5, 0.4, 0.3], np.array([0.8, 0.6, 0.7]), [-1.0, -2.0, -0.5]
    scene = _lambertian_plane(kd, ld, direction)
    n_dot_l = 2.0 / np.linalg.norm(direction)  # n = (0, 1, 0), l = -direction / |direction|
    image = np.asarray(dp.render(scene))
    np.testing.assert_allclose(image, np.broadcast_to(np.asarray(kd) * ld * n_dot_l,
                                                      image.shape), rtol=1e-12)
    n_pixels = image.shape[0] * image.shape[1]

    # I is linear in kd: dI_c / dkd_c = Ld_c (n . l) at every pixel, 0 across channels.
    jac, names = _problem.render_jacobian(scene, ["materials.floor.kd"])
    expected_jac = np.tile(np.diag(ld * n_dot_l), (n_pixels, 1))
    np.testing.assert_allclose(jac, expected_jac, rtol=1e-12, atol=1e-14)
    assert names == ["materials.floor.kd[r]", "materials.floor.kd[g]", "materials.floor.kd[b]"]

    sigma = 0.01
    crb, _ = _problem.cramer_rao(scene, ["materials.floor.kd"], sigma)
    closed_form = sigma / np.sqrt(n_pixels * (ld * n_dot_l) ** 2)
    np.testing.assert_allclose(crb, closed_form, rtol=1e-6)


def _synthetic_results(level: str) -> dict:
    """Results shaped as ``level`` measures them, with numbers that would pass every
    target, for :func:`suite.targets` alone."""
    lv = suite.LEVELS[level]
    res = [dict(size=s, shadows=sh, fwd_over_numpy=60.0,
                **({"vg_over_fwd": 2.5} if s in lv.vg_sizes and sh in lv.vg_shadows else {}))
           for s in lv.sizes for sh in lv.shadows]
    return dict(meta=dict(level=level, elapsed_s=1.0),
                render_speed=dict(resolution=res),
                gradient_cost=dict(size=lv.grad_size,
                                   rows=[dict(p=p, jacobian_over_forward=2.0)
                                         for p in lv.grad_ps]),
                efficiency=dict(params=[{}], draws=lv.draws, fits_used=lv.draws,
                                rmse_over_crb_max=1.0, coverage_mean=0.95),
                throughput=dict(size=lv.eff_size, rows=[dict(batch=b, fits_per_s=100.0)
                                                        for b in lv.batches]))


def test_targets_are_judged_at_their_conditions_only():
    # The full level judges every target it measures at the target's conditions (its
    # Jacobian ratio had been measured at 64^2, so the 128^2 target was always n/a); the
    # tiny level's 16^2 value-and-grad ratio and its 4-draw statistics are n/a (they had
    # been marked pass or fail: a review).
    def marks(level):
        return {t["name"].split(" (")[0].split(" at ")[0].split(" with ")[0]: t["passed"]
                for t in suite.targets(_synthetic_results(level))}

    full = marks("full")
    for name in ("render forward speed-up over numpy", "render value_and_grad / forward",
                 "Jacobian / forward", "RMSE / Cramér-Rao bound", "95 % interval coverage"):
        assert full[name] is True, name
    assert full["batch fits / s"] is None  # (fit_bench's target: noise-free, 64^2)
    tiny = marks("tiny")
    for name in ("render forward speed-up over numpy", "render value_and_grad / forward",
                 "Jacobian / forward", "RMSE / Cramér-Rao bound", "95 % interval coverage",
                 "batch fits / s"):
        assert tiny[name] is None, name


def test_suite_runtime_target_is_judged_on_a_whole_suite_run_only():
    # The runtime goal (< 60 s at the tiny level) is the whole suite's: a run of one
    # section in 9 s had been marked as passing it (a review). Each section runs once.
    def runtime(sections, elapsed):
        res = _synthetic_results("tiny")
        res["meta"].update(sections=sections, elapsed_s=elapsed)
        (t,) = [t for t in suite.targets(res) if t["name"].startswith("suite runtime")]
        return t

    assert runtime(list(suite.SECTIONS), 30.0)["passed"] is True
    assert runtime(list(suite.SECTIONS), 90.0)["passed"] is False
    part = runtime(["recovery"], 9.0)
    assert part["passed"] is None and "recovery" in part["name"]
    parser = argparse.ArgumentParser()
    suite.add_arguments(parser)
    args = parser.parse_args(["--sections", "recovery,recovery,efficiency"])
    assert args.sections == ["recovery", "efficiency"]


def test_recovery_counts_levenberg_marquardt_steps_as_the_cap_does():
    # A solve capped at k steps takes k steps (none of these problems converges in one or
    # two), and reports k, as fitting.fit reports a max_steps=k fit's iterations; LM's
    # optimistix num_steps, one more (its first trip only evaluates the start), had been
    # reported: 2 steps at a cap of 1 in the time-to-accuracy curve (a review).
    import fitting
    from benchmarks import _recovery

    problems = _recovery.Problems(12, 2, seed=0)
    batch = problems.batch(problems.targets(0.0))
    runner = _recovery.Runner(problems, "lm", 64)
    for cap in (1, 2):
        out = runner.solve(batch, cap=cap)
        assert out["steps"].tolist() == [cap, cap], cap
        assert not out["converged"].any()
    one = fitting.fit(problems.targets(0.0)[0], problems.start_scenes[0],
                      list(_problem.FREE_NAMES), solver="lm", max_steps=1)
    assert one.iterations == 1
    out = runner.solve(batch)
    assert out["converged"].all() and (out["steps"] < 64).all()


def test_fit_bench_judges_its_128_targets_at_128_only():
    # fit_bench's LM warm-time (<= 0.5 s) and Jacobian / forward (<= 6) targets are set at
    # 128^2: at --size 16 a 0.005 s fit had been printed as meeting the first (a review).
    from benchmarks import fit_bench

    def out(size):
        return dict(size=size, solvers=[dict(solver="lm", warm_s=0.005)],
                    lm_vs_adam=dict(ratio=12.0), batch=dict(fits_per_s=300.0),
                    jacobian=dict(ratio=2.0))

    assert fit_bench.verdicts(out(128)) == dict(lm_warm_s=True, lm_vs_adam=True,
                                                batch_fits_per_s=True, jac_over_fwd=True)
    small = fit_bench.verdicts(out(16))
    assert small["lm_warm_s"] is None and small["jac_over_fwd"] is None
    assert "n/a" in fit_bench._verdict(small["lm_warm_s"])


def test_bad_out_directories_are_errors_that_name_the_flag(tmp_path, monkeypatch, capsys):
    # python -m benchmarks reports the output checks' errors as diffphong bench does (exit
    # 2, a line naming --out): --out FILE had been a NotADirectoryError traceback, and
    # --out '' "[Errno 2] No such file or directory: ''" (a review). Nothing is run.
    from benchmarks.__main__ import main

    monkeypatch.chdir(tmp_path)
    a_file = tmp_path / "f"
    a_file.write_text("x")
    for out in (str(a_file), ""):
        assert main(["--tiny", "--out", out]) == 2, out
        err = capsys.readouterr().err
        assert err.startswith("python -m benchmarks: error: --out") and "\n" == err[-1], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]
