"""An independent numpy reference renderer of SPEC sections 1-4, and random test scenes.

Written from SPEC.md and README's "Conventions and choices" only (never from the renderer's
code): it reads the scene file's TOML itself (``tomllib``), so the loader's plane forms are
checked too, and evaluates the shading equation literally in float64, vectorised over rays.

``render_reference(text)`` returns the image and a mask of *edge* pixels: pixels with a
sample whose value depends on a comparison that lies within ``margin`` of its threshold
(a silhouette, the grazing-disc test, a near tie of two surfaces, a hit distance at the
epsilon or at the end of a shadow ray, the spot cutoff, ``l . n`` or ``n . v`` near 0, a
power's base near its floor). Such pixels may legitimately differ between two correct
renderers; everywhere else the values should agree to rounding.

README's choices implemented here: hits need ``t > 1e-4``; a sphere is missed where the
discriminant (unit direction) is below ``1e-12``; a shadow ray starts ``1e-3`` along the
viewer-facing normal, runs along ``l`` (of the point itself) for ``|light - p| - 1e-4``
(unbounded for a directional light); the attenuation denominator is floored at ``1e-8``;
power bases ``<= 1e-10`` count as 0; the spot's smooth edge is a GLSL smoothstep in cosine
from ``cos(cutoff)`` to ``cos(cutoff - smooth)``; each sample is clamped before the s x s
average, background included.
"""

from __future__ import annotations

import tomllib

import numpy as np

T_MIN = 1e-4
DISC_EPS = 1e-12
SHADOW_OFFSET = 1e-3
SHADOW_END = 1e-4
ATT_FLOOR = 1e-8
POW_FLOOR = 1e-10


def _rgb(v, default=0.0):
    return np.broadcast_to(np.asarray(default if v is None else v, float), (3,)).copy()


def _unit(x):
    x = np.asarray(x, float)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _dot(a, b):
    return np.sum(a * b, axis=-1)


def parse(text):
    """The scene file as plain numbers (SPEC section 6; defaults of SPEC and README)."""
    data = tomllib.loads(text)
    render = data.get("render", {})
    names = list(data["materials"])
    mats = [
        dict(
            ka=_rgb(m["ka"]), kd=_rgb(m["kd"]), ks=_rgb(m["ks"]), alpha=float(m["alpha"]),
            ke=_rgb(m.get("ke")),
        )
        for m in data["materials"].values()
    ]
    spheres = [
        dict(c=np.asarray(s["center"], float), r=float(s["radius"]), m=names.index(s["material"]))
        for s in data.get("spheres", [])
    ]
    planes = []
    for p in data.get("planes", []):
        if "equation" in p:
            n, d = np.asarray(p["equation"][:3], float), float(p["equation"][3])
        elif "points" in p:
            p0, p1, p2 = (np.asarray(q, float) for q in p["points"])
            n = np.cross(p1 - p0, p2 - p0)
            d = -float(n @ p0)
        else:
            n = np.asarray(p["normal"], float)
            d = -float(n @ np.asarray(p["point"], float))
        # Unit normal and offset: the same plane, distances in scene units.
        k = np.linalg.norm(n)
        planes.append(dict(n=n / k, d=d / k, m=names.index(p["material"])))
    lights = []
    for li in data.get("lights", []):
        lights.append(
            dict(
                kind=li["type"],
                La=_rgb(li.get("ambient")), Ld=_rgb(li.get("diffuse")),
                Ls=_rgb(li.get("specular")),
                pos=np.asarray(li.get("position", [0, 0, 0]), float),
                dir=np.asarray(li.get("direction", [0, 0, 1]), float),
                att=np.asarray(li.get("attenuation", [0, 0, 1]), float),
                cutoff=float(li.get("cutoff", 90.0)), exponent=float(li.get("exponent", 0.0)),
                smooth=float(li.get("smooth", 0.0)),
            )
        )
    return dict(
        camera=data["camera"],
        model=render.get("model", "phong"),
        clamp=render.get("clamp", True),
        shadows=render.get("shadows", False),
        samples=int(render.get("samples", 1)),
        background=_rgb(render.get("background")),
        global_ambient=_rgb(render.get("global_ambient")),
        ambient_attenuation=render.get("ambient_attenuation", False),
        materials=mats, spheres=spheres, planes=planes, lights=lights,
    )


