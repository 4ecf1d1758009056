"""Goodness of fit: does the model explain the target, or does the residual hold structure?

Pixel noise (the renders' and the target's) is independent from pixel to pixel, while a
model that cannot explain the target leaves a residual that varies smoothly over the image
(a homogeneous fit of height fog: too bright near the floor, too dark above, or the
reverse).  So the whitened averaged residual ``z`` is compared with its own box average
over the ``(2r + 1)^2`` neighbours: for independent pixels ``count * box(z)^2`` has the
mean of ``z^2``, so

    misfit = sum(count * box(z)^2) / sum(z^2)

is about 1 where the model matches, whatever the target's own noise (which a fit cannot
measure from one target), and grows with the residual's smooth part, up to ``(2r + 1)^2``
for a residual that is all structure.  With ``n`` residual components and ``K = 2r + 1``
its standard deviation under independent noise is ``sqrt(2 (m^2 - K^4) / (K^4 n))``,
``m = K^2 + (K - 1) K (2K - 1) / 3`` (the sum of the squared overlaps of two windows).  Noise that is
correlated between neighbouring pixels (a demosaiced or denoised photograph) raises it too.
"""

from __future__ import annotations

import numpy as np


def _box_sum(x, r: int):
    """Sums of ``x`` ``(h, w, ...)`` over the ``(2r + 1)^2`` window about each pixel (0 outside)."""
    c = np.cumsum(np.cumsum(np.pad(x, [(r + 1, r), (r + 1, r)] + [(0, 0)] * (x.ndim - 2)), 0), 1)
    h, w = x.shape[:2]
    k = 2 * r + 1
    return c[k:k + h, k:k + w] - c[:h, k:k + w] - c[k:k + h, :w] + c[:h, :w]


def misfit(z, valid, radius: int) -> tuple:
    """``(misfit, its standard deviation for independent pixel noise)`` of the whitened
    residual ``z`` ``(h, w, b)`` over the ``valid`` components (the mask)."""
    z = np.where(valid, np.asarray(z, np.float64), 0.0)
    v = np.asarray(valid, np.float64) * np.ones_like(z)
    s, n = _box_sum(z, radius), _box_sum(v, radius)
    power = float(np.sum(z * z))
    if power <= 0 or not np.any(v > 0):
        return 1.0, 0.0
    smooth = float(np.sum(np.where((v > 0) & (n > 0), s * s / np.where(n > 0, n, 1.0), 0.0)))
    K = 2 * radius + 1
    m = K * K + (K - 1) * K * (2 * K - 1) / 3.0
    return smooth / power, float(np.sqrt(2.0 * (m * m - K**4) / (K**4 * max(np.count_nonzero(v), 1))))
