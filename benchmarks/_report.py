"""The suite's outputs from its results dict: PNG plots, ``report.md``, the printed
summary and :func:`readme_sections` (the README's "Performance" and "Recovery accuracy").
"""

from __future__ import annotations

import io
import math
import os

PLOTS = {
    "throughput": "throughput_vs_resolution.png",
    "noise": "error_vs_noise.png",
    "tta": "time_to_accuracy.png",
    "crb": "rmse_over_crb.png",
    "coverage": "coverage.png",
}
SOLVER_NAMES = {"lm": "Levenberg-Marquardt", "gn": "Gauss-Newton", "bfgs": "BFGS",
                "adam": "Adam"}


def _ok(results: dict, name: str) -> bool:
    sec = results.get(name)
    return isinstance(sec, dict) and "error" not in sec


def _g(x, digits: int = 3) -> str:
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return "" if x is None else str(x)


def _pct(x: float) -> str:
    return f"{100 * x:.0f} %"


def _table(headers, rows) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(_g(c) if not isinstance(c, str) else c for c in r) + " |"
              for r in rows]
    return "\n".join(lines)


def _mark(passed: bool | None) -> str:
    if passed is None:  # (measured at other conditions than the target's)
        return "n/a"
    return "✅ pass" if passed else "❌ fail"


# ----------------------------------------------------------------------------- plots


