"""The ``diffphong`` command: render, fit, synth, demo, bench."""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

from ._scene import MAX_SIZE

PROG = "diffphong"


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def _check_outputs(outputs, force: bool, inputs=()) -> None:
    """Check, before any work, every output given as ``(flag, path, extensions)``
    (``path`` None: not asked for): a supported extension (distinct for the outputs of one
    command, so no two can be one file), a place :func:`~diffphong._files.check_output`
    can write to (an existing directory; not an existing file unless ``--force``), and
    not one of the command's ``inputs``, ``(flag, path)``, even with ``--force`` (``fit
    t.png --scene s.toml -o s.toml --plot t.png --force`` had replaced its own target and
    scene: a review)."""
    from ._files import check_output

    for flag, path, extensions in outputs:
        if path is None:
            continue
        ext = os.path.splitext(path)[1].lower()
        if ext not in extensions:
            raise CLIError(f"{flag} {path}: unsupported extension {ext or '(none)'!r} "
                           f"(supported: {', '.join(sorted(extensions))})")
        for in_flag, source in inputs:
            if source is not None and _same_file(path, source):
                raise CLIError(f"{flag} {path} is the input {in_flag} {source}: an output "
                               f"never replaces an input, even with --force; give "
                               f"another name")
        try:
            check_output(path, force)
        except OSError as exc:  # (named by its path alone: the flag too, a review; and
            # without the API's keyword, "(overwrite=True)"; the system's own errors, a
            # name too long to stat, as "PATH: reason": they had read "-o [Errno 36] ...")
            text = str(exc) if exc.strerror is None else f"{path}: {exc.strerror}"
            raise CLIError(f"{flag} {text}".replace(" (overwrite=True)", "")) from None


def _same_file(a, b) -> bool:
    """Whether paths ``a`` and ``b`` are one existing file (links and ``./`` included)."""
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):  # (either missing: not one file)
        return False


def _seed(text):
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seed {text!r}: must be an integer") from None
    if not 0 <= v < 2**32:
        raise argparse.ArgumentTypeError(f"--seed {text!r}: must be in [0, 2**32)")
    return v


def _positive_int(name, most: int | str | None = None):
    """An integer >= 1 (and <= ``most``: a number, or the name of a limit in
    ``fitting._fit``, read when the flag is given)."""
    def parse(text):
        top = most
        if isinstance(top, str):
            import fitting._fit

            top = getattr(fitting._fit, top)
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} {text!r}: must be an integer") from None
        if v < 1:
            raise argparse.ArgumentTypeError(f"{name} {text!r}: must be >= 1")
        if top is not None and v > top:
            raise argparse.ArgumentTypeError(f"{name} {text!r}: must be at most {top}")
        return v

    return parse


def _positive_float(name):
    def parse(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} {text!r}: must be a number") from None
        if not 0 < v < float("inf"):
            raise argparse.ArgumentTypeError(f"{name} {text!r}: must be finite and > 0")
        return v

    return parse


# ---------------------------------------------------------------------------- render
def _add_render(sub):
    p = sub.add_parser("render", help="render a scene file to an image",
                       description="Render SCENE.toml to OUT (.exr, .pfm, .hdr: linear "
                       "float; .png, .tif, .tiff: sRGB-encoded, 8- or 16-bit; .jpg, .jpeg: "
                       "sRGB-encoded, 8-bit).")
    p.add_argument("scene", metavar="SCENE.toml")
    p.add_argument("-o", "--output", required=True, metavar="OUT")
    p.add_argument("--samples", type=_positive_int("--samples", MAX_SIZE),
                   help="s x s supersampling (overrides [render] samples)")
    p.add_argument("--shadows", action="store_true", help="turn hard shadows on")
    p.add_argument("--model", choices=("phong", "blinn-phong"), help="reflection model")
    p.add_argument("--bits", type=int, choices=(8, 16), help="bit depth of PNG/TIFF output")
    p.add_argument("--half", action="store_true", help="write EXR as half floats")
    p.add_argument("--force", action="store_true", help="overwrite OUT if it exists")
    p.set_defaults(func=_cmd_render)


