"""``diffphong demo``: render a noisy target, recover 13 parameters, report how well."""

from __future__ import annotations

import os
import time

import numpy as np

DEMO_SCENE = """
[camera]
eye = [0, 1.5, 5]
target = [0, 0.5, 0]
up = [0, 1, 0]
fov_y = 45
width = {width}
height = {height}

[render]
global_ambient = [0.05, 0.05, 0.05]

[materials.red]
ka = [0.12, 0.1, 0.1]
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
"""

FREE = [
    "materials.red.ka",
    "materials.red.kd",
    "materials.red.ks",
    "materials.red.alpha",
    "lights.0.position",
]
OUTPUTS = ("target.exr", "fit.exr", "residual.exr", "fit.png", "fit.toml", "report.json")


def run_demo(out_dir: str = "demo_out", size: int = 96, sigma: float = 0.01, seed: int = 0,
             force: bool = False, solver: str = "lm") -> int:
    from diffphong._files import check_output, check_output_dir, new_directories, remove_empty

    if not os.fspath(out_dir):  # (had written into the current directory, a review)
        raise FileNotFoundError("--out '': an empty path; give a directory")
    paths = {name: os.path.join(out_dir, name) for name in OUTPUTS}
    check_output_dir(out_dir)
    existing = [p for p in paths.values() if os.path.lexists(p)]
    if existing and not force:
        raise FileExistsError(f"{existing[0]} exists; pass --force to overwrite the demo "
                              f"outputs in {out_dir}")
    made = new_directories(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    try:
        for p in paths.values():  # (one a directory: had failed after the fit, the others
            check_output(p, overwrite=True)  # written)
        return _fit_and_write(paths, out_dir, size, sigma, seed, solver)
    except BaseException:  # (out of memory at --size 100000: the directories it made had
        # stayed, empty, a review)
        remove_empty(made)
        raise


def _fit_and_write(paths: dict, out_dir: str, size: int, sigma: float, seed: int,
                   solver: str) -> int:
    import jax.numpy as jnp

    import fitting
    from diffphong import loads_scene, render, save_image
    from fitting._plot import plot_fit

    t_start = time.perf_counter()
    truth = loads_scene(DEMO_SCENE.format(width=size, height=size), source="<demo scene>")
    clean = render(truth)
    # (waited for before reading: a failed allocation, --size 100000, had aborted the
    # process in the conversion to numpy instead of raising the out-of-memory error)
    clean = np.asarray(clean.block_until_ready())
    rng = np.random.default_rng(seed)
    target = clean + rng.normal(0.0, sigma, clean.shape)
    print(f"target: {size}x{size} render of a sphere over a plane, one point light, "
          f"Gaussian noise sigma = {sigma}")

    view = fitting.ParamView(fitting.resolve(truth, FREE))
    theta_true = np.asarray(view.extract(truth), dtype=np.float64)
    factors = rng.uniform(0.7, 1.3, theta_true.shape)
    theta0 = theta_true * factors
    init = view.inject(truth, jnp.asarray(theta0, truth.camera.eye.dtype))
    print(f"fitting {view.size} parameters ({', '.join(FREE)}) with {solver} "
          f"from a start up to 30 % off (compiling on the first run) ...")

    t0 = time.perf_counter()
    result = fitting.fit(target, init, FREE, solver=solver, sigma=sigma)
    t_fit = time.perf_counter() - t0
    fitted = np.asarray(render(result.scene))

    print()
    print(result.table(truth=view.split(theta_true)))
    print()
    theta_fit = np.concatenate([np.ravel(result.value[n]) for n in result.names])
    se = np.concatenate([np.ravel(result.stderr[n]) for n in result.names])
    known = np.isfinite(se) & (se > 0)
    z = np.abs(theta_fit - theta_true)[known] / se[known]
    print(f"status: {result.status} after {result.iterations} iterations; "
          f"fit took {t_fit:.2f} s including compilation; RMS residual / sigma = "
          f"{result.rms:.3f} (1 for a fit down to the noise)")
    # (an infinite standard error had counted as "within 2 std. errors")
    unknown = "" if known.all() else (f"; {int(np.sum(~known))} not identifiable from "
                                      f"this image (std. error infinite or 0)")
    worst = f"max |fitted - true| / std. error = {np.max(z):.2f} " if z.size else ""
    print(f"{worst}({int(np.sum(z < 2))}/{se.size} parameters within 2 std. errors"
          f"{unknown})")
    for w in result.warnings:
        print(f"warning: {w}")

    save_image(paths["target.exr"], target.astype(np.float32), overwrite=True,
               metadata={"note": "diffphong demo target (noisy)"})
    save_image(paths["fit.exr"], fitted, overwrite=True)
    save_image(paths["residual.exr"], (fitted - target).astype(np.float32), overwrite=True)
    plot_fit(target, fitted, paths["fit.png"], title=f"diffphong demo ({solver})")
    result.save_scene(paths["fit.toml"], overwrite=True)
    result.to_json(paths["report.json"], overwrite=True)
    print(f"wrote {', '.join(OUTPUTS)} to {out_dir}/ "
          f"(total {time.perf_counter() - t_start:.1f} s)")
    return 0 if result.success else 1
