"""The result of a fit: values, standard errors, diagnostics; JSON and TOML output."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any

import numpy as np

from diffphong import Scene
from diffphong._files import write_atomic
from diffphong._scene_io import shortest_floats


def _jsonable(x: Any):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, float | np.floating):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, np.integer | np.bool_):
        return x.item()
    return x


def _row(label: str, true: float | None, initial: float, fitted: float, se: float,
         why: str = "unidentifiable") -> str:
    """One row of :meth:`FitResult.table` (``true`` ``None``: no truth column; ``why``:
    what an infinite ``se`` means)."""
    tr = "" if true is None else f"{true:>10.5g}"
    se_s = f"   ({why})" if not np.isfinite(se) else f" +- {se:<10.3g}"
    return f"{label:<32}{tr}{initial:>12.5g}{fitted:>12.5g}{se_s}"


def _scalar_or_list(v: np.ndarray):
    v = np.asarray(v, dtype=float)
    return float(v[0]) if v.size == 1 else v.tolist()


@dataclasses.dataclass
class FitResult:
    """Everything a fit found. Per-parameter dicts are keyed by parameter name and hold
    natural-unit arrays (length 3 for RGB, xyz or attenuation values, 4 for a plane
    equation, 1 for scalars).

    ``stderr`` is ``inf`` for parameters in an unidentifiable direction (listed in
    ``warnings``); in JSON, non-finite numbers are written as ``null``. A scale-free
    value (a light's direction, a plane equation, free as a whole) has its length held:
    its ``stderr`` and ``covariance`` are those of a change perpendicular to it, and
    ``scale_free`` holds by name what they mean (``fitting._uncertainty.scale_free_summary``:
    the unit vector and its angle's standard error in degrees; a plane's normal and
    offset).
    """

    names: list[str]
    component_names: list[str]
    initial: dict[str, np.ndarray]
    value: dict[str, np.ndarray]
    stderr: dict[str, np.ndarray]
    covariance: np.ndarray
    correlation: np.ndarray
    singular_values: np.ndarray
    warnings: list[str]
    identifiable: bool
    status: str
    message: str
    success: bool
    iterations: int
    #: the residual sum of squares ``|r|^2`` at the solution (not ``0.5 |r|^2``), of the
    #: weighted residuals (in noise sigmas with ``sigma``)
    loss: float
    #: ``sqrt(loss / n_residuals)``: the root mean square of the weighted residuals
    rms: float
    residual_variance: float  # rss / (n - p): chi^2 / dof when the residuals are in sigmas
    #: seconds from the first solve to the last (its resumes and Poisson passes, with the
    #: host's checks between them; per item of a batch), after the input checks; the
    #: first call of a problem's shape includes the solve's compilation
    time_s: float
    solver: str
    #: with several starts: their ``losses``, the ``best``'s index, the ``std``, ``min``
    #: and ``max`` of their values by name, and ``n_at_best``, the starts whose loss is
    #: within 1e-6 of the best's or a tenth of one residual variance (1 in noise sigmas)
    starts: dict | None
    scenes: list[Scene]
    n_residuals: int
    #: profile-likelihood intervals (``fitting.profile``'s ``Profile.to_dict()`` by
    #: component), when they were asked for (the CLI's ``--profile``)
    profiles: dict = dataclasses.field(default_factory=dict)
    #: the residuals' degrees of freedom, ``n - p + g`` (``g`` scale-free values)
    dof: int = 0
    #: by name, for each scale-free value free as a whole: its unit vector (a plane's
    #: normal and offset) with standard errors, and the angle's standard error in degrees
    scale_free: dict = dataclasses.field(default_factory=dict)
    #: the options that shaped the residuals (mask, weights, noise, sigma, ...,
    #: scale_covariance) as given, which ``fitting.profile(result=...)`` compares with its
    #: own; not in the report
    preparation: dict = dataclasses.field(default_factory=dict, repr=False)
    #: the directions the data do not constrain (empty when ``identifiable``), each
    #: ``{component name: coefficient}`` in natural units, scaled as ``warnings`` prints
    #: it (its main components' largest coefficient is +-1), with every component whose
    #: ``stderr`` it makes infinite: along it the images do not change to first order;
    #: its first main component (in parameter order) positive, the directions in the order
    #: of their main components
    #: (``materials.red.kd[r]`` and ``lights.0.diffuse[r]`` both free, with no other
    #: light: one direction, along ``(kd[r], -diffuse[r])``, since the images see only
    #: their product)
    unconstrained: list[dict[str, float]] = dataclasses.field(default_factory=list)

    @property
    def scene(self) -> Scene:
        """The fitted scene (the first one, for fits over several images)."""
        return self.scenes[0]

    def table(self, truth: dict[str, np.ndarray] | None = None) -> str:
        """A plain-text table: parameter, (true), initial, fitted +- standard error.
        ``truth``: {parameter name: value}, a number standing for every component."""
        if truth is not None and not isinstance(truth, dict):
            raise TypeError(f"truth must be a dict {{parameter name: value}}, not "
                            f"{type(truth).__name__}")
        missing = [n for n in self.names if truth is not None and n not in truth]
        if missing:
            raise KeyError(f"truth has no {', '.join(missing)} (give every fitted parameter: "
                           f"{', '.join(self.names)})")
        flat = lambda d: np.concatenate([np.ravel(d[n]) for n in self.names])  # noqa: E731
        ini, val, se = flat(self.initial), flat(self.value), flat(self.stderr)
        if truth is not None:  # one number for every component, as scene files write ks = 0.5
            truth = {**truth, **{n: np.broadcast_to(truth[n], np.shape(self.value[n]))
                                 for n in self.names if np.size(truth[n]) == 1}}
        for n in self.names if truth is not None else ():
            if np.size(truth[n]) != np.size(self.value[n]):
                raise ValueError(f"truth[{n!r}] has {np.size(truth[n])} value(s); the "
                                 f"parameter has {np.size(self.value[n])}")
        tru = flat(truth) if truth is not None else None
        # (an infinite error of a value in no unconstrained direction is one scaled by an
        # undefined residual variance, dof 0: it had read "unidentifiable", a review)
        loose = {c for u in self.unconstrained for c in u}
        rows = [_row(label, None if tru is None else tru[k], ini[k], val[k], se[k],
                     "unidentifiable" if label in loose or self.dof > 0 else "undefined: 0 dof")
                for k, label in enumerate(self.component_names)]
        for name, info in self.scale_free.items():
            rows += self._scale_free_rows(name, info, truth)
        head = f"{'parameter':<32}{'true':>10}" if truth is not None else f"{'parameter':<32}"
        head += f"{'initial':>12}{'fitted':>12}    std. error"
        foot = (["(angle: degrees from the fitted direction or plane normal; its error is "
                 "the rms angle. A direction's and a plane equation's length is not "
                 "identifiable: their components' errors are of changes perpendicular to "
                 "them)"] if self.scale_free else [])
        return "\n".join([head, "-" * len(head)] + rows + foot)

    def _scale_free_rows(self, name: str, info: dict, truth) -> list[str]:
        """A scale-free value's table rows: the angle's standard error (between the true
        and the fitted direction or normal, where the truth is given), and a plane's
        offset."""
        def angle(a, b):
            a, b = np.asarray(a, float)[:3], np.asarray(b, float)[:3]
            c = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
            return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))

        plane = "offset" in info
        ini, val = self.initial[name], self.value[name]
        tru = None if truth is None else truth[name]
        # the angle rows: from the fitted direction (0 there), so the true and initial
        # columns say how far those are from it
        rows = [_row(f"{name}: angle", None if tru is None else angle(tru, val),
                     angle(ini, val), 0.0,
                     info["normal_angle_stderr_deg" if plane else "angle_stderr_deg"])]
        if plane:
            off = lambda e: float(e[3] / np.linalg.norm(e[:3]))  # noqa: E731
            rows.append(_row(f"{name}: offset", None if tru is None else off(tru), off(ini),
                             info["offset"], info["offset_stderr"]))
        return rows

    def to_dict(self) -> dict:
        # the initial and fitted values of a float32 fit are float32 numbers: written in
        # their shortest decimal forms (0.3, not 0.30000001192092896), as scene files are
        dt = self.scenes[0].camera.eye.dtype if self.scenes else np.float64

        def short(v):
            return shortest_floats(np.asarray(v, np.float64).astype(dt))

        params = {
            n: {
                "initial": _scalar_or_list(short(self.initial[n])),
                "value": _scalar_or_list(short(self.value[n])),
                "stderr": _scalar_or_list(self.stderr[n]),
            }
            for n in self.names
        }
        return _jsonable({
            "parameters": params,
            "components": self.component_names,
            "covariance": self.covariance,
            "correlation": self.correlation,
            "singular_values": self.singular_values,
            "identifiable": self.identifiable,
            "unconstrained": self.unconstrained,
            "warnings": self.warnings,
            "solver": self.solver,
            "status": self.status,
            "message": self.message,
            "success": self.success,
            "iterations": self.iterations,
            "final_loss": self.loss,
            "rms_residual": self.rms,
            "residual_variance": self.residual_variance,
            "dof": self.dof,
            "n_residuals": self.n_residuals,
            "time_s": self.time_s,
            "starts": self.starts,
            **({"profiles": self.profiles} if self.profiles else {}),
            **({"scale_free": self.scale_free} if self.scale_free else {}),
        })

    def to_json(self, path: str | os.PathLike | None = None, overwrite: bool = False) -> str:
        """The report as JSON text; written atomically to ``path`` if given."""
        text = json.dumps(self.to_dict(), indent=2)
        if path is not None:
            write_atomic(path, (text + "\n").encode("utf-8"), overwrite)
        return text

    def save_scene(self, path, overwrite: bool = False, index: int = 0) -> None:
        """Write the fitted scene as a TOML scene file (loadable as any scene), float32
        values in their shortest decimal forms (an untouched ``ka = 0.1`` stays ``0.1``;
        ``diffphong.save_scene``'s ``short_floats``). ``index``: which of the fit's
        scenes (one per target of a ``fit_multi``; an ``IndexError`` out of range)."""
        from diffphong._scene_io import save_scene

        if not -len(self.scenes) <= index < len(self.scenes):
            raise IndexError(f"index = {index}: this fit has {len(self.scenes)} scene(s)")
        save_scene(self.scenes[index], path, overwrite=overwrite, short_floats=True)

