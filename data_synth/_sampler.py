"""Random scenes of spheres over a floor, drawn from the priors of a :class:`SynthConfig`.

Seeding: the dataset seed makes the root key ``jax.random.key(seed)``; sample ``i`` uses
``k_i = fold_in(root, i)``, so sample ``i`` is the same whatever the number of samples.
Its scene is drawn from ``fold_in(k_i, 0)`` and its sensor noise from ``fold_in(k_i, 1)``.
The draws themselves are made on the host by a NumPy ``PCG64`` generator seeded with the
key's data (rejection sampling of sphere positions is a host loop), so they are identical
on every platform and in both JAX float modes.

Every sampled value is rounded to float32 before the scene is built (the dataset is
rendered in float32), and the constraints are checked on the rounded values: spheres keep
``min_gap`` between their surfaces and never cut the floor (``center.y - radius >=
plane.height``). A scene whose eye or point / spot light lies inside a sphere or at or
below the floor (an image of a sphere's inside, or black) is drawn again from where the
generator stands, up to :data:`SCENE_DRAWS` times (so a configuration that cannot produce
such scenes draws exactly what it drew before this rule).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from diffphong._colour import hsv_to_rgb
from diffphong._scene import Camera, Lights, Materials, Planes, RenderOptions, Scene, Spheres, shown

from ._config import LightPrior, SynthConfig
from ._errors import ConfigError, integer_at_least
from ._noise import host_rng

#: Attempts at placing one sphere before the layout is started again, and layouts tried.
_TRIES_PER_SPHERE = 500
_LAYOUTS = 40

FLOOR_MATERIAL = "floor"


def sphere_material_name(i: int) -> str:
    """The material name of sphere ``i`` (``"m0"``, ``"m1"``, ...)."""
    return f"m{i}"


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or not 0 <= seed < 2**32:
        raise ConfigError(f"seed = {shown(seed)}: must be an integer in [0, 2**32)")
    return int(seed)


@jax.jit
def _fold(root_data, indices):
    root = jax.random.wrap_key_data(root_data)

    def one(i):
        k = jax.random.fold_in(root, i)
        parts = [jax.random.key_data(jax.random.fold_in(k, j)) for j in (0, 1)]
        return jnp.stack(parts)

    return jax.vmap(one)(indices)


def sample_keys(seed: int, indices: Sequence[int]) -> np.ndarray:
    """Key data ``(len(indices), 2, 2)`` uint32: ``[:, 0]`` scene keys, ``[:, 1]`` noise keys."""
    seed = _check_seed(seed)
    given = np.asarray(list(indices))
    if given.size and not (np.issubdtype(given.dtype, np.integer)
                           or (np.issubdtype(given.dtype, np.floating)
                               and np.all(np.mod(given, 1) == 0))):
        raise ValueError(f"sample indices must be integers, got {given.ravel()[:4].tolist()}"
                         f"{' ...' if given.size > 4 else ''}")  # (1.7 had been sample 1)
    idx = given.astype(np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= 2**32):
        raise ValueError(f"sample indices must lie in [0, 2**32), got {idx.min()}..{idx.max()}")
    if idx.size == 0:
        return np.zeros((0, 2, 2), np.uint32)
    root = jax.random.key_data(jax.random.key(seed))
    size = max(64, 1 << int(idx.size - 1).bit_length())  # few distinct shapes to compile
    padded = np.zeros(size, np.uint32)
    padded[: idx.size] = idx
    return np.asarray(_fold(root, jnp.asarray(padded)))[: idx.size]


def _f32(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64).astype(np.float32)


def _unit(v) -> np.ndarray:
    """``v / |v|``; a non-zero ``v`` whose squared length under- or overflows is first
    divided by its largest component (``[1e-300, 0, 0]`` had given NaN directions), as the
    renderer does, and every other ``v`` is divided as before (same datasets)."""
    v = np.asarray(v, dtype=np.float64)
    with np.errstate(over="ignore", under="ignore"):
        norm = np.linalg.norm(v)
    if not 1e-150 < norm < 1e150:
        v = v / np.max(np.abs(v))
        norm = np.linalg.norm(v)
    return v / norm


def _in_cone(axis, half_angle_deg: float, rng: np.random.Generator) -> np.ndarray:
    """A direction uniform on the spherical cap of half-angle ``half_angle_deg`` about ``axis``."""
    a = _unit(axis)
    u1, u2 = rng.random(2)
    cos_t = 1.0 - u1 * (1.0 - math.cos(math.radians(half_angle_deg)))
    sin_t = math.sqrt(max(0.0, 1.0 - cos_t * cos_t))
    phi = 2.0 * math.pi * u2
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = _unit(np.cross(a, helper))
    b2 = np.cross(a, b1)
    return cos_t * a + sin_t * (math.cos(phi) * b1 + math.sin(phi) * b2)


def _place_spheres(config: SynthConfig, rng: np.random.Generator):
    """Rejection-sample ``count`` non-intersecting spheres resting on/over the floor."""
    sc = config.spheres
    floor = max(config.plane.height, float(_f32(config.plane.height)))
    for _ in range(_LAYOUTS):
        centers: list[np.ndarray] = []
        radii: list[float] = []
        fails = 0
        while len(centers) < sc.count and fails < _TRIES_PER_SPHERE:
            r = _f32(rng.uniform(*sc.radius))
            x, z = rng.uniform(*sc.x), rng.uniform(*sc.z)
            lift = rng.uniform(*sc.lift)
            y = _f32(floor + float(r) + lift)
            while float(y) - float(r) < floor:  # float32 rounding must not sink the sphere
                y = np.nextafter(y, np.float32(np.inf))
            c = _f32([x, float(y), z])
            c64, r64 = c.astype(np.float64), float(r)
            if all(
                np.linalg.norm(c64 - cj) >= r64 + rj + sc.min_gap for cj, rj in zip(centers, radii)
            ):
                centers.append(c64)
                radii.append(r64)
                fails = 0
            else:
                fails += 1
        if len(centers) == sc.count:
            # In a random order: placed one after another, the later spheres are those that
            # fit beside the earlier ones, so that sphere i's radius had depended on i (with
            # 6 spheres of radius [0.25, 0.6], sphere 5's mean was 0.373 against sphere
            # 0's 0.425, a review); shuffled, every sphere (and material m<i>) is drawn
            # alike. One sphere consumes no draw (its datasets are as before)
            order = rng.permutation(sc.count)
            return _f32(centers)[order], _f32(radii)[order]
    raise ConfigError(
        f"spheres: could not place {sc.count} spheres of radius {list(sc.radius)} with "
        f"min_gap {sc.min_gap} in x {list(sc.x)}, z {list(sc.z)}; widen spheres.x / "
        "spheres.z, shrink spheres.radius or lower spheres.count"
    )


def _sample_light(prior: LightPrior, aim_default, rng: np.random.Generator) -> dict:
    """One light's fields (float64; rounded later) in a fixed order of draws."""
    colour = np.asarray(prior.colour)
    out = dict(
        position=np.zeros(3),
        direction=np.zeros(3),
        ambient=np.zeros(3),
        diffuse=np.zeros(3),
        specular=np.zeros(3),
        attenuation=np.asarray(prior.attenuation),
        cutoff=90.0,
        exponent=0.0,
        smooth=0.0,
    )
    if prior.kind in ("point", "spot"):
        out["position"] = rng.uniform(prior.position_min, prior.position_max)
    if prior.kind == "directional":
        out["direction"] = _in_cone(prior.direction, prior.cone, rng)
    if prior.kind == "spot":
        aim = np.asarray(prior.aim if prior.aim is not None else aim_default)
        axis = aim - out["position"]
        if not np.any(axis):
            axis = np.array([0.0, -1.0, 0.0])
        out["direction"] = _in_cone(axis, prior.cone, rng)
        out["cutoff"] = rng.uniform(*prior.cutoff)
        out["exponent"] = rng.uniform(*prior.exponent)
        out["smooth"] = prior.smooth
    intensity = rng.uniform(*prior.intensity)
    if prior.kind == "ambient":
        out["ambient"] = intensity * colour
    else:
        out["diffuse"] = out["specular"] = intensity * colour
        out["ambient"] = rng.uniform(*prior.ambient) * colour
    return out


