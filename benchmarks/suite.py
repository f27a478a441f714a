"""The research benchmark suite and its report.

    diffphong bench [--quick | --tiny] [--out DIR] [--force] [--sections NAMES]
    python -m benchmarks [same options]

Five sections, each a function that returns a dict of plain numbers (see the modules
named after them): 1. render speed (:mod:`benchmarks._render_speed`), 2. gradient cost
(:mod:`benchmarks._gradient_cost`), 3. recovery accuracy (:mod:`benchmarks._recovery`),
4. statistical efficiency and 5. batch throughput (:mod:`benchmarks._efficiency`). The
results, with the machine they ran on, go to ``DIR/results.json``; ``DIR/report.md`` holds
their tables, the targets with pass/fail marks and the plots (``DIR/*.png``).

Levels: the full run (< 20 min on a 2-core CPU), ``--quick`` (< 2 min: small sizes, few
problems) and ``--tiny`` (for the test suite: ~30-60 s; statistics from so few problems
are not meaningful). Compilation dominates the small levels: every structure (image size,
free set, solver, batch size) compiles once, so the levels reuse structures where they can.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import json
import math
import os
import platform
import time
import traceback

import jax
import jax.numpy as jnp
import numpy as np

SECTIONS = ("render_speed", "gradient_cost", "recovery", "efficiency", "throughput")
TARGET_RUNTIME_S = {"tiny": 60.0, "quick": 120.0, "full": 1200.0}
#: The noise draws at which the efficiency targets are judged (the full level's).
EFFICIENCY_DRAWS = 100


@dataclasses.dataclass(frozen=True)
class Level:
    """The sizes of one level of the suite."""

    name: str
    repeats: int
    # 1. render speed: square sizes with shadows off/on as in `shadows` (forward, and
    # value-and-grad at vg_sizes with shadows in vg_shadows); lights x spheres x shadows
    # combinations at grid_size (a grid size among the sizes shares the compiled 1-light,
    # 1-sphere programs).
    sizes: tuple[int, ...]
    shadows: tuple[bool, ...]
    vg_sizes: tuple[int, ...]
    vg_shadows: tuple[bool, ...]
    grid_size: int
    combos: tuple[tuple[int, int, bool], ...]
    grid_vg: bool
    # 2. gradient cost: image size, free-parameter counts (Jacobian; value-and-grad).
    grad_size: int
    grad_ps: tuple[int, ...]
    grad_vg_ps: tuple[int, ...]
    # 3. recovery: image size, problems, solvers and their step limits.
    fit_size: int
    n_problems: int
    solvers: tuple[str, ...]
    max_steps: tuple[tuple[str, int], ...]
    # 4./5. efficiency (noise draws) and throughput (batch sizes), LM step limit; a batch
    # size equal to draws shares section 4's compiled program.
    eff_size: int
    draws: int
    batches: tuple[int, ...]
    eff_max_steps: int
    noise_levels: tuple[float, ...] = (0.0, 0.01, 0.02, 0.05)
    tta_level: float = 0.01
    eff_level: float = 0.02
    eff_spread: float = 0.1


def _grid(lights, spheres, shadows):
    return tuple((n_l, n_s, sh) for sh in shadows for n_l in lights for n_s in spheres)


LEVELS = {
    "tiny": Level(
        name="tiny", repeats=1,
        sizes=(16, 32), shadows=(False,), vg_sizes=(16,), vg_shadows=(False,), grid_size=32,
        combos=((1, 1, False), (2, 4, False), (1, 1, True)), grid_vg=False,
        grad_size=12, grad_ps=(1, 13), grad_vg_ps=(13,),
        # Two solvers, one least-squares and one minimiser (the section's code is the same
        # for every solver; each one more costs the test suite ~10 s of compilation).
        fit_size=12, n_problems=3, solvers=("lm", "adam"),
        max_steps=(("lm", 64), ("adam", 64)),
        eff_size=12, draws=4, batches=(4,), eff_max_steps=32,
    ),
    "quick": Level(
        name="quick", repeats=3,
        sizes=(64, 128, 256), shadows=(False, True), vg_sizes=(64, 128), vg_shadows=(False,),
        grid_size=64,
        combos=((1, 1, False), (8, 1, False), (1, 16, False), (4, 4, False), (1, 1, True),
                (2, 4, True)),
        grid_vg=False,
        grad_size=32, grad_ps=(1, 13), grad_vg_ps=(13,),
        fit_size=24, n_problems=8, solvers=("lm", "gn", "bfgs", "adam"),
        max_steps=(("lm", 64), ("gn", 32), ("bfgs", 256), ("adam", 256)),
        eff_size=24, draws=16, batches=(1, 16), eff_max_steps=100,
    ),
    "full": Level(
        name="full", repeats=5,
        sizes=(64, 128, 256, 512, 1024), shadows=(False, True),
        vg_sizes=(64, 128, 256, 512, 1024),
        vg_shadows=(False, True), grid_size=64,
        # With shadows, XLA's compile time grows steeply with lights x objects (2-core CPU:
        # 8 x 5 objects 18 s, 4 x 17 75 s, 8 x 17 200 s), so the shadowed grid stops at
        # 8 x 5 and 1 x 17.
        combos=_grid((1, 2, 4, 8), (1, 4, 16), (False,))
        + _grid((1, 2, 4, 8), (1, 4), (True,)) + ((1, 16, True),),
        grid_vg=False,
        # (at fit_bench's 128^2, the size of the Jacobian target: at 64^2 its mark was n/a)
        grad_size=128, grad_ps=tuple(range(1, 14)), grad_vg_ps=(1, 4, 7, 10, 13),
        fit_size=32, n_problems=50, solvers=("lm", "gn", "bfgs", "adam"),
        max_steps=(("lm", 128), ("gn", 32), ("bfgs", 256), ("adam", 512)),
        eff_size=32, draws=100, batches=(1, 4, 16, 64), eff_max_steps=100,
    ),
}


def machine() -> dict:
    """The device and host the suite runs on."""
    dev = jax.devices()[0]
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return dict(device=str(dev), device_kind=getattr(dev, "device_kind", str(dev)),
                backend=jax.default_backend(), device_count=jax.device_count(),
                cpu=cpu, cpu_count=os.cpu_count(), os=platform.platform(),
                python=platform.python_version(), jax=jax.__version__,
                dtype=str(jnp.result_type(float)))


# ----------------------------------------------------------------------------- sections


def render_speed(lv: Level, log=print) -> dict:
    from . import _render_speed

    return _render_speed.run(lv.sizes, lv.shadows, lv.vg_sizes, lv.vg_shadows, lv.grid_size,
                             lv.combos, lv.repeats, lv.grid_vg, log=log)


def gradient_cost(lv: Level, log=print) -> dict:
    from . import _gradient_cost

    return _gradient_cost.run(lv.grad_size, lv.grad_ps, lv.grad_vg_ps, lv.repeats, log=log)


def recovery(lv: Level, seed: int = 0, log=print) -> dict:
    from . import _recovery

    return _recovery.run(lv.fit_size, lv.n_problems, lv.noise_levels, lv.solvers,
                         dict(lv.max_steps), lv.tta_level, seed=seed, log=log)


def _problem(lv: Level, seed: int):
    from . import _efficiency

    return _efficiency.Problem(lv.eff_size, lv.eff_level, lv.eff_spread, seed + 1,
                               lv.eff_max_steps)


def efficiency(lv: Level, seed: int = 0, log=print, problem=None) -> dict:
    from . import _efficiency

    return _efficiency.efficiency(problem or _problem(lv, seed), lv.draws, log=log)


def throughput(lv: Level, seed: int = 0, log=print, problem=None) -> dict:
    from . import _efficiency

    return _efficiency.throughput(problem or _problem(lv, seed), lv.batches, lv.repeats,
                                  log=log)


# ----------------------------------------------------------------------------- the run


def _plain(x, json_ready: bool = False):
    """Numpy scalars and arrays to Python numbers and lists; with ``json_ready``, also
    non-finite floats to the strings ``"inf"``, ``"-inf"``, ``"nan"`` (strict JSON)."""
    if isinstance(x, dict):
        return {str(k): _plain(v, json_ready) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v, json_ready) for v in x]
    if isinstance(x, np.generic | np.ndarray):
        return _plain(x.tolist(), json_ready)
    if json_ready and isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x


def targets(results: dict) -> list[dict]:
    """The suite's targets with their measured values and pass/fail; ``passed`` is
    ``None`` (n/a) where the level does not measure at the target's conditions (the
    quick and tiny levels' small images; a review: a 12^2 batch had been marked as
    passing the 64^2 target, and a 32^2 render as failing the 512^2 one)."""
    out = []

    def add(name, value, goal, passed):
        out.append(dict(name=name, value=float(value), goal=goal,
                        passed=None if passed is None else bool(passed)))

    rs = results.get("render_speed")
    if isinstance(rs, dict) and "resolution" in rs:
        rows = rs["resolution"]
        at = 512 if any(r["size"] == 512 for r in rows) else max(r["size"] for r in rows)
        fwd = min(r["fwd_over_numpy"] for r in rows if r["size"] == at)
        add(f"render forward speed-up over numpy at {at}^2", fwd, ">= 50x at 512^2",
            fwd >= 50 if at == 512 else None)
        vg = [r for r in rows if "vg_over_fwd" in r]
        if vg:
            # (n/a unless 512^2 is among the sizes: at the tiny level's 16^2, where dispatch
            # dominates, 2.6 had been marked as passing the target render_bench misses)
            worst = max(r["vg_over_fwd"] for r in vg)
            add("render value_and_grad / forward (worst size)", worst,
                "<= 3 (512^2 among the sizes)",
                worst <= 3 if any(r["size"] == 512 for r in vg) else None)
    gc = results.get("gradient_cost")
    if isinstance(gc, dict) and "rows" in gc:  # fit_bench's target
        last = gc["rows"][-1]
        ratio = last["jacobian_over_forward"]
        add(f"Jacobian / forward with {last['p']} free parameters at {gc['size']}^2", ratio,
            "<= 6 (13 parameters, 128^2)",
            ratio <= 6 if (gc["size"], last["p"]) == (128, 13) else None)
    ef = results.get("efficiency")
    if isinstance(ef, dict) and "params" in ef:
        # (n/a below the full level's 100 draws: from 4 draws a coverage of 0.94 had been
        # marked as passing and an RMSE / CRB of 1.64 as failing)
        enough = ef["draws"] >= EFFICIENCY_DRAWS
        add("RMSE / Cramér-Rao bound (worst parameter)", ef["rmse_over_crb_max"],
            f"<= 1.2 ({EFFICIENCY_DRAWS} draws)",
            ef["rmse_over_crb_max"] <= 1.2 if enough else None)
        c = ef["coverage_mean"]
        add("95 % interval coverage (mean over parameters)", c,
            f"0.93-0.97 ({EFFICIENCY_DRAWS} draws)", 0.93 <= c <= 0.97 if enough else None)
    tp = results.get("throughput")
    if isinstance(tp, dict) and "rows" in tp:
        # (fit_bench's target is at 64^2 on noise-free targets; the suite's are noisy)
        best = max(tp["rows"], key=lambda r: r["batch"])
        add(f"batch fits / s (batch {best['batch']}, {tp['size']}^2, noisy targets)",
            best["fits_per_s"], ">= 50 at 64^2 (fit_bench)",
            best["fits_per_s"] >= 50 if tp["size"] == 64 else None)
    meta = results["meta"]
    goal = TARGET_RUNTIME_S[meta["level"]]
    # (the goal is the whole suite's: a run of some sections had been marked as passing
    # it, e.g. --sections recovery in 9 s against the tiny level's 60 s)
    ran = list(meta.get("sections", SECTIONS))
    whole = sorted(ran) == sorted(SECTIONS)
    add(f"suite runtime ({meta['level']}" + ("" if whole else f"; only {', '.join(ran)}")
        + ")", meta["elapsed_s"], f"< {goal:g} s (every section)",
        meta["elapsed_s"] < goal if whole else None)
    return out


def run_suite(out_dir: str = "bench_out", level: str = "full", force: bool = False,
              sections=None, seed: int = 0, log=print) -> dict:
    """Run the suite (``sections``: a subset of :data:`SECTIONS`) at ``level`` and write
    ``results.json``, ``report.md`` and the plots into ``out_dir``; returns the results."""
    from . import _report

    lv = LEVELS[level]
    # (each section once: --sections recovery,recovery had run it twice)
    sections = list(dict.fromkeys(SECTIONS if sections is None else sections))
    unknown = [s for s in sections if s not in SECTIONS]
    if unknown:
        raise ValueError(f"unknown section(s) {unknown}: choose from {', '.join(SECTIONS)}")
    from diffphong._files import check_output_dir

    if not os.fspath(out_dir):  # (had been "[Errno 2] No such file or directory: ''")
        raise FileNotFoundError("--out '': an empty path; give a directory")
    check_output_dir(out_dir)
    path = os.path.join(out_dir, "results.json")
    outputs = [path, os.path.join(out_dir, "report.md")] + [
        os.path.join(out_dir, name) for name in _report.PLOTS.values()]
    existing = [p for p in outputs if os.path.lexists(p)]
    if existing and not force:
        verb = "exists" if len(existing) == 1 else "exist"
        raise FileExistsError(f"{', '.join(existing)} {verb}; pass --force to overwrite")
    os.makedirs(out_dir, exist_ok=True)
    from diffphong._files import check_output

    # (the report and results, always written: one a directory had failed after the whole
    # run as "[Errno 21] Is a directory", the other written; a plot that fails is left out)
    for p in outputs[:2]:
        check_output(p, overwrite=True)

    start = time.perf_counter()
    results = dict(meta=dict(level=level, seed=seed, sections=sections,
                             date=datetime.datetime.now(datetime.UTC).isoformat(
                                 timespec="seconds"),
                             **machine()))
    log(f"diffphong benchmark suite, level {level}, on {results['meta']['device']} "
        f"({results['meta']['cpu_count']} CPUs, {results['meta']['dtype']})")
    shared = functools.cache(lambda: _problem(lv, seed))  # sections 4 and 5 share it
    runners = {
        "render_speed": lambda: render_speed(lv, log=log),
        "gradient_cost": lambda: gradient_cost(lv, log=log),
        "recovery": lambda: recovery(lv, seed, log=log),
        "efficiency": lambda: efficiency(lv, seed, log=log, problem=shared()),
        "throughput": lambda: throughput(lv, seed, log=log, problem=shared()),
    }
    section_s = {}
    for name in sections:
        log(f"[{name}]")
        t0 = time.perf_counter()
        try:
            results[name] = runners[name]()
        except Exception as exc:  # record the failure, run the other sections
            log(traceback.format_exc())
            results[name] = dict(error=f"{type(exc).__name__}: {exc}")
        section_s[name] = time.perf_counter() - t0
        log(f"  ({section_s[name]:.1f} s)")
    results["meta"]["section_s"] = section_s
    results["meta"]["elapsed_s"] = time.perf_counter() - start
    results["targets"] = targets(results)
    results = _plain(results)
    plots = _report.write_plots(results, out_dir, log=log)
    # (--force: an earlier run's plots that this run does not make had stayed beside a
    # report that does not show them, a review)
    for name in set(_report.PLOTS.values()) - set(plots.values()):
        stale = os.path.join(out_dir, name)
        if os.path.isfile(stale):
            os.remove(stale)
            log(f"removed {stale} (an earlier run's plot, not made by this run's sections)")
    from diffphong._files import write_atomic

    # (atomically, as the image, scene and report files are: an interrupted write had
    # left a partial file)
    write_atomic(os.path.join(out_dir, "report.md"),
                 _report.report_markdown(results, plots).encode("utf-8"), overwrite=True)
    write_atomic(path, (json.dumps(_plain(results, json_ready=True), indent=1,
                                   allow_nan=False) + "\n").encode("utf-8"), overwrite=True)
    log(_report.summary(results))
    log(f"wrote {path}, {os.path.join(out_dir, 'report.md')} and {len(plots)} plots")
    return results


# ----------------------------------------------------------------------------- the CLI


def _section_list(text: str) -> list[str]:
    names = list(dict.fromkeys(s.strip() for s in text.split(",") if s.strip()))
    bad = [s for s in names if s not in SECTIONS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"--sections {text!r}: choose from "
                                         f"{', '.join(SECTIONS)}")
    return names


def add_arguments(parser) -> None:
    """The options of ``diffphong bench`` (and ``python -m benchmarks``)."""
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true",
                      help="small sizes and few problems (< 2 min on a 2-core CPU)")
    size.add_argument("--tiny", action="store_true",
                      help="the smallest level, for the test suite (~1 min)")
    parser.add_argument("--out", default="bench_out", metavar="DIR",
                        help="output directory (default bench_out)")
    parser.add_argument("--force", action="store_true",
                        help="overwrite the outputs of an earlier run in DIR")
    parser.add_argument("--sections", metavar="NAMES", type=_section_list,
                        help=f"comma-separated subset of {','.join(SECTIONS)} (default all)")
    from diffphong.cli import _seed

    parser.add_argument("--seed", type=_seed, default=0, help="seed of the random problems")


def run(args) -> int:
    """Run the suite for parsed ``args``; 0 when every section ran, else 1."""
    level = "tiny" if args.tiny else "quick" if args.quick else "full"
    results = run_suite(args.out, level=level, force=args.force, sections=args.sections,
                        seed=args.seed)
    failed = [s for s in results["meta"]["sections"] if "error" in results.get(s, {})]
    return 1 if failed else 0