def camera_rays(cam, samples):
    """SPEC section 1: unit directions, shape (H, W, s*s, 3)."""
    eye = np.asarray(cam["eye"], float)
    f = _unit(np.subtract(cam["target"], eye))
    r = _unit(np.cross(f, cam["up"]))
    u = np.cross(r, f)
    w, h = cam["width"], cam["height"]
    t = np.tan(np.radians(cam["fov_y"]) / 2)
    off = (np.arange(samples) + 0.5) / samples
    sx, sy = np.meshgrid(off, off, indexing="ij")  # (a, b) pairs; order does not matter
    sx, sy = sx.ravel(), sy.ravel()
    i = np.arange(h)[:, None, None]
    j = np.arange(w)[None, :, None]
    x = (2 * (j + sx) / w - 1) * t * w / h
    y = (1 - 2 * (i + sy) / h) * t
    x, y = np.broadcast_arrays(x, y)
    d = x[..., None] * r + y[..., None] * u + f
    return eye, _unit(d)


class _Edges:
    """Accumulates the near-threshold flag of each ray."""

    def __init__(self, shape, margin):
        self.flag = np.zeros(shape, bool)
        self.margin = margin

    def near(self, value, threshold, scale=1.0, where=True):
        with np.errstate(invalid="ignore"):
            self.flag |= where & (np.abs(value - threshold) < self.margin * scale)


def _sphere_roots(o, d, c, r, edges, active=True):
    """Both roots of |o + t d - c| = r (unit d), and whether the ray hits (disc > 1e-12)."""
    oc = o - c
    b = _dot(d, oc)
    disc = b * b - (_dot(oc, oc) - r * r)
    hit = disc > DISC_EPS
    edges.near(disc, DISC_EPS, scale=max(r * r, 1.0), where=active)
    sq = np.sqrt(np.where(hit, disc, 0.0))
    return -b - sq, -b + sq, hit


def _plane_t(o, d, pl):
    denom = _dot(d, pl["n"])
    safe = np.where(denom == 0, 1.0, denom)
    t = -(_dot(o, pl["n"]) + pl["d"]) / safe
    return np.where(denom == 0, np.inf, t)


def _candidate_ts(scene, o, d, edges, active=True):
    """Per object, the nearest hit distance > T_MIN (inf for a miss), and per object its
    normal function. Flags roots at T_MIN."""
    ts = []
    for s in scene["spheres"]:
        t0, t1, hit = _sphere_roots(o, d, s["c"], s["r"], edges, active)
        edges.near(t0, T_MIN, where=active & hit)
        edges.near(t1, T_MIN, where=active & hit)
        t = np.where(t0 > T_MIN, t0, np.where(t1 > T_MIN, t1, np.inf))
        ts.append(np.where(hit, t, np.inf))
    for pl in scene["planes"]:
        t = _plane_t(o, d, pl)
        edges.near(t, T_MIN, where=active)
        ts.append(np.where(t > T_MIN, t, np.inf))
    return ts


def _power(base, exponent, edges, where):
    """base^exponent with bases <= 1e-10 as 0 (README); flags bases near that floor where it
    matters."""
    edges.flag |= where & (base > 1e-13) & (base < 1e-7) & (exponent < 2)
    ok = base > POW_FLOOR
    return np.where(ok, np.where(ok, base, 1.0) ** exponent, 0.0)


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _blocked(scene, o, l, length, edges, active):
    """Whether the shadow ray o + t l, T_MIN < t < length, hits any sphere or plane."""
    blocked = np.zeros(o.shape[:-1], bool)
    for t in _candidate_ts(scene, o, l, edges, active):
        finite = np.isfinite(t)
        edges.near(t, length, scale=1.0 + np.where(finite, t, 0.0), where=active & finite)
        blocked |= t < length
    return blocked


