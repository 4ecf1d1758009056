"""Checks of a scene file's fields: each failure names the file and the field."""

from __future__ import annotations

import math

import numpy as np


class SceneError(ValueError):
    """A scene file or override is invalid; the message names file and field."""


def fail(where: str, msg: str):
    raise SceneError(f"{where}: {msg}")


def number(where, field, v, *, lo=None, hi=None, lo_open=False, hi_open=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        fail(where, f"{field} = {v!r} must be a number")
    if not math.isfinite(v):
        fail(where, f"{field} = {v!r} must be finite")
    if lo is not None and (v <= lo if lo_open else v < lo):
        fail(where, f"{field} = {v!r} must be {'>' if lo_open else '>='} {lo}")
    if hi is not None and (v >= hi if hi_open else v > hi):
        fail(where, f"{field} = {v!r} must be {'<' if hi_open else '<='} {hi}")
    return float(v)


def integer(where, field, v, lo):
    if isinstance(v, bool) or not isinstance(v, int):
        fail(where, f"{field} = {v!r} must be an integer")
    if v < lo:
        fail(where, f"{field} = {v!r} must be >= {lo}")
    return int(v)


def vec3(where, field, v, *, lo=None, hi=None):
    if not isinstance(v, (list, tuple)) or len(v) != 3:
        fail(where, f"{field} = {v!r} must be a list of 3 numbers")
    return np.array([number(where, f"{field}[{i}]", x, lo=lo, hi=hi) for i, x in enumerate(v)])


def table(where, field, v, allowed, required):
    if not isinstance(v, dict):
        fail(where, f"{field} must be a table")
    unknown = sorted(set(v) - set(allowed))
    if unknown:
        fail(where, f"unknown key {field}.{unknown[0]} (allowed: {', '.join(allowed)})")
    for r in required:
        if r not in v:
            fail(where, f"missing key {field}.{r}")
    return v


def area(e1, e2):
    return float(np.linalg.norm(np.cross(e1, e2)))


def inside_box(p, center, size, yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    q = p - center
    local = np.array([q[0] * c + q[2] * s, q[1], -q[0] * s + q[2] * c])
    return bool(np.all(np.abs(local) < 0.5 * size))