def _cmd_render(args) -> int:
    import numpy as np

    from ._image_io import (
        SUPPORTED_EXTENSIONS,
        format_problem,
        half_overflow,
        path_problem,
        printable_path,
        save_image,
    )
    from ._render import render
    from ._scene_io import dumps_scene, load_scene

    _check_outputs([("-o", args.output, SUPPORTED_EXTENSIONS)], args.force,
                   [("SCENE", args.scene)])
    problem = format_problem(os.path.splitext(args.output)[1].lower(), args.bits, args.half,
                             bits_name="--bits ", half_name="--half")
    problem = problem or path_problem(args.output)  # (before the render, not after)
    if problem:
        raise CLIError(f"-o {printable_path(args.output)}: {problem}")
    scene = load_scene(args.scene)
    changes = {}
    if args.samples:
        changes["samples"] = args.samples
    if args.shadows:
        changes["shadows"] = True
    if args.model:
        changes["model"] = args.model
    if changes:
        scene = scene.replace_options(**changes)
    t0 = time.perf_counter()
    image = render(scene)
    image.block_until_ready()
    dt = time.perf_counter() - t0
    bad = int((~np.isfinite(np.asarray(image))).any(axis=-1).sum())
    if bad:
        import jax.numpy as jnp

        dtype = jnp.result_type(float)
        raise CLIError(f"{args.scene}: the render has {bad} non-finite pixel(s) (NaN or "
                       f"inf) of {image.shape[0] * image.shape[1]}: with clamp = false the "
                       f"scene's values (emission, light colours, global ambient) can "
                       f"overflow {dtype.name}; nothing written")
    over = half_overflow(image) if args.half else None
    if over:  # (save_image's message names its keyword, half=False; a review)
        raise CLIError(f"-o {args.output}: {over}; drop --half to save float32; nothing "
                       f"written")
    o = scene.options
    settings = (f"model={o.model} samples={o.samples} shadows={o.shadows} clamp={o.clamp} "
                f"ambient_attenuation={o.ambient_attenuation}")
    save_image(args.output, image, bits=args.bits, half=args.half, overwrite=args.force,
               metadata={"scene": dumps_scene(scene), "render": settings,
                         # (a name's undecodable bytes as U+FFFD: header text is UTF-8)
                         "source": os.fsencode(os.path.abspath(args.scene)).decode(
                             "utf-8", "replace")})
    h, w = image.shape[:2]
    print(f"wrote {args.output} ({w}x{h}, {settings}; {dt:.2f} s incl. compilation)")
    return 0


# ---------------------------------------------------------------------------- fit
class _TargetInOrder(argparse.Action):
    """The positional target joins ``--target``'s list where it stands, so that targets
    pair with ``--scene`` files in the order given (it had always been the first target:
    ``--target b.exr --scene b.toml a.exr --scene a.toml`` fitted a.exr from b.toml, a
    review)."""

    def __call__(self, parser, namespace, values, option_string=None):
        if values is not None:
            namespace.targets = [*(namespace.targets or []), values]


