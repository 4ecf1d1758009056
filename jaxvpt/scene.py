"""The Scene pytree and ``load_scene`` (TOML -> validated Scene).

A Scene's *structure* is static: how many quads and boxes there are,
whether a medium exists (``medium is None`` or not), the estimator, the
image size, samples per pixel, ``max_depth`` and the chunk size.  Changing
any of these compiles a different program.  Its *values* (coefficients,
albedos, radiance, camera and box placements) are array leaves, so
``jax.grad``/``jax.jacfwd``/``jax.vmap`` work over them without retracing.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any, Optional

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .camera import Camera
from .geometry import AABB, Boxes, Quads
from .light import QuadLights
from .medium import ESTIMATORS, HomogeneousMedium
from .validate import SceneError, area, fail, inside_box, integer, number, table, vec3

SETTINGS = ("width", "height", "spp", "max_depth", "estimator", "chunk", "checkpoint", "mis", "rr_depth",
            "thin_depth", "thin_levels", "sampler")
DEFAULTS = dict(width=256, height=256, spp=64, max_depth=8, estimator="freeflight", chunk=1 << 16,
                checkpoint=False, mis="balance", rr_depth=0, thin_depth=0, thin_levels=0,
                sampler="independent")
MIS_HEURISTICS = ("balance", "power", "nee")
SAMPLERS = ("independent", "stratified")


class Scene(eqx.Module):
    camera: Camera
    quads: Quads
    boxes: Boxes
    lights: QuadLights
    medium: Optional[HomogeneousMedium]
    spp: int = eqx.field(static=True)
    max_depth: int = eqx.field(static=True)
    estimator: str = eqx.field(static=True)
    chunk: int = eqx.field(static=True)
    # reverse mode: recompute each bounce and chunk instead of storing them
    checkpoint: bool = eqx.field(static=True, default=False)
    # MIS of light samples and emitter hits: "balance", "power" or "nee" (light samples alone, a reference)
    mis: str = eqx.field(static=True, default="balance")
    # Russian roulette after this many vertices (0: off)
    rr_depth: int = eqx.field(static=True, default=0)
    # path thinning: every thin_depth bounces, a random quarter of the paths goes on (weight 4); 0: off
    thin_depth: int = eqx.field(static=True, default=0)
    # at most this many thinning depths (0: every thin_depth bounces down to max_depth)
    thin_levels: int = eqx.field(static=True, default=0)
    # "stratified": the camera jitter and the first bounce's numbers are a Latin hypercube per pixel
    sampler: str = eqx.field(static=True, default="independent")
    # independent sets a pixel's samples form (render_derivatives' groups), each stratified alone
    strata_groups: int = eqx.field(static=True, default=1)

    @property
    def width(self) -> int:
        return self.camera.width

    @property
    def height(self) -> int:
        return self.camera.height

    def replace(self, **settings) -> "Scene":
        """A copy with some static settings changed (None keeps the value)."""
        settings = {k: v for k, v in settings.items() if v is not None}
        unknown = set(settings) - set(SETTINGS)
        if unknown:
            raise SceneError(f"unknown setting(s) {sorted(unknown)}; expected {SETTINGS}")
        current = {k: getattr(self, k) for k in SETTINGS}
        merged = _check_settings("override", {**current, **settings})
        cam = dataclasses.replace(self.camera, width=merged["width"], height=merged["height"])
        s = dataclasses.replace(self, camera=cam)
        return dataclasses.replace(
            s, **{k: merged[k] for k in SETTINGS if k not in ("width", "height")}
        )


# ----------------------------------------------------------------------------- validation


def _check_settings(where, s):
    out = {}
    out["width"] = integer(where, "width", s["width"], 1)
    out["height"] = integer(where, "height", s["height"], 1)
    out["spp"] = integer(where, "spp", s["spp"], 1)
    out["max_depth"] = integer(where, "max_depth", s["max_depth"], 0)
    out["chunk"] = integer(where, "chunk", s["chunk"], 1)
    if s["estimator"] not in ESTIMATORS:
        fail(where, f"estimator = {s['estimator']!r} must be one of {', '.join(ESTIMATORS)}")
    out["estimator"] = s["estimator"]
    if not isinstance(s["checkpoint"], bool):
        fail(where, f"checkpoint = {s['checkpoint']!r} must be true or false")
    out["checkpoint"] = s["checkpoint"]
    if s["mis"] not in MIS_HEURISTICS:
        fail(where, f"mis = {s['mis']!r} must be one of {', '.join(MIS_HEURISTICS)}")
    out["mis"] = s["mis"]
    out["rr_depth"] = integer(where, "rr_depth", s["rr_depth"], 0)
    out["thin_depth"] = integer(where, "thin_depth", s["thin_depth"], 0)
    out["thin_levels"] = integer(where, "thin_levels", s["thin_levels"], 0)
    if s["sampler"] not in SAMPLERS:
        fail(where, f"sampler = {s['sampler']!r} must be one of {', '.join(SAMPLERS)}")
    out["sampler"] = s["sampler"]
    if out["width"] * out["height"] * out["spp"] >= 2**32:
        fail(where, "width * height * spp must be below 2**32 (path counter range)")
    return out


TOP_KEYS = SETTINGS + ("name", "camera", "quad", "box", "light", "medium")


def _camera(where, cam):
    cam = table(where, "camera", cam, ("eye", "look_at", "up", "fov", "exposure"), ("eye", "look_at", "fov"))
    eye = vec3(where, "camera.eye", cam["eye"])
    look = vec3(where, "camera.look_at", cam["look_at"])
    up = vec3(where, "camera.up", cam.get("up", [0, 1, 0]))
    fov = number(where, "camera.fov", cam["fov"], lo=0, hi=180, lo_open=True, hi_open=True)
    fwd = look - eye
    if np.linalg.norm(fwd) == 0:
        fail(where, "camera.look_at equals camera.eye")
    if np.linalg.norm(np.cross(fwd, up)) <= 1e-9 * np.linalg.norm(fwd) * max(np.linalg.norm(up), 1e-300):
        fail(where, "camera.up is parallel to the viewing direction (or zero)")
    exposure = None
    if "exposure" in cam:  # (absent: no exposure in the program; present, even 1: a traced factor)
        exposure = jnp.float32(number(where, "camera.exposure", cam["exposure"], lo=0, lo_open=True))
    return eye, look, up, fov, exposure


def _quads(where, quads):
    if not isinstance(quads, list):
        fail(where, "quad must be an array of tables ([[quad]])")
    qc, q1, q2, qa = [], [], [], []
    for i, q in enumerate(quads):
        f = f"quad[{i}]"
        table(where, f, q, ("name", "corner", "edge1", "edge2", "albedo"), ("corner", "edge1", "edge2", "albedo"))
        e1, e2 = vec3(where, f + ".edge1", q["edge1"]), vec3(where, f + ".edge2", q["edge2"])
        if area(e1, e2) <= 0:
            fail(where, f"{f}: edge1 and edge2 span zero area")
        qc.append(vec3(where, f + ".corner", q["corner"]))
        q1.append(e1)
        q2.append(e2)
        qa.append(vec3(where, f + ".albedo", q["albedo"], lo=0, hi=1))
    return qc, q1, q2, qa


def _boxes(where, boxes, eye):
    if not isinstance(boxes, list):
        fail(where, "box must be an array of tables ([[box]])")
    bc, bs, by, ba = [], [], [], []
    for i, b in enumerate(boxes):
        f = f"box[{i}]"
        table(where, f, b, ("name", "center", "size", "yaw_deg", "albedo"), ("center", "size", "albedo"))
        size = vec3(where, f + ".size", b["size"])
        if np.any(size <= 0):
            fail(where, f"{f}.size = {b['size']!r} must be positive in every component")
        bc.append(vec3(where, f + ".center", b["center"]))
        bs.append(size)
        by.append(math.radians(number(where, f + ".yaw_deg", b.get("yaw_deg", 0.0))))
        ba.append(vec3(where, f + ".albedo", b["albedo"], lo=0, hi=1))
        if inside_box(eye, bc[-1], size, by[-1]):
            fail(where, f"camera.eye {eye.tolist()} is inside {f}")
    return bc, bs, by, ba


def _lights(where, lights):
    if isinstance(lights, dict):
        lights, lname = [lights], (lambda i: "light")
    elif isinstance(lights, list) and lights:
        lname = lambda i: f"light[{i}]"  # noqa: E731
    else:
        fail(where, "light must be a table ([light]) or a non-empty array of tables ([[light]])")
    lc, l1, l2, lr = [], [], [], []
    for i, lt in enumerate(lights):
        f = lname(i)
        table(where, f, lt, ("name", "corner", "edge1", "edge2", "radiance"), ("corner", "edge1", "edge2", "radiance"))
        le1, le2 = vec3(where, f + ".edge1", lt["edge1"]), vec3(where, f + ".edge2", lt["edge2"])
        if area(le1, le2) <= 0:
            fail(where, f"{f}: edge1 and edge2 span zero area (a light must have positive area)")
        lc.append(vec3(where, f + ".corner", lt["corner"]))
        l1.append(le1)
        l2.append(le2)
        lr.append(vec3(where, f + ".radiance", lt["radiance"], lo=0))
    return lc, l1, l2, lr


def _medium(where, medium):
    m = table(where, "medium", medium, ("sigma_s", "sigma_t", "box_min", "box_max", "g"),
              ("sigma_s", "sigma_t", "box_min", "box_max"))
    st, ss = _coefficient(where, "medium.sigma_t", m["sigma_t"]), _coefficient(where, "medium.sigma_s", m["sigma_s"])
    if np.ndim(st) != np.ndim(ss):  # one chromatic, one grey: the grey one holds for every channel
        st, ss = np.broadcast_to(st, (3,)), np.broadcast_to(ss, (3,))
    for c, (s_c, t_c) in enumerate(zip(np.atleast_1d(ss), np.atleast_1d(st))):
        channel = f"[{c}]" if np.ndim(st) else ""
        if s_c > t_c:
            fail(where, f"medium.sigma_s{channel} = {s_c:g} exceeds medium.sigma_t{channel} = {t_c:g}")
    lo, hi = vec3(where, "medium.box_min", m["box_min"]), vec3(where, "medium.box_max", m["box_max"])
    if np.any(lo >= hi):
        fail(where, f"medium.box_min {lo.tolist()} must be below medium.box_max {hi.tolist()} in every axis")
    g = number(where, "medium.g", m.get("g", 0.0), lo=-1, hi=1, lo_open=True, hi_open=True)
    # g = 0 (or absent) compiles the isotropic phase function
    return HomogeneousMedium(_f32(ss), _f32(st), AABB(_f32(lo), _f32(hi)),
                             g=None if g == 0 else jnp.float32(g))


def _coefficient(where, field, v):
    """A number (grey) or ``[r, g, b]`` (chromatic: a static choice), each >= 0."""
    if isinstance(v, (list, tuple)):
        return vec3(where, field, v, lo=0)
    return np.float64(number(where, field, v, lo=0))


def scene_from_dict(data: dict, where: str = "<scene>", **overrides) -> Scene:
    """Validate a scene description (the TOML's dict) and build the Scene."""
    table(where, "<top>", data, TOP_KEYS, ("camera", "light"))
    settings = dict(DEFAULTS)
    settings.update({k: data[k] for k in SETTINGS if k in data})
    bad = sorted(set(overrides) - set(SETTINGS))
    if bad:
        fail(where, f"unknown override {bad[0]} (allowed: {', '.join(SETTINGS)})")
    settings.update({k: v for k, v in overrides.items() if v is not None})
    settings = _check_settings(where, settings)
    eye, look, up, fov, exposure = _camera(where, data["camera"])
    qc, q1, q2, qa = _quads(where, data.get("quad", []))
    bc, bs, by, ba = _boxes(where, data.get("box", []), eye)
    lc, l1, l2, lr = _lights(where, data["light"])
    medium = _medium(where, data["medium"]) if "medium" in data else None

    def stack(rows, shape):
        return _f32(np.array(rows).reshape(shape))

    return Scene(
        camera=Camera(_f32(eye), _f32(look), _f32(up), jnp.float32(fov), settings["width"], settings["height"],
                      exposure),
        quads=Quads(stack(qc, (-1, 3)), stack(q1, (-1, 3)), stack(q2, (-1, 3)), stack(qa, (-1, 3))),
        boxes=Boxes(stack(bc, (-1, 3)), stack(bs, (-1, 3)), _f32(np.array(by)), stack(ba, (-1, 3))),
        lights=QuadLights(stack(lc, (-1, 3)), stack(l1, (-1, 3)), stack(l2, (-1, 3)), stack(lr, (-1, 3))),
        medium=medium,
        spp=settings["spp"],
        max_depth=settings["max_depth"],
        estimator=settings["estimator"],
        chunk=settings["chunk"],
        checkpoint=settings["checkpoint"],
        mis=settings["mis"],
        rr_depth=settings["rr_depth"],
        thin_depth=settings["thin_depth"],
        thin_levels=settings["thin_levels"],
        sampler=settings["sampler"],
    )


def _f32(a):
    return jnp.asarray(np.asarray(a, dtype=np.float32))


def load_scene(path: str | Path, **overrides: Any) -> Scene:
    """Load and validate a TOML scene; keyword overrides replace top-level settings.

    ``load_scene("scenes/cornell_fog.toml", width=128, height=128, spp=16)``.
    Raises :class:`SceneError` naming the file and the field on any problem.
    """
    path = Path(path)
    where = path.name
    try:
        text = path.read_text()
    except OSError as e:
        raise SceneError(f"{path}: cannot read scene file ({e.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{where}: not valid TOML ({e})") from None
    return scene_from_dict(data, where, **overrides)