@functools.lru_cache(maxsize=16)
def _template(config: SynthConfig):
    """The static structure of ``config``'s scenes: a treedef and the dotted leaf paths."""
    n, img = config.spheres.count, config.image
    kinds = tuple(p.kind for p in config.lights)
    scene = Scene(
        Camera([0, 0, 1], [0, 0, 0], [0, 1, 0], 45, img.width, img.height),
        Materials(0.0, 0.0, 0.0, 1.0, 0.0, _material_names(n)),
        Spheres(np.zeros((n, 3)), np.ones(n), tuple(range(n))),
        Planes([[0.0, 1.0, 0.0, 0.0]], (n,)),
        Lights(kinds),
        RenderOptions(model=img.model, clamp=img.clamp, shadows=img.shadows, samples=img.samples),
    )
    leaves, treedef = jax.tree_util.tree_flatten_with_path(scene)
    return treedef, tuple(jax.tree_util.keystr(path)[1:] for path, _ in leaves)


def _material_names(n: int) -> tuple[str, ...]:
    return tuple(sphere_material_name(i) for i in range(n)) + (FLOOR_MATERIAL,)


def _sample_leaves(config: SynthConfig, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Every float leaf of one scene, by dotted path, in a fixed order of draws."""
    cam, img, pl, mp = config.camera, config.image, config.plane, config.materials
    v: dict[str, np.ndarray] = {}
    v["camera.eye"] = np.asarray(cam.eye) + rng.uniform(-1.0, 1.0, 3) * np.asarray(cam.eye_jitter)
    v["camera.target"] = np.asarray(cam.target) + rng.uniform(-1.0, 1.0, 3) * np.asarray(
        cam.target_jitter
    )
    v["camera.up"] = np.asarray(cam.up)
    v["camera.fov_y"] = np.asarray(cam.fov_y)

    v["spheres.center"], v["spheres.radius"] = _place_spheres(config, rng)
    n = config.spheres.count

    hsv = np.stack(
        [rng.uniform(*mp.hue, n), rng.uniform(*mp.saturation, n), rng.uniform(*mp.value, n)],
        axis=-1,
    )
    kd = np.clip(hsv_to_rgb(hsv), 0.0, 1.0)
    ka = rng.uniform(*mp.ka, n)
    ks = rng.uniform(*mp.ks, n)
    alpha = np.exp(rng.uniform(math.log(mp.alpha[0]), math.log(mp.alpha[1]), n))
    v["materials.ka"] = np.concatenate([np.repeat(ka[:, None], 3, 1), [pl.ka]])
    v["materials.kd"] = np.concatenate([kd, [pl.kd]])
    v["materials.ks"] = np.concatenate([np.repeat(ks[:, None], 3, 1), [pl.ks]])
    v["materials.alpha"] = np.concatenate([alpha, [pl.alpha]])
    v["materials.ke"] = np.zeros((n + 1, 3))
    v["planes.equation"] = np.array([[0.0, 1.0, 0.0, 0.0 - pl.height]])

    drawn = [_sample_light(p, cam.target, rng) for p in config.lights]
    m = len(drawn)
    for f in ("position", "direction", "ambient", "diffuse", "specular", "attenuation"):
        v[f"lights.{f}"] = np.reshape([d[f] for d in drawn], (m, 3))
    for f in ("cutoff", "exponent", "smooth"):
        v[f"lights.{f}"] = np.reshape([d[f] for d in drawn], (m,))
    v["options.background"] = np.asarray(img.background)
    v["options.global_ambient"] = np.asarray(img.global_ambient)
    return v


def _degenerate(config: SynthConfig, v: dict[str, np.ndarray]) -> str | None:
    """What makes a drawn scene useless, or ``None``: the eye or a point or spot light
    inside a sphere or at or below the floor (the image is then a sphere's inside or
    black)."""
    floor = float(_f32(config.plane.height))
    centers = v["spheres.center"].astype(np.float64)
    radii = v["spheres.radius"].astype(np.float64)
    points = [("the camera's eye", v["camera.eye"])]
    points += [(f"light {i}'s position", v["lights.position"][i])
               for i, p in enumerate(config.lights) if p.kind in ("point", "spot")]
    for what, x in points:
        x = _f32(x).astype(np.float64)
        if x[1] <= floor:
            return f"{what} at or below the floor (y = {x[1]:.4g} <= plane.height)"
        inside = np.linalg.norm(centers - x, axis=-1) <= radii
        if np.any(inside):
            return f"{what} inside sphere {int(np.argmax(inside))}"
    return None


#: Draws of a whole scene before a configuration whose draws keep putting the eye or a
#: light inside a sphere or under the floor is an error.
SCENE_DRAWS = 100


def sample_host_scene(config: SynthConfig, key) -> Scene:
    """Like :func:`sample_scene`, with float32 NumPy leaves (fast; for batch rendering)."""
    treedef, paths = _template(config)
    rng = host_rng(key)
    for _ in range(SCENE_DRAWS):
        values = _sample_leaves(config, rng)
        problem = _degenerate(config, values)
        if problem is None:
            return jax.tree_util.tree_unflatten(treedef, [_f32(values[p]) for p in paths])
    raise ConfigError(
        f"{SCENE_DRAWS} scenes drawn in a row had {problem}: move camera.eye (and its "
        f"jitter) or the lights' position_min / position_max away from the spheres "
        f"(spheres.x, spheres.z, spheres.radius) and above plane.height")


def sample_scene(config: SynthConfig, key) -> Scene:
    """Draw one scene from ``config``'s priors with a JAX PRNG key (or its ``uint32`` data).

    The scene has ``config.spheres.count`` spheres (sphere ``i`` with material ``m<i>``)
    over the floor plane ``y = plane.height`` (material ``floor``), the camera jittered
    around ``[camera]`` and one light per ``[[lights]]`` entry, in order. Its leaves are
    JAX arrays of the default float dtype holding float32-representable values.
    """
    dtype = jnp.result_type(float)
    return jax.tree_util.tree_map(
        lambda x: jnp.asarray(x, dtype=dtype), sample_host_scene(config, key)
    )


def sample_scenes(
    config: SynthConfig, seed: int, n: int | None = None, *, indices: Sequence[int] | None = None
) -> list[Scene]:
    """The scenes of samples ``0 .. n-1`` (or of ``indices``) of the dataset ``seed``."""
    if indices is None:
        if n is None:
            raise TypeError("sample_scenes needs n or indices")
        indices = range(integer_at_least("n", n, 0))  # (-1 had given [])
    keys = sample_keys(seed, indices)
    return [sample_scene(config, k[0]) for k in keys]