def _add_fit(sub):
    p = sub.add_parser(
        "fit", help="fit scene parameters to target image(s)",
        description="Recover the parameters named by --free from TARGET, starting from the "
        "scene INIT.toml. Several images with shared parameters: repeat --target T "
        "--scene S pairs (targets, TARGET_IMAGE among them, pair with --scene files in the "
        "order given).")
    p.add_argument("target", nargs="?", metavar="TARGET_IMAGE", action=_TargetInOrder)
    p.add_argument("--target", dest="targets", action="append", default=[],
                   metavar="T", help="another target image; targets (TARGET_IMAGE or "
                   "--target) and --scene files pair in the order given: the k-th target "
                   "with the k-th --scene")
    p.add_argument("--scene", dest="scenes", action="append", default=[], required=True,
                   metavar="INIT.toml", help="initial scene (one per target)")
    p.add_argument("--free", required=True, action="append", metavar="NAMES",
                   help="comma-separated parameter names or prefixes, e.g. "
                   "materials.red.kd,lights.0.position (repeated: all of them)")
    p.add_argument("-o", "--output", required=True, metavar="FIT.toml",
                   help="the initial scene with the fitted values (several targets: FIT.toml "
                   "for the first, FIT.1.toml, ... for the others)")
    p.add_argument("--report", metavar="REPORT.json")
    p.add_argument("--plot", metavar="FIT.png", help="target, fit and residual side by side "
                   "(several targets: FIT.png, FIT.1.png, ...)")
    p.add_argument("--solver", default="lm", choices=("lm", "gn", "dogleg", "bfgs", "adam"))
    p.add_argument("--starts", type=_positive_int("--starts", "MAX_STARTS"), default=1,
                   help="number of starts (the first is the initial scene; others random "
                   "within bounds)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the random starts")
    p.add_argument("--mask", metavar="M.png", help="pixels to fit (white) and ignore (black)")
    p.add_argument("--noise", default="gaussian", choices=("gaussian", "poisson", "none"),
                   help="gaussian (default): weights 1 / --sigma, or without --sigma "
                        "unweighted with the errors scaled by the residuals; poisson: "
                        "weights 1 / sqrt(prediction) (shot noise, unit gain), the errors "
                        "scaled by the residuals (the gain is not assumed); none: "
                        "unweighted least squares, the errors scaled by the residuals "
                        "(gaussian without --sigma)")
    p.add_argument("--sigma", type=_positive_float("--sigma"),
                   help="known Gaussian noise standard deviation")
    p.add_argument("--sensor", dest="sensors", action="append", default=[],
                   metavar="NOISE.json",
                   help="weight by the sensor model of a diffphong synth sample's noise "
                   "record (per-value 1/sigma from the model's predictions, no rescaling; "
                   "the target is divided by its exposure); one for every target or one "
                   "per target, in order")
    p.add_argument("--saturation-aware", action="store_true",
                   help="treat pixels at the clip value as censored (render unclamped)")
    p.add_argument("--space", default="linear", choices=("linear", "srgb"),
                   help="compare linear values or sRGB-encoded values")
    p.add_argument("--nan", default="error", choices=("error", "mask"),
                   help="what to do with NaN/inf target pixels")
    p.add_argument("--max-steps", type=_positive_int("--max-steps", "MAX_STEPS"))
    p.add_argument("--profile", metavar="NAMES",
                   help="profile-likelihood intervals of these free components or "
                   "parameters (comma-separated; 'all': every free component but those of a "
                   "direction or plane equation free as a whole, whose profiles are flat), "
                   "printed and added to the report")
    p.add_argument("--level", type=_level, default=0.95,
                   help="confidence level of the --profile intervals (default 0.95)")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.set_defaults(func=_cmd_fit)


def _named_targets(message: str, targets: list[str]) -> str:
    """A fit's error about its target (``target image ...``, ``targets[k]: ...``) with
    the target's file named."""
    import re

    m = re.match(r"targets\[(\d+)\]: (.*)", message, re.S)
    if m and int(m[1]) < len(targets):
        return f"{targets[int(m[1])]}: {m[2]}"
    if len(targets) == 1 and message.startswith("target image"):
        return f"{targets[0]}: {message}"
    return message