def write_plots(results: dict, out_dir: str, log=print) -> dict:
    """Write the plots the results allow; returns {kind: file name}. A plot that fails is
    left out (with a message), so that the report is still written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from diffphong._files import write_atomic

    written = {}

    def save(fig, kind):
        # (through memory and write_atomic, as report.md: savefig to the final name had
        # left a partial plot there when interrupted; run_suite checked --force already)
        fig.tight_layout()
        buffer = io.BytesIO()
        try:
            fig.savefig(buffer, dpi=110, format="png")
        finally:
            plt.close(fig)
        write_atomic(os.path.join(out_dir, PLOTS[kind]), buffer.getvalue(), True)
        written[kind] = PLOTS[kind]

    for section, draw in (("render_speed", _plot_render), ("recovery", _plot_recovery),
                          ("efficiency", _plot_efficiency)):
        if _ok(results, section):
            try:
                draw(plt, results, save)
            except Exception as exc:  # a plot must not cost the report
                plt.close("all")
                log(f"warning: could not plot {section}: {type(exc).__name__}: {exc}")
    return written


def _log_ticks(ax, axes="xy") -> None:
    """Log axes that span less than two decades labelled at 1, 2 and 5 times powers of
    ten, plainly (0.002), without the minor ticks' labels, which matplotlib adds over
    such spans and which overlapped there (wider spans keep matplotlib's decades)."""
    from matplotlib import ticker

    for name in axes:
        axis = ax.xaxis if name == "x" else ax.yaxis
        lo, hi = sorted(ax.get_xlim() if name == "x" else ax.get_ylim())
        if not (0 < lo and hi < 100 * lo):
            continue
        e = range(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1)
        at = [m * 10.0**k for k in e for m in (1, 2, 5) if lo <= m * 10.0**k <= hi]
        # (a span too short for two of them: a few plain steps)
        axis.set_major_locator(ticker.FixedLocator(at) if len(at) >= 2
                               else ticker.MaxNLocator(nbins=4))
        axis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
        axis.set_minor_formatter(ticker.NullFormatter())


def _plot_render(plt, results, save):
    device = results["meta"]["device"]
    rows = results["render_speed"]["resolution"]
    fig, ax = plt.subplots(figsize=(6, 4.2))
    for shadows, style in ((False, "-"), (True, "--")):
        r = [x for x in rows if x["shadows"] == shadows]
        if not r:  # (a level without shadowed renders: no legend entries for them)
            continue
        tag = "shadows" if shadows else "no shadows"
        px = [x["pixels"] for x in r]
        ax.loglog(px, [x["fwd_mpix_s"] for x in r], "o" + style, c="C0",
                  label=f"JAX forward, {tag}")
        ax.loglog(px, [x["numpy_mpix_s"] for x in r], "s" + style, c="C2",
                  label=f"numpy forward, {tag}")
        v = [x for x in r if "vg_mpix_s" in x]
        if v:
            ax.loglog([x["pixels"] for x in v], [x["vg_mpix_s"] for x in v], "^" + style,
                      c="C1", label=f"JAX value_and_grad, {tag}")
    ax.set_xlabel("pixels per image")
    ax.set_ylabel("megapixels / s")
    ax.set_title(f"Render throughput ({device})", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    _log_ticks(ax)
    ax.legend(fontsize=7)
    save(fig, "throughput")


def _plot_recovery(plt, results, save):
    device = results["meta"]["device"]
    rec = results["recovery"]
    groups = list(next(iter(rec["solvers"].values()))["levels"][0]["groups"])
    fig, axes = plt.subplots(1, len(groups), figsize=(3 * len(groups), 3.3), sharey=True)
    for ax, g in zip(axes, groups):
        for k, (name, s) in enumerate(rec["solvers"].items()):
            noise = [100 * lv["noise"] for lv in s["levels"]]
            med = [max(lv["groups"][g]["median"], 1e-9) for lv in s["levels"]]
            ax.semilogy(noise, med, "o-", c=f"C{k}", label=name)
        ax.set_title(g)
        ax.set_xlabel("noise (% of signal)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("median relative error")
    axes[-1].legend(fontsize=8)
    fig.suptitle(f"Recovery error vs noise ({rec['n_problems']} problems, "
                 f"{rec['size']}^2)", fontsize=10)
    save(fig, "noise")

    fig, ax = plt.subplots(figsize=(6, 4.2))
    for k, (name, s) in enumerate(rec["solvers"].items()):
        c = s["time_to_accuracy"]
        ax.loglog([max(x["s_per_fit"], 1e-6) for x in c],
                  [max(x["median_error"], 1e-9) for x in c], "o-", c=f"C{k}",
                  label=SOLVER_NAMES.get(name, name))
    ax.set_xlabel("wall time per fit (s)")
    ax.set_ylabel("median worst-group relative error")
    ax.set_title(f"Time to accuracy at {rec['tta_noise']:.0%} noise ({device})",
                 fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    _log_ticks(ax)
    ax.legend(fontsize=8)
    save(fig, "tta")


def _plot_efficiency(plt, results, save):
    ef = results["efficiency"]
    names = [p["name"].replace("materials.red.", "").replace("lights.0.", "")
             for p in ef["params"]]
    x = range(len(names))
    fig, ax = plt.subplots(figsize=(7, 3.6))
    ax.bar(x, [p["rmse_over_crb"] for p in ef["params"]], color="C0")
    ax.axhline(1.0, c="k", lw=0.8)
    ax.axhline(1.2, c="C3", ls="--", lw=1, label="target 1.2")
    ax.set_xticks(list(x), names, rotation=60, fontsize=8)
    ax.set_ylabel("RMSE / Cramér-Rao bound")
    ax.set_title(f"Statistical efficiency ({ef['draws']} noise draws, LM)", fontsize=10)
    ax.legend(fontsize=8)
    save(fig, "crb")

    fig, ax = plt.subplots(figsize=(7, 3.6))
    ax.bar(x, [100 * p["coverage"] for p in ef["params"]], color="C2")
    ax.axhspan(93, 97, color="C3", alpha=0.15, label="target 93-97 %")
    ax.axhline(95, c="k", lw=0.8)
    ax.set_ylim(min(50, min(100 * p["coverage"] for p in ef["params"]) - 5), 101)
    ax.set_xticks(list(x), names, rotation=60, fontsize=8)
    ax.set_ylabel("coverage of 95 % intervals (%)")
    ax.set_title(f"Interval coverage ({ef['draws']} noise draws)", fontsize=10)
    ax.legend(fontsize=8, loc="lower right")
    save(fig, "coverage")


# ----------------------------------------------------------------------------- report.md


def _machine(meta: dict) -> str:
    return (f"device `{meta['device']}` ({meta['backend']}), CPU {meta['cpu']} "
            f"x {meta['cpu_count']}, {meta['os']}, Python {meta['python']}, JAX "
            f"{meta['jax']}, {meta['dtype']}")


def _render_md(rs: dict, plots: dict) -> list[str]:
    out = ["## 1. Render speed", "",
           "One sphere, one plane, one point light (`benchmarks/render_bench.py`'s scene); "
           "median of repeated runs after a compiling warm-up. *x numpy*: the vectorised "
           "numpy renderer of the same equations over JAX's time. *v&g*: value and "
           "gradient of `mean(render)` with respect to every float value of the scene (a "
           "fitting loss such as `sum((render - target)^2)`, timed by "
           "`python -m benchmarks.render_bench`, has a cotangent that differs from pixel "
           "to pixel instead of one constant).", ""]
    rows = [[f"{r['size']}^2", _g(r["shadows"]), r["numpy_ms"], r["fwd_ms"], r["fwd_mpix_s"],
             r["fwd_over_numpy"], r.get("vg_ms", "-"), r.get("vg_mpix_s", "-"),
             r.get("vg_over_fwd", "-"), f"{r['max_abs_diff_vs_numpy']:.1e}"]
            for r in rs["resolution"]]
    out += [_table(["size", "shadows", "numpy ms", "forward ms", "forward Mpix/s", "x numpy",
                    "v&g ms", "v&g Mpix/s", "v&g / fwd", "max abs diff"], rows), ""]
    ls = rs["lights_spheres"]
    if ls:
        out += [f"Lights and spheres at {ls[0]['size']}^2 (point lights on a ring, spheres in "
                "a grid over a plane):", ""]
        rows = [[r["lights"], r["spheres"], _g(r["shadows"]), r["fwd_ms"], r["fwd_mpix_s"]]
                + ([r["vg_over_fwd"]] if "vg_over_fwd" in r else []) for r in ls]
        head = ["lights", "spheres", "shadows", "forward ms", "forward Mpix/s"]
        out += [_table(head + (["v&g / fwd"] if "vg_over_fwd" in ls[0] else []), rows), ""]
    if rs["exponents"]:
        out += ["Scaling exponents (slope of log time against log pixels, or log lights x "
                "objects; least squares; 1 = linear):", "",
                _table(["fit", "exponent"], [[k.replace("_", " "), v]
                                             for k, v in rs["exponents"].items()]), ""]
    peer = rs["mitsuba"]
    if isinstance(peer, dict):
        out += [f"Mitsuba 3 ({peer['variant']}, {peer['version']}), a comparable diffuse "
                "scene with direct illumination, 1 sample per pixel:", "",
                _table(["size", "ms", "Mpix/s"],
                       [[f"{r['size']}^2", r["ms"], r["mpix_s"]] for r in peer["rows"]]), ""]
    else:
        out += [f"Mitsuba 3 peer: {peer}.", ""]
    if "throughput" in plots:
        out += [f"![throughput vs resolution]({plots['throughput']})", ""]
    return out


def _gradient_md(gc: dict, plots: dict) -> list[str]:
    out = ["## 2. Gradient cost", "",
           f"The fitting residual at {gc['size']}^2 ({gc['residuals']} residuals); forward "
           f"{gc['forward_ms']:.3g} ms. *Jacobian*: `Residual.value_and_jacobian` (p "
           "forward-mode tangents through one render); *v&g*: reverse-mode value and "
           "gradient of 0.5 |r|^2. Free scalars in the order " +
           ", ".join(f"`{n}`" for n in gc["free_order"]) + ".", ""]
    rows = [[r["p"], r["jacobian_ms"], r["jacobian_over_forward"],
             r["jacobian_over_forward_per_param"], r.get("vg_over_forward", "-")]
            for r in gc["rows"]]
    out += [_table(["p", "Jacobian ms", "Jacobian / fwd", "per parameter", "v&g / fwd"],
                   rows), ""]
    if "jacobian_ms_per_param" in gc:
        out += [f"Marginal cost of a free parameter: {gc['jacobian_ms_per_param']:.3g} ms "
                f"({gc['jacobian_per_param_over_forward']:.2g} forward renders).", ""]
    return out


def _recovery_md(rec: dict, plots: dict) -> list[str]:
    out = ["## 3. Recovery accuracy", "",
           f"{rec['n_problems']} random problems at {rec['size']}^2 (free: "
           + ", ".join(f"`{n}`" for n in rec["free"]) + f"); start {rec['start']}; noise "
           f"{rec['noise_definition']}. Relative error of a group: |fitted - true| / |true| "
           f"(Euclidean over its components), capped at {rec['error_cap']:g} (a diverged fit). "
           f"Success: {rec['success_definition']}.", ""]
    for name, s in rec["solvers"].items():
        groups = list(s["levels"][0]["groups"])
        head = ["noise"] + [f"{g} med / p90" for g in groups] + [
            "success", "converged", "mean its", "ms / fit"]
        rows = [[_pct(lv["noise"])]
                + [f"{lv['groups'][g]['median']:.2g} / {lv['groups'][g]['p90']:.2g}"
                   for g in groups]
                + [_pct(lv["success_rate"]), _pct(lv["converged_rate"]), lv["mean_iterations"],
                   1e3 * lv["wall_s_per_fit"]] for lv in s["levels"]]
        out += [f"**{SOLVER_NAMES.get(name, name)}** (`{name}`, at most {s['max_steps']} "
                f"steps; compile {s['compile_s']:.1f} s):", "", _table(head, rows), ""]
    out += [f"Time to accuracy at {rec['tta_noise']:.0%} noise ({rec['tta_error']}; each "
            "point a fresh solve capped at that many steps):", ""]
    caps = sorted({c["max_steps"] for s in rec["solvers"].values()
                   for c in s["time_to_accuracy"]})
    rows = []
    for cap in caps:
        row = [cap]
        for s in rec["solvers"].values():
            c = next((c for c in s["time_to_accuracy"] if c["max_steps"] == cap), None)
            row.append(f"{c['median_error']:.2g} @ {1e3 * c['s_per_fit']:.3g} ms"
                       if c else "-")
        rows.append(row)
    out += [_table(["max steps"] + list(rec["solvers"]), rows), ""]
    out += [f"![error vs noise]({plots['noise']})", "",
            f"![time to accuracy]({plots['tta']})", ""] if "noise" in plots else []
    return out


def _efficiency_md(ef: dict, plots: dict) -> list[str]:
    out = ["## 4. Statistical efficiency", "",
           f"One problem at {ef['size']}^2, {ef['draws']} noise draws ({ef['noise']}, "
           f"sigma = {ef['sigma']:.3g}), {ef['fits_used']} finite fits used "
           f"({ef['fits_converged']} converged), solver `{ef['solver']}` with known sigma, at "
           f"most {ef['max_steps']} steps; start {ef['start']}. CRB: "
           "sqrt(diag((J^T J / sigma^2)^-1)) at the truth, J the Jacobian of the "
           "unweighted residual in natural units. Coverage: fraction of draws with "
           "|fitted - true| <= 1.96 stderr (reported stderr; *scaled*: times the "
           "residual standard deviation s).", ""]
    rows = [[p["name"], p["truth"], p["crb"], p["rmse"], p["rmse_over_crb"], p["bias"],
             p["mean_stderr_over_crb"], _pct(p["coverage"]), _pct(p["coverage_scaled"])]
            for p in ef["params"]]
    out += [_table(["parameter", "truth", "CRB", "RMSE", "RMSE / CRB", "bias",
                    "stderr / CRB", "coverage", "scaled"], rows), ""]
    out += [f"RMSE / CRB: median {ef['rmse_over_crb_median']:.3g}, max "
            f"{ef['rmse_over_crb_max']:.3g}; coverage mean {ef['coverage_mean']:.1%} (range "
            f"{ef['coverage_min']:.0%} - {ef['coverage_max']:.0%}; the {ef['fits_used']} fits "
            f"used of {ef['draws']} draws give a binomial standard error of about "
            f"{(0.95 * 0.05 / max(ef['fits_used'], 1)) ** 0.5:.1%}).", ""]
    if "crb" in plots:
        out += [f"![RMSE over CRB]({plots['crb']})", "", f"![coverage]({plots['coverage']})",
                ""]
    return out


def _throughput_md(tp: dict, plots: dict) -> list[str]:
    rows = [[r["batch"], r["fits_per_s"], r["wall_s"], r.get("compile_s", "-"),
             r["mean_iterations"], r["max_iterations"]] for r in tp["rows"]]
    return ["## 5. Batch throughput", "",
            f"`fitting.fit_batch` ({tp['solver']}, {len(tp['free'])} free parameter groups, "
            f"{tp['size']}^2, at most {tp['max_steps']} steps): the median of warm calls per "
            "batch size (*compile s*: the first call, compiling, on targets the start already "
            "fits). A batch (vmapped on an accelerator, `lax.map` on a CPU) returns when "
            "its slowest fit has converged.", "",
            _table(["batch", "fits / s", "wall s", "compile s", "mean its", "max its"], rows),
            ""]


def report_markdown(results: dict, plots: dict) -> str:
    meta = results["meta"]
    out = ["# diffphong benchmark report", "",
           f"Level **{meta['level']}**, {meta['date']}, {meta['elapsed_s']:.0f} s in all "
           f"(" + ", ".join(f"{k} {v:.0f} s" for k, v in meta["section_s"].items()) + ").",
           "", f"Machine: {_machine(meta)}.", ""]
    if meta["level"] != "full":
        out += ["*A reduced level: sizes and problem counts are small, so the statistics "
                "are rough; `diffphong bench` runs the full suite.*", ""]
    out += ["## Targets", "",
            _table(["target", "measured", "goal", ""],
                   [[t["name"], t["value"], t["goal"], _mark(t["passed"])]
                    for t in results["targets"]]), ""]
    for name, fn in (("render_speed", _render_md), ("gradient_cost", _gradient_md),
                     ("recovery", _recovery_md), ("efficiency", _efficiency_md),
                     ("throughput", _throughput_md)):
        if _ok(results, name):
            out += fn(results[name], plots)
    failed = [s for s in meta["sections"] if not _ok(results, s)]
    if failed:
        out += ["## Sections that failed", ""]
        out += [f"- `{s}`: {results[s]['error']}" for s in failed] + [""]
    out += ["## README sections", "", "`benchmarks._report.readme_sections(results)` gives:",
            "", readme_sections(results)]
    return "\n".join(out)


# ----------------------------------------------------------------------------- summaries


def readme_sections(results: dict) -> str:
    """"## Performance" and "## Recovery accuracy" in Markdown, for the README."""
    meta = results["meta"]
    src = (f"`diffphong bench{'' if meta['level'] == 'full' else ' --' + meta['level']}` on "
           f"{meta['cpu_count']} x {meta['cpu']} (`{meta['device']}`), {meta['date'][:10]}")
    out = ["## Performance", "", f"Measured by {src}.", ""]
    if _ok(results, "render_speed"):
        rows = [[f"{r['size']}^2", _g(r["shadows"]), r["fwd_mpix_s"], r["fwd_over_numpy"],
                 r.get("vg_mpix_s", "-"), r.get("vg_over_fwd", "-")]
                for r in results["render_speed"]["resolution"]]
        out += [_table(["size", "shadows", "forward Mpix/s", "x numpy", "v&g Mpix/s",
                        "v&g / forward"], rows), ""]
        e = results["render_speed"]["exponents"]
        if "fwd_vs_pixels_no_shadows" in e:
            out += [f"Forward time grows as pixels^{e['fwd_vs_pixels_no_shadows']:.2f}"
                    + (f" and as (lights x objects)^"
                       f"{e['fwd_vs_lights_x_objects_no_shadows']:.2f}"
                       if "fwd_vs_lights_x_objects_no_shadows" in e else "") + ".", ""]
    if _ok(results, "gradient_cost"):
        gc = results["gradient_cost"]
        last = gc["rows"][-1]
        out += [f"Jacobian of the fitting residual ({gc['size']}^2) with {last['p']} free "
                f"parameters: {last['jacobian_over_forward']:.1f} forward renders"
                + (f"; value-and-grad {last['vg_over_forward']:.1f}" if "vg_over_forward"
                   in last else "") + ".", ""]
    if _ok(results, "throughput"):
        tp = results["throughput"]
        out += ["Batch fits (`fitting.fit_batch`, LM, 13 parameters, "
                f"{tp['size']}^2): " + ", ".join(f"{r['fits_per_s']:.2g} fits/s at batch "
                                                 f"{r['batch']}" for r in tp["rows"]) + ".", ""]
    out += ["## Recovery accuracy", ""]
    if _ok(results, "recovery"):
        rec = results["recovery"]
        out += [f"{rec['n_problems']} random problems at {rec['size']}^2, 13 parameters, "
                f"start {rec['start']}, Gaussian noise as a fraction of the mean signal. "
                "Median relative error per parameter group and success rate:", ""]
        s0 = next(iter(rec["solvers"].values()))
        groups = list(s0["levels"][0]["groups"])
        rows = []
        for name, s in rec["solvers"].items():
            for lv in s["levels"]:
                rows.append([name, _pct(lv["noise"])]
                            + [f"{lv['groups'][g]['median']:.1e}" for g in groups]
                            + [_pct(lv["success_rate"]), 1e3 * lv["wall_s_per_fit"]])
        out += [_table(["solver", "noise"] + groups + ["success", "ms / fit"], rows), ""]
    if _ok(results, "efficiency"):
        ef = results["efficiency"]
        out += [f"Statistical efficiency ({ef['draws']} noise draws of one problem, LM): "
                f"RMSE / Cramér-Rao bound median {ef['rmse_over_crb_median']:.2f}, worst "
                f"{ef['rmse_over_crb_max']:.2f}; the reported 95 % intervals cover the truth "
                f"in {ef['coverage_mean']:.1%} of the fits on average over the "
                f"parameters (per parameter {ef['coverage_min']:.0%} - "
                f"{ef['coverage_max']:.0%}).", ""]
    return "\n".join(out)


def summary(results: dict) -> str:
    """A few lines for the terminal: the targets and the section timings."""
    meta = results["meta"]
    lines = [f"summary ({meta['level']}, {meta['device']}, {meta['elapsed_s']:.0f} s):"]
    for t in results["targets"]:
        mark = "n/a " if t["passed"] is None else "PASS" if t["passed"] else "FAIL"
        lines.append(f"  {mark}  {t['name']}: {t['value']:.3g} "
                     f"(goal {t['goal']})")
    if _ok(results, "recovery"):
        rec = results["recovery"]
        for name, s in rec["solvers"].items():
            lv = next(lv for lv in s["levels"] if lv["noise"] == rec["tta_noise"])
            lines.append(f"  recovery {name:4s} at {lv['noise']:.0%} noise: median worst-group "
                         f"error {lv['worst_group']['median']:.2g}, success "
                         f"{lv['success_rate']:.0%}, {1e3 * lv['wall_s_per_fit']:.3g} ms/fit")
    if _ok(results, "throughput"):
        lines.append("  throughput: " + ", ".join(
            f"batch {r['batch']} {r['fits_per_s']:.2g} fits/s"
            for r in results["throughput"]["rows"]))
    for s in meta["sections"]:
        if not _ok(results, s):
            lines.append(f"  FAILED section {s}: {results[s]['error']}")
    return "\n".join(lines)
