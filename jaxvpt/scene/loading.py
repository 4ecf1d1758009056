"""Scene files: TOML -> validated :class:`Scene`, from a path or a bundled scene's name.

Every error is a :class:`SceneError` that names the file and the field.  The bundled
scenes ship with the package (``jaxvpt/scene/bundled``, package data).
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from .camera import Camera
from .density import load_density
from .geometry import AABB, Boxes, Quads
from .light import QuadLights
from .media.height import HeightFog
from .media.heterogeneous import GridMedium
from .media.homogeneous import HomogeneousMedium
from .scene import Scene
from .settings import DEFAULTS, NAMES, check_names, check_settings
from .validate import SceneError, area, fail, inside_box, number, table, vec3

TOP_KEYS = NAMES + ("name", "camera", "quad", "box", "light", "medium")
MAX_LOG_DENSITY = 80.0  # height fog: the densest point of its box, in e-folds over the base (float32 holds e^88)


def bundled_scenes() -> tuple:
    """The names of the scenes that ship with jaxvpt (``load_scene(name)`` loads one)."""
    return tuple(sorted(p.name[:-5] for p in _bundled().iterdir() if p.name.endswith(".toml")))


def _bundled():
    return resources.files("jaxvpt.scene").joinpath("bundled")


def parse_camera(where, cam):
    """``(eye, look_at, up, fov, exposure)`` of a ``[camera]`` table, validated."""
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


def _medium(where, medium, base_dir=None, estimator="freeflight"):
    m = table(where, "medium", medium, ("sigma_s", "sigma_t", "box_min", "box_max", "g", "scale_height", "base_y",
                                        "density"), ("sigma_s", "sigma_t", "box_min", "box_max"))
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
    g = None if g == 0 else jnp.float32(g)
    if "density" in m:
        return _grid(where, m, ss, st, lo, hi, g, base_dir, estimator)
    if "scale_height" not in m:
        if "base_y" in m:
            fail(where, "medium.base_y is where height fog has its sigma_s and sigma_t; it needs medium.scale_height "
                        "(without it the fog is homogeneous)")
        return HomogeneousMedium(_f32(ss), _f32(st), AABB(_f32(lo), _f32(hi)), g=g)
    return _height_fog(where, m, ss, st, lo, hi, g)


def _height_fog(where, m, ss, st, lo, hi, g):
    scale = number(where, "medium.scale_height", m["scale_height"], lo=0, lo_open=True)
    base = number(where, "medium.base_y", m.get("base_y", float(lo[1])))
    if (base - lo[1]) / scale > MAX_LOG_DENSITY:
        fail(where, f"medium.base_y = {base:g} is {(base - lo[1]) / scale:.3g} scale heights above the floor of the "
                    f"fog's box (medium.box_min y = {lo[1]:g}), where the fog would be over e^{MAX_LOG_DENSITY:g} "
                    "times as dense as at base_y: lower medium.base_y or raise medium.scale_height")
    return HeightFog(_f32(ss), _f32(st), AABB(_f32(lo), _f32(hi)), jnp.float32(scale), jnp.float32(base), g=g)


def _grid(where, m, ss, st, lo, hi, g, base_dir, estimator):
    for k in ("scale_height", "base_y"):
        if k in m:
            fail(where, f"medium.density and medium.{k} exclude each other: a density grid holds any height "
                        "profile itself")
    if estimator != "freeflight":
        fail(where, f"estimator = {estimator!r}: a density grid medium is rendered with estimator = 'freeflight' "
                    "(delta and ratio tracking)")
    rho = load_density(where, m["density"], base_dir)
    return GridMedium(_f32(ss), _f32(st), AABB(_f32(lo), _f32(hi)), _f32(rho), g=g)


def _coefficient(where, field, v):
    """A number (grey) or ``[r, g, b]`` (chromatic: a static choice), each >= 0."""
    if isinstance(v, (list, tuple)):
        return vec3(where, field, v, lo=0)
    return np.float64(number(where, field, v, lo=0))


def scene_from_dict(data: dict, where: str = "<scene>", base_dir=None, **overrides) -> Scene:
    """Validate a scene description (the TOML's dict) and build the Scene (``base_dir``: the
    folder that relative file paths in it, such as ``medium.density``, are relative to)."""
    table(where, "<top>", data, TOP_KEYS, ("camera", "light"))
    settings = dict(DEFAULTS)
    settings.update({k: data[k] for k in NAMES if k in data})
    check_names(where, overrides)
    settings.update({k: v for k, v in overrides.items() if v is not None})
    settings = check_settings(where, settings)
    eye, look, up, fov, exposure = parse_camera(where, data["camera"])
    qc, q1, q2, qa = _quads(where, data.get("quad", []))
    bc, bs, by, ba = _boxes(where, data.get("box", []), eye)
    lc, l1, l2, lr = _lights(where, data["light"])
    medium = _medium(where, data["medium"], base_dir, settings["estimator"]) if "medium" in data else None

    def stack(rows, shape):
        return _f32(np.array(rows).reshape(shape))

    return Scene(
        camera=Camera(_f32(eye), _f32(look), _f32(up), jnp.float32(fov), settings["width"], settings["height"],
                      exposure),
        quads=Quads(stack(qc, (-1, 3)), stack(q1, (-1, 3)), stack(q2, (-1, 3)), stack(qa, (-1, 3))),
        boxes=Boxes(stack(bc, (-1, 3)), stack(bs, (-1, 3)), _f32(np.array(by)), stack(ba, (-1, 3))),
        lights=QuadLights(stack(lc, (-1, 3)), stack(l1, (-1, 3)), stack(l2, (-1, 3)), stack(lr, (-1, 3))),
        medium=medium,
        **{k: settings[k] for k in NAMES if k not in ("width", "height")},
    )


def _f32(a):
    return jnp.asarray(np.asarray(a, dtype=np.float32))


def load_scene(scene: str | Path, **overrides: Any) -> Scene:
    """Load and validate a scene: a TOML file's path, or the name of a bundled scene
    (:func:`bundled_scenes`); keyword overrides replace top-level settings.

    ``load_scene("cornell_fog", width=128, height=128, spp=16)``.
    Raises :class:`SceneError` naming the file and the field on any problem.
    """
    path = Path(scene)
    if not path.exists() and _is_name(str(scene)):
        name = str(scene).removesuffix(".toml")
        if name not in bundled_scenes():
            raise SceneError(f"{scene}: no such scene file, and no bundled scene of that name (bundled: "
                             f"{', '.join(bundled_scenes())})")
        bundled = _bundled()
        return scene_from_dict(tomllib.loads(bundled.joinpath(name + ".toml").read_text()), name + ".toml",
                               base_dir=bundled, **overrides)
    where = path.name
    try:
        text = path.read_text()
    except OSError as e:
        raise SceneError(f"{path}: cannot read scene file ({e.strerror}); bundled scenes: "
                         f"{', '.join(bundled_scenes())}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{where}: not valid TOML ({e})") from None
    return scene_from_dict(data, where, base_dir=path.parent, **overrides)


def _is_name(text: str) -> bool:
    """A bare name (no directory part), which may be a bundled scene's."""
    return "/" not in text and "\\" not in text and text not in ("", ".", "..")