def _level(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not 0 < v < 1:
        raise argparse.ArgumentTypeError(f"--level {text!r}: must be a number in (0, 1)")
    return v


def _profile_table(profiles, level: float) -> str:
    """The --profile intervals beside the symmetric (Wald) ones."""
    def end(x, at_bound):
        return "not reached" if math.isnan(x) else f"{x:.5g}" + (" (bound)" if at_bound else "")

    z = math.sqrt(next(iter(profiles.values())).threshold)
    head = f"{'component':<32}{'fitted':>12}  {f'fitted +- {z:.3g} stderr':<26}profile"
    rows = [f"profile-likelihood intervals at {level:.3g}:", head, "-" * (len(head) + 20)]
    for name, p in profiles.items():
        lo, hi = p.wald
        rows.append(f"{name:<32}{p.estimate:>12.5g}  {f'[{lo:.5g}, {hi:.5g}]':<26}"
                    f"[{end(p.lower, p.lower_at_bound)}, {end(p.upper, p.upper_at_bound)}]")
    return "\n".join(rows)


def _cmd_fit(args) -> int:
    import numpy as np

    import fitting

    from ._image_io import load_image
    from ._render import render
    from ._scene_io import load_scene

    # (a repeated --free had kept only the last)
    args.free = ",".join(args.free)
    targets = list(args.targets)  # (the positional one among them, in order)
    if not targets:
        raise CLIError("no target image: give TARGET_IMAGE or --target T")
    if args.sigma is not None and args.noise != "gaussian":
        raise CLIError(f"--sigma {args.sigma:g} is a Gaussian noise level: it does not go "
                       f"with --noise {args.noise}")
    if len(targets) != len(args.scenes):
        raise CLIError(f"{len(targets)} target image(s) but {len(args.scenes)} --scene "
                       f"file(s): give one --scene per target")
    # one fitted scene (and plot) per target: -o FIT.toml, FIT.1.toml, ...
    outputs = _numbered(args.output, len(targets))
    plots = _numbered(args.plot, len(targets)) if args.plot else [None]
    _check_outputs([("-o", o, (".toml",)) for o in outputs]
                   + [("--report", args.report, (".json",))]
                   + [("--plot", p, _plot_extensions() if p else ()) for p in plots],
                   args.force,
                   [("target", t) for t in targets] + [("--scene", s) for s in args.scenes]
                   + [("--mask", args.mask)] + [("--sensor", s) for s in args.sensors])
    images = [load_image(t) for t in targets]
    scenes = [load_scene(s) for s in args.scenes]
    for target, image, scene, path in zip(targets, images, scenes, args.scenes):
        cam = scene.camera
        if image.shape[:2] != (cam.height, cam.width):
            raise CLIError(f"{target} is {image.shape[1]}x{image.shape[0]} pixels, but "
                           f"{path} renders {cam.width}x{cam.height} ([camera] width and "
                           f"height): give a scene of the target's size")
    mask = args.mask
    if mask is not None:  # read once, its errors named by the flag (a fresh-user review:
        from fitting._fit import _load_mask  # "mask = 'm.png': m.png: file does not exist")

        try:
            mask = _load_mask(mask, images[0].shape)
        except fitting.FitError as exc:  # "mask PATH: ..."
            raise CLIError(f"--{exc}") from None
    for target, image, scene, path in zip(targets, images, scenes, args.scenes):
        note = _settings_mismatch(target, image, scene, path, args.saturation_aware,
                                  args.space, mask)
        if note:
            print(f"warning: {note}", file=sys.stderr)
    opts = dict(solver=args.solver, starts=args.starts, seed=args.seed, mask=mask,
                noise=args.noise, sigma=args.sigma, saturation_aware=args.saturation_aware,
                space=args.space, nan_policy=args.nan, max_steps=args.max_steps)
    if args.sigma is not None:
        opts["scale_covariance"] = False
    if args.sensors:
        if args.space != "linear":
            raise CLIError(f"--sensor gives the noise of linear values: it does not go with "
                           f"--space {args.space} (whose residuals are sRGB-encoded)")
        images, opts["variance"] = _sensor_inputs(args, images)
        opts["scale_covariance"] = False
    profiled = None
    if args.profile is not None:
        from fitting._profile import check

        asked = [n.strip() for n in args.profile.split(",") if n.strip()]
        if not asked:
            raise CLIError(f"--profile {args.profile!r}: give component or parameter names, "
                           f"or all")
        asked = None if asked == ["all"] else asked
        profiled = check(scenes, args.free, asked, level=args.level, **opts)
        if not profiled:  # (only 'all' can come back empty)
            raise CLIError("--profile all: every free value is a direction or plane equation "
                           "free as a whole, whose components have flat profiles (their "
                           "lengths are not identifiable); the fit's table gives their "
                           "angles' standard errors: leave out --profile")
    # (on stdout, before the table: on stderr it had made an error that follows, an
    # unknown --free name, two lines there; a fresh-user review)
    print(f"fitting {args.free} to {len(images)} image(s) with {args.solver} ...")
    try:
        if len(images) == 1:
            result = fitting.fit(images[0], scenes[0], args.free, **opts)
        else:
            result = fitting.fit_multi(images, scenes, args.free, **opts)
    except fitting.FitError as exc:
        msg = _named_targets(str(exc), targets)
        if args.mask and msg.startswith("every pixel is masked out"):
            # (the mask is a file here: name it, a review)
            msg += f" (--mask {args.mask}{', --nan mask' if args.nan == 'mask' else ''})"
        raise CLIError(msg) from None
    print(result.table())
    absolute = " (in noise sigmas: ~1 when the noise model fits)" \
        if opts.get("scale_covariance") is False else ""
    print(f"status: {result.status} ({result.message}); iterations {result.iterations}; "
          f"final loss {result.loss:.6g}; RMS residual {result.rms:.4g}{absolute}; "
          f"{result.time_s:.2f} s")
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if profiled:
        print(f"profiling {len(profiled)} component(s) ...")  # (stdout, as the fit's own line)
        many = len(images) > 1
        # (--sensor: profiled with the weights held at the fit's predictions)
        profiles = fitting.profile(images if many else images[0], scenes if many else scenes[0],
                                   args.free, profiled, result=result, level=args.level, **opts)
        result.profiles = {k: p.to_dict() for k, p in profiles.items()}
        print(_profile_table(profiles, args.level))
        for p in profiles.values():
            for w in p.warnings:
                print(f"warning: {w}", file=sys.stderr)
    for k, out in enumerate(outputs):
        result.save_scene(out, overwrite=args.force, index=k)
    written = list(outputs)
    if args.report:
        result.to_json(args.report, overwrite=args.force)
        written.append(args.report)
    if args.plot:
        from fitting._plot import plot_fit

        for k, (image, plot) in enumerate(zip(images, plots)):
            fitted = np.asarray(render(result.scenes[k]))
            where = f", {targets[k]}" if len(images) > 1 else ""
            plot_fit(image, fitted, plot, title=f"{args.free} ({args.solver}{where})",
                     overwrite=args.force)
            written.append(plot)
    print(f"wrote {', '.join(written)}")
    return 0 if result.success else 1


def _numbered(path: str, n: int) -> list[str]:
    """``path`` and, for ``n > 1``, ``stem.1.ext`` ... ``stem.{n-1}.ext`` beside it."""
    stem, ext = os.path.splitext(path)
    return [path] + [f"{stem}.{k}{ext}" for k in range(1, n)]


def _plot_extensions() -> tuple[str, ...]:
    """The file types matplotlib can write, as extensions (``.png``, ``.pdf``, ...):
    ``.pgf`` only where its LaTeX is installed (without, it had passed this check and
    failed with a traceback after the fit, its other outputs written)."""
    import shutil

    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    types = FigureCanvasAgg(Figure()).get_supported_filetypes()
    latex = shutil.which(matplotlib.rcParams["pgf.texsystem"]) is not None
    return tuple(f".{e}" for e in types if e != "pgf" or latex)


#: The render switches a fit cannot change (static options of the scene).
RENDER_SWITCHES = ("model", "samples", "shadows", "clamp", "ambient_attenuation")


def _settings_mismatch(target, image, scene, scene_path, saturation_aware=False,
                       space="linear", mask=None) -> str | None:
    """A warning when the target was made with other render switches than the scene the
    fit renders; ``None`` otherwise.

    The switches are read from ``target``'s header, where it holds the scene it was
    rendered from (as ``diffphong render`` writes it). The fit always renders with its own
    scene's switches, and a target rendered with other ones (Blinn-Phong, supersampling,
    shadows) is then fitted by a different model without any error: the fitted values
    come out biased.

    ``clamp`` is compared as the target's values are. An integer file (PNG, TIFF, JPEG)
    is clipped at 1 by its format whatever its render's clamp (a PNG of a ``clamp =
    false`` render is a clamped image): its header's clamp is not compared, and where it
    holds values at exactly 1 in the pixels the fit compares (``mask``), header or not,
    an unclamped fit is warned about. Integer or float is read from the file's pixel
    format (a TIFF may hold floats). A
    saturation-aware fit compares clipped values as censored, which suits targets clamped
    or not, so ``clamp`` is not compared there, nor in an sRGB comparison (``space``),
    which clips the render to [0, 1].
    """
    import numpy as np

    from fitting._fit import _load_mask

    from ._image_io import load_metadata, stores_integers
    from ._scene_io import loads_scene

    ext = os.path.splitext(str(target))[1].lower()
    integers = stores_integers(target)
    used = _load_mask(mask, np.shape(image))  # (the masked-out pixels are not compared)
    n_clipped = int(np.sum(np.asarray(image)[used] == 1.0)) if integers else 0
    recorded = None
    text = load_metadata(target).get("scene")
    if text is not None:
        try:
            recorded = loads_scene(text, source=f"{target} header").options
        except ValueError:  # not a scene this version reads: nothing to compare
            recorded = None
    opts = scene.options
    compares_clamp = not saturation_aware and space == "linear"
    clamp_also = compares_clamp and not integers
    keys = [] if recorded is None else [
        k for k in RENDER_SWITCHES
        if (k != "clamp" or clamp_also) and getattr(recorded, k) != getattr(opts, k)]
    notes = []
    if keys:
        def said(options):
            return ", ".join(f"{k}={getattr(options, k)}" for k in keys)

        notes.append(f"{target} was rendered with {said(recorded)} (its header), but the "
                     f"fit renders {scene_path} with {said(opts)}")
    if n_clipped and not opts.clamp and compares_clamp:
        notes.append(f"{target} holds {n_clipped} value(s) clipped at 1 by its {ext} "
                     f"format, but the fit renders {scene_path} with clamp=False and "
                     f"compares them unclipped (set clamp = true, or use "
                     f"--saturation-aware)")
    if not notes:
        return None
    return f"{'; '.join(notes)}; set [render] in {scene_path} to fit the same model"


def _sensor_inputs(args, images):
    """Targets divided by their exposure and their noise variance functions (the fit's
    option ``variance``: weights from the model's predictions), from --sensor files."""
    import json

    from data_synth import ConfigError, SensorModel

    if args.sigma is not None or args.noise != "gaussian":
        raise CLIError("--sensor sets the noise model: drop --noise and --sigma")
    if len(args.sensors) not in (1, len(images)):
        raise CLIError(f"{len(args.sensors)} --sensor files for {len(images)} target(s): "
                       f"give one for all or one per target")
    files = args.sensors * len(images) if len(args.sensors) == 1 else args.sensors
    targets, variances = [], []
    for path, image in zip(files, images):
        try:
            with open(path, encoding="utf-8-sig") as f:  # (a byte-order mark skipped)
                record = json.load(f)
            if not isinstance(record, dict):
                raise ValueError("not a JSON object")
            sensor = SensorModel.from_record(record)
            target, _ = sensor.fit_inputs(image)  # (also refuses a sensor without noise)
        except FileNotFoundError:
            raise CLIError(f"--sensor {path}: no such file") from None
        except IsADirectoryError:
            raise CLIError(f"--sensor {path}: is a directory") from None
        except OSError as exc:
            raise CLIError(f"--sensor {path}: cannot read: {exc.strerror}") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:  # (the parser's words)
            raise CLIError(f"--sensor {path}: not a JSON noise record (a synthetic "
                           f"dataset's NNNNN_noise.json): {exc}") from None
        except (ValueError, ConfigError) as exc:
            raise CLIError(f"--sensor {path}: {exc}") from None
        except RecursionError:
            raise CLIError(f"--sensor {path}: JSON nested too deeply to read") from None
        targets.append(target)
        variances.append(sensor.target_variance)
    return targets, (variances[0] if len(variances) == 1 else variances)


# ---------------------------------------------------------------------------- synth
def _add_synth(sub):
    from data_synth._cli import add_arguments

    p = sub.add_parser("synth", help="write a synthetic dataset",
                       description="Render a reproducible synthetic dataset with ground "
                       "truth and sensor noise.")
    add_arguments(p)
    p.set_defaults(func=_cmd_synth)


def _cmd_synth(args) -> int:
    from data_synth._cli import run

    return run(args)


# ---------------------------------------------------------------------------- demo
def _add_demo(sub):
    p = sub.add_parser("demo", help="the main job: recover 13 parameters from a noisy image",
                       description="Render a noisy target, fit ka, kd, ks (RGB), alpha and "
                       "the light position from a perturbed start, print true / initial / "
                       "fitted +- std. error and write target, fit and residual images (EXR), "
                       "a side-by-side PNG, the fitted scene (fit.toml) and a JSON report.")
    p.add_argument("--out", default="demo_out", metavar="DIR",
                   help="output directory (default demo_out)")
    p.add_argument("--size", type=_positive_int("--size"), default=96,
                   help="image width and height in pixels (default 96)")
    p.add_argument("--sigma", type=_positive_float("--sigma"), default=0.01,
                   help="Gaussian noise level of the target (default 0.01)")
    p.add_argument("--seed", type=_seed, default=0,
                   help="seed of the noise and the perturbed start (default 0)")
    p.add_argument("--solver", default="lm", choices=("lm", "gn", "dogleg", "bfgs", "adam"),
                   help="solver (default lm)")
    p.add_argument("--force", action="store_true", help="overwrite earlier demo outputs")
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args) -> int:
    from ._demo import run_demo

    return run_demo(args.out, size=args.size, sigma=args.sigma, seed=args.seed,
                    force=args.force, solver=args.solver)