def _shade(scene, p, n, v, mat_ids, edges, hit):
    """SPEC section 4 before the clamp, at points p with viewer-facing unit normals n."""
    mats = scene["materials"]
    ka = np.stack([mats[k]["ka"] for k in range(len(mats))])[mat_ids]
    kd = np.stack([mats[k]["kd"] for k in range(len(mats))])[mat_ids]
    ks = np.stack([mats[k]["ks"] for k in range(len(mats))])[mat_ids]
    ke = np.stack([mats[k]["ke"] for k in range(len(mats))])[mat_ids]
    alpha = np.array([mats[k]["alpha"] for k in range(len(mats))])[mat_ids]
    out = ke + ka * scene["global_ambient"]
    for li in scene["lights"]:
        if li["kind"] == "ambient":
            out = out + ka * li["La"]
            continue
        if li["kind"] == "directional":
            l = np.broadcast_to(-_unit(li["dir"]), p.shape)
            f = np.ones(p.shape[:-1])
            spot = np.ones(p.shape[:-1])
            length = np.full(p.shape[:-1], np.inf)
        else:
            to_light = li["pos"] - p
            q = np.linalg.norm(to_light, axis=-1)
            l = to_light / np.where(q > 0, q, 1.0)[..., None]
            a, b, c = li["att"]
            f = 1.0 / np.maximum(a + b * q + c * q * q, ATT_FLOOR)
            length = q - SHADOW_END
            spot = np.ones(p.shape[:-1])
            if li["kind"] == "spot":
                s = _unit(li["dir"])
                cos_ls = -_dot(l, s)
                cos_cut = np.cos(np.radians(li["cutoff"]))
                inside = cos_ls >= cos_cut
                edges.near(cos_ls, cos_cut, where=hit)
                spot = np.where(
                    inside,
                    _power(np.maximum(cos_ls, 0.0), li["exponent"], edges, hit & inside),
                    0.0,
                )
                if li["smooth"] > 0:
                    cos_in = np.cos(np.radians(li["cutoff"] - li["smooth"]))
                    spot = spot * _smoothstep(cos_cut, cos_in, cos_ls)
        ln = _dot(l, n)
        edges.near(ln, 0.0, where=hit)
        diffuse = np.maximum(ln, 0.0)
        if scene["model"] == "phong":
            r = 2 * ln[..., None] * n - l
            base = np.maximum(_dot(r, v), 0.0)
        else:
            h = _unit(l + v)
            base = np.maximum(_dot(n, h), 0.0)
        spec = np.where(ln > 0, _power(base, alpha, edges, hit & (ln > 0)), 0.0)
        direct = kd * li["Ld"] * diffuse[..., None] + ks * li["Ls"] * spec[..., None]
        if scene["shadows"]:
            o = p + SHADOW_OFFSET * n
            lit = ~_blocked(scene, o, l, length, edges, hit)
            direct = direct * lit[..., None]
        fs = (f * spot)[..., None]
        amb = ka * li["La"] * (fs if scene["ambient_attenuation"] else 1.0)
        out = out + amb + fs * direct
    return out


def render_reference(text, margin=1e-6):
    """(image (H, W, 3), edge mask (H, W)) of the scene file ``text`` (float64)."""
    scene = parse(text)
    s = scene["samples"]
    eye, d = camera_rays(scene["camera"], s)
    shape = d.shape[:-1]
    edges = _Edges(shape, margin)
    ts = _candidate_ts(scene, eye, d, edges)
    n_sph = len(scene["spheres"])
    if ts:
        tstack = np.stack(ts)
        k = np.argmin(tstack, axis=0)
        t = np.take_along_axis(tstack, k[None], 0)[0]
        if len(ts) > 1:
            t2 = np.sort(tstack, axis=0)[1]
            edges.near(t2, t, scale=1.0 + np.where(np.isfinite(t), t, 0.0),
                       where=np.isfinite(t))
    else:
        k = np.zeros(shape, int)
        t = np.full(shape, np.inf)
    hit = np.isfinite(t)
    tt = np.where(hit, t, 0.0)
    p = eye + tt[..., None] * d
    normal = np.zeros(d.shape)
    mat_ids = np.zeros(shape, int)
    for idx, sph in enumerate(scene["spheres"]):
        sel = k == idx
        normal = np.where(sel[..., None], (p - sph["c"]) / sph["r"], normal)
        mat_ids = np.where(sel, sph["m"], mat_ids)
    for idx, pl in enumerate(scene["planes"]):
        sel = k == n_sph + idx
        normal = np.where(sel[..., None], pl["n"], normal)
        mat_ids = np.where(sel, pl["m"], mat_ids)
    v = -d
    nv = _dot(normal, v)
    edges.near(nv, 0.0, where=hit)
    normal = np.where((nv < 0)[..., None], -normal, normal)
    colour = _shade(scene, p, normal, v, mat_ids, edges, hit)
    colour = np.where(hit[..., None], colour, scene["background"])
    if scene["clamp"]:
        colour = np.clip(colour, 0.0, 1.0)
    image = colour.mean(axis=-2)
    return image, edges.flag.any(axis=-1)


# ------------------------------------------------------------------------ random scenes


def _vec(v):
    return "[" + ", ".join(repr(float(x)) for x in np.ravel(v)) + "]"


def _num(x):
    return repr(float(x))  # not repr(np.float64): numpy >= 2 writes "np.float64(...)"


def _rgb_text(rng, lo, hi):
    if rng.random() < 0.4:
        return _num(rng.uniform(lo, hi))
    return _vec(rng.uniform(lo, hi, 3))


