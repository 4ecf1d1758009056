"""Input checks of a fit: target, mask, start values.  Every message names the input
and says what to do."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .params import PARAMS, FitError


def load_target(target, scene):
    """``(image (h, w, 3) float32, where)`` from an array or an EXR path.

    The fit renders at the target's size; its aspect must be the scene
    camera's (a square camera takes any square target).
    """
    where = "target"
    if isinstance(target, (str, Path)):
        from ..io.files import read_exr

        where = str(target)
        try:
            target = read_exr(target)
        except Exception as e:  # OpenEXR raises several kinds
            raise FitError(f"{where}: cannot read EXR ({e})") from None
    t = np.asarray(target, np.float32)
    if t.ndim == 3 and t.shape[-1] == 4:
        t = t[..., :3]
    if t.ndim != 3 or t.shape[-1] != 3 or min(t.shape[:2]) < 1:
        raise FitError(f"{where}: image has shape {t.shape}; expected (height, width, 3) RGB")
    h, w = t.shape[:2]
    if h * scene.width != w * scene.height:
        raise FitError(
            f"{where}: image is {w}x{h} (width x height) but the scene's camera is {scene.width}x{scene.height}, "
            f"a different aspect ratio; render the target with that camera's aspect or change the scene's "
            f"width/height to {w}x{h}"
        )
    bad = ~np.isfinite(t)
    if bad.any():
        n = int(bad.any(-1).sum())
        raise FitError(f"{where}: {n} pixel(s) are NaN or infinite; mask them out or repair the image")
    if (t < 0).any():
        raise FitError(f"{where}: {int((t < 0).any(-1).sum())} pixel(s) are negative")
    return t, where


def check_mask(mask, shape):
    """``(h, w, 3)`` float weights from ``None``, ``(h, w)`` or ``(h, w, 3)``."""
    h, w = shape[:2]
    if mask is None:
        return np.ones((h, w, 3), np.float32)
    m = np.asarray(mask)
    if m.shape == (h, w):
        m = np.repeat(m[..., None], 3, -1)
    if m.shape != (h, w, 3):
        raise FitError(f"mask has shape {m.shape}; expected ({h}, {w}) or ({h}, {w}, 3), the target's size")
    m = m.astype(np.float32)
    if not np.all(np.isfinite(m)) or (m < 0).any():
        raise FitError("mask must be finite and non-negative (0 excludes a pixel)")
    if m.sum() < 3:
        raise FitError("mask selects no pixels")
    return m


def _number(k, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise FitError(f"init {k} = {v!r} must be a finite number")
    return float(v)


def _coefficient(k, v, channels):
    """A coefficient's start: one number (every channel), or one per channel of a chromatic
    medium."""
    if isinstance(v, (list, tuple, np.ndarray)):
        v = list(v)
        if channels == 1 or len(v) != 3:
            what = "a single number (the medium is grey)" if channels == 1 else "a number or 3 numbers (r, g, b)"
            raise FitError(f"init {k} = {v!r}: expected {what}")
        return [_number(f"{k}[{c}]", x) for c, x in enumerate(v)]
    x = _number(k, v)
    return x if channels == 1 else [x] * 3


def check_init(init, scene, params, channels: int = 1) -> dict:
    """``sigma_s``, ``sigma_t``, ``g``, ``exposure`` and ``scale_height`` to start from: the
    scene's (g 0, exposure 1 and scale_height None where it has none), with ``init`` applied; a
    chromatic medium's coefficients as lists of ``channels``.  An ``init`` scale height makes a
    homogeneous scene's fit height fog."""
    med, exposure = scene.medium, scene.camera.exposure
    as_host = lambda x: float(x) if channels == 1 else [float(a) for a in np.asarray(x)]  # noqa: E731
    start = dict(sigma_s=as_host(med.sigma_s), sigma_t=as_host(med.sigma_t), g=0.0 if med.g is None else float(med.g),
                 exposure=1.0 if exposure is None else float(exposure),
                 scale_height=float(med.scale_height) if med.height_profile else None)
    init = dict(init or {})
    unknown = set(init) - set(PARAMS)
    if unknown:
        raise FitError(f"init has unknown key(s) {sorted(unknown)}; expected {', '.join(PARAMS)}")
    for k, v in init.items():
        start[k] = _coefficient(k, v, channels) if k in ("sigma_s", "sigma_t") else _number(k, v)
    for c, (ss, st) in enumerate(zip(np.atleast_1d(start["sigma_s"]), np.atleast_1d(start["sigma_t"]))):
        ch = f"[{c}]" if channels > 1 else ""
        if st <= 0:
            raise FitError(f"init sigma_t{ch} = {st:g} must be > 0 (the fit works with log sigma_t)")
        if ss < 0:
            raise FitError(f"init sigma_s{ch} = {ss:g} must be >= 0")
        if ss > st:
            raise FitError(f"init sigma_s{ch} = {ss:g} exceeds sigma_t{ch} = {st:g} (need sigma_s <= sigma_t)")
        if "sigma_t" in params and "sigma_s" not in params and st <= ss:
            raise FitError(f"fitting sigma_t without sigma_s needs init sigma_t{ch} > sigma_s{ch} = {ss:g}")
    if not -1.0 < start["g"] < 1.0:
        raise FitError(f"init g = {start['g']:g} must be between -1 and 1 (exclusive)")
    if start["exposure"] <= 0:
        raise FitError(f"init exposure = {start['exposure']:g} must be > 0 (the fit works with log exposure)")
    if start["scale_height"] is None and "scale_height" in params:
        raise FitError("fitting scale_height needs a start for it: the scene's fog is homogeneous, so give one "
                       "(init scale_height=300, or --init scale_height=300 on the command line, in the scene's units)")
    if start["scale_height"] is not None and not start["scale_height"] > 0:
        raise FitError(f"init scale_height = {start['scale_height']:g} must be > 0 (the fit works with its log)")
    return start


def relative_weights(target, mask, floor: float):
    """``mask / (local target + floor * mean target)``: residuals relative to the local
    brightness, the masked mean of a pixel's (up to) 8 neighbours.  The pixel itself is
    left out, so its weight is independent of its own target noise and the weighted
    residual's mean is still 0 at the truth (a weight that includes the pixel is lower
    where the noise made it bright).  A pixel whose neighbours are all masked takes the
    mean target."""
    m = np.asarray(mask, np.float64)
    t = np.asarray(target, np.float64) * m
    t_mean = float(t.sum() / m.sum())
    num, den = _box(t) - t, _box(m) - m
    local = np.where(den > 0, num / np.where(den > 0, den, 1.0), t_mean)
    return (mask / (local + floor * t_mean)).astype(np.float32), t_mean


def _box(img, r: int = 1):
    """Sum over the ``(2r+1)^2`` box about each pixel (outside the image: 0)."""
    p = np.pad(img, ((r, r), (r, r), (0, 0)))
    out = np.zeros_like(img, dtype=np.float64)
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            out += p[dy:dy + img.shape[0], dx:dx + img.shape[1]]
    return out