# ---------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description="Differentiable Phong rendering "
                                     "and material fitting.")
    parser.add_argument("--x64", action="store_true", help="compute in float64")
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_render(sub)
    _add_fit(sub)
    _add_synth(sub)
    _add_demo(sub)
    try:
        from benchmarks.suite import add_arguments as bench_args
    except ImportError:
        bench_args = None
    if bench_args is not None:
        p = sub.add_parser("bench", help="run the benchmark suite and write its report",
                           description="Run the speed and recovery-accuracy benchmarks "
                           "against their baselines (measured in the same run) and write "
                           "results.json, report.md and plots to --out.")
        bench_args(p)
        p.set_defaults(func=_cmd_bench)
    for p in sub.choices.values():  # after the command too (it had been "unrecognized
        # arguments: --x64" there, a fresh-user review); absent, the top level's value
        p.add_argument("--x64", action="store_true", default=argparse.SUPPRESS,
                       help="compute in float64 (as diffphong --x64 COMMAND)")
    parser.commands = sub.choices  # (main: a command's own usage for its stray arguments)
    return parser


def _cmd_bench(args) -> int:
    from benchmarks.suite import run

    return run(args)


def _version() -> str:
    from . import __version__

    return f"diffphong {__version__}"


#: Functions that the interpreter calls from inside whatever code runs (garbage-collector
#: callbacks): a KeyboardInterrupt raised there is printed as "Exception ignored in ..."
#: with a traceback and lost, and the command ran on to the end, writing its outputs.
_UNINTERRUPTIBLE = frozenset({"_xla_gc_callback", "__del__"})