def random_scene_toml(seed, width=24, height=None, samples=None):
    """A random scene file of every feature (SPEC sections 1-4), seeded; ``height`` defaults
    to a random one of ``width * (3/4, 1, 4/3)`` (rounded)."""
    rng = np.random.default_rng(seed)
    if height is None:
        height = round(width * float(rng.choice([0.75, 1.0, 4 / 3])))
    out = []
    eye = rng.uniform([-2, 0.5, 4.5], [2, 3, 6.5])
    out += [
        "[camera]", f"eye = {_vec(eye)}", f"target = {_vec(rng.uniform(-0.3, 0.3, 3))}",
        f"up = {_vec([rng.uniform(-0.2, 0.2), 1, rng.uniform(-0.2, 0.2)])}",
        f"fov_y = {_num(rng.uniform(35, 70))}", f"width = {width}", f"height = {height}", "",
    ]
    s = int(rng.integers(1, 4)) if samples is None else samples
    clamp = bool(rng.random() < 0.5)
    out += [
        "[render]", f'model = "{rng.choice(["phong", "blinn-phong"])}"',
        f"clamp = {str(clamp).lower()}",
        f"shadows = {str(bool(rng.random() < 0.6)).lower()}", f"samples = {s}",
        f"background = {_rgb_text(rng, 0, 1.5 if not clamp else 1)}",
        f"global_ambient = {_rgb_text(rng, 0, 0.2) if rng.random() < 0.6 else 0}",
        f"ambient_attenuation = {str(bool(rng.random() < 0.5)).lower()}", "",
    ]
    n_mat = int(rng.integers(1, 4))
    for k in range(n_mat):
        alpha = rng.choice([rng.uniform(0.3, 2), rng.uniform(2, 100)])
        out += [
            f"[materials.m{k}]", f"ka = {_rgb_text(rng, 0, 0.4)}", f"kd = {_rgb_text(rng, 0, 1)}",
            f"ks = {_rgb_text(rng, 0, 1)}", f"alpha = {_num(alpha)}",
        ]
        if rng.random() < 0.4:
            out.append(f"ke = {_rgb_text(rng, 0, 0.3)}")
        out.append("")
    for _ in range(int(rng.integers(1, 4))):
        out += [
            "[[spheres]]", f"center = {_vec(rng.uniform([-1.5, -0.3, -1.5], [1.5, 1.5, 1]))}",
            f"radius = {_num(rng.uniform(0.3, 1.1))}", f'material = "m{rng.integers(n_mat)}"', "",
        ]
    for _ in range(int(rng.integers(0, 3))):
        n = _unit(rng.normal(size=3) * [0.5, 1, 0.5] + [0, 1.2, 0.3])
        n = n if rng.random() < 0.8 else -n  # back faces too
        point = n * -rng.uniform(0.5, 2.0)
        form = rng.integers(3)
        out.append("[[planes]]")
        if form == 0:
            k = rng.uniform(0.3, 3)
            out.append(f"equation = {_vec(np.append(k * n, -k * (n @ point)))}")
        elif form == 1:
            t1 = _unit(np.cross(n, rng.normal(size=3)))
            t2 = np.cross(n, t1)
            p0 = point + rng.normal(size=3) @ np.array([t1, t2, np.zeros(3)])
            a, b = rng.uniform(0.5, 2, 2)
            pts = [p0, p0 + a * t1, p0 + b * (t2 + rng.uniform(-0.5, 0.5) * t1)]
            out.append("points = [" + ", ".join(_vec(q) for q in pts) + "]")
        else:
            out += [f"point = {_vec(point)}", f"normal = {_vec(n * rng.uniform(0.2, 3))}"]
        out += [f'material = "m{rng.integers(n_mat)}"', ""]
    kinds = ["ambient", "point", "directional", "spot"]
    for _ in range(int(rng.integers(1, 5))):
        kind = kinds[rng.choice(4, p=[0.15, 0.35, 0.2, 0.3])]
        out += ["[[lights]]", f'type = "{kind}"', f"ambient = {_rgb_text(rng, 0, 0.3)}"]
        if kind == "ambient":
            out.append("")
            continue
        power = 1.0 if kind == "directional" else 15.0
        out += [f"diffuse = {_rgb_text(rng, 0, power)}", f"specular = {_rgb_text(rng, 0, power)}"]
        pos = _unit(rng.normal(size=3) + [0, 1.5, 0.5]) * rng.uniform(2.5, 6)
        if kind == "directional":
            out.append(f"direction = {_vec(-pos * rng.uniform(0.1, 5))}")
        else:
            out.append(f"position = {_vec(pos)}")
            if rng.random() < 0.7:
                att = rng.uniform(0, 1, 3) * (rng.random(3) < 0.7)
                att[2] = att[2] if att.any() else 1.0
                out.append(f"attenuation = {_vec(att)}")
        if kind == "spot":
            aim = rng.uniform(-1, 1, 3) * [1, 0.5, 1]
            cutoff = rng.uniform(10, 90)
            out += [
                f"direction = {_vec((aim - pos) * rng.uniform(0.2, 3))}",
                f"cutoff = {_num(cutoff)}",
                f"exponent = {_num(rng.choice([0.0, rng.uniform(0, 20)]))}",
            ]
            if rng.random() < 0.6:
                out.append(f"smooth = {_num(rng.uniform(0, cutoff))}")
        out.append("")
    return "\n".join(out)