def _on_sigint(signum, frame) -> None:
    """Ctrl-C as a KeyboardInterrupt, delivered again a moment later where it would land
    in a garbage-collector callback (JAX registers one), which would swallow it."""
    if frame is not None and frame.f_code.co_name in _UNINTERRUPTIBLE:
        import threading

        timer = threading.Timer(0.02, os.kill, (os.getpid(), signum))
        timer.daemon = True
        timer.start()
        _REDELIVERY.append(timer)
        return
    raise KeyboardInterrupt


#: The re-deliveries :func:`_on_sigint` has started (timers).
_REDELIVERY: list = []


def _cancel_redelivery() -> bool:
    """Cancel the re-deliveries not yet made; whether there was one: a command that
    ended within their 20 ms had left the signal to arrive after ``main`` restored the
    previous handler, a KeyboardInterrupt in the caller (a review)."""
    pending = False
    for timer in _REDELIVERY:
        if timer.is_alive():
            timer.cancel()
            pending = True
    _REDELIVERY.clear()
    return pending


def main(argv: list[str] | None = None) -> int:
    """The command; ``argv`` None: the program itself (``sys.argv``), which on Ctrl-C ends
    at once with status 130, skipping the interpreter's shutdown (run while XLA's threads
    still held an interrupted computation, it had crashed: "Segmentation fault", -11)."""
    import signal
    import threading

    previous = signal.getsignal(signal.SIGINT)
    # (not where SIGINT is ignored or handled by a caller, nor off the main thread)
    ours = (previous is signal.default_int_handler
            and threading.current_thread() is threading.main_thread())
    try:
        if ours:
            signal.signal(signal.SIGINT, _on_sigint)
        try:
            code = _main(argv)
        finally:
            pending = _cancel_redelivery()
        if pending:  # (interrupted, and the command ended before the signal came again)
            raise KeyboardInterrupt
    except KeyboardInterrupt:  # (also while the parser's and the commands' modules
        # load, a few seconds: that had been a traceback)
        print(f"{PROG}{_command_of(argv)}: interrupted", file=sys.stderr)
        code = 130
    finally:
        if ours:
            signal.signal(signal.SIGINT, previous)
    if code == 130 and argv is None:  # (also synth's own handling of the interrupt,
        # which returns 130: it had crashed at shutdown as well, a review)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    return code


def _command_of(argv) -> str:
    """`` COMMAND`` as given in ``argv`` (or ``sys.argv``), '' if none is yet known."""
    words = sys.argv[1:] if argv is None else argv
    name = next((w for w in words if not w.startswith("-")), None)
    return f" {name}" if name in ("render", "fit", "synth", "demo", "bench") else ""


def _main(argv) -> int:
    parser = build_parser()
    args, stray = parser.parse_known_args(argv)
    if stray:  # (the top level's usage had been printed for a command's unknown flag)
        parser.commands[args.command].error(f"unrecognized arguments: {' '.join(stray)}")
    if args.x64:
        import jax

        jax.config.update("jax_enable_x64", True)
    from jax.errors import JaxRuntimeError

    from fitting import FitError

    from ._image_io import ImageIOError
    from ._scene_io import SceneError

    try:
        return int(args.func(args) or 0)
    except (CLIError, SceneError, ImageIOError, FitError, OSError) as exc:
        # OSError: the file checks' FileExistsError, IsADirectoryError, FileNotFoundError
        # (which name the path), and a PermissionError or full disk while writing.
        print(f"{PROG} {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except JaxRuntimeError as exc:
        # (an allocation that fails where a result is read, as synth's np.asarray of a
        # batch is, comes as "INTERNAL: ... Out of memory allocating": it had been a traceback)
        if "RESOURCE_EXHAUSTED" not in str(exc) and "Out of memory" not in str(exc):
            raise
        first = str(exc).strip().splitlines()[0]
        print(f"{PROG} {args.command}: error: out of memory ({first}); try a smaller "
              "image, fewer samples or fewer objects", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
