"""One ray rising through fog under a square light: the scene and single scattering by quadrature.

The ray starts at ``O1`` heading ``D1`` (up and forward); the fog box spans y from -200 to
``FOG_TOP`` and z from -200 to 200, the light is a 100 mm square at ``LIGHT_Y``.  A test passes
the fog's density profile ``rho(y)`` (height fog, a grid graded in y) and gets the reference
radiance ``int T_cam sigma_s rho p int_light Le cos_l / r^2 T_shadow dA dt``, each optical
depth integrated along its line by Gauss-Legendre quadrature.
"""

from __future__ import annotations

import math

import numpy as np

import jaxvpt

LIGHT_Y, FOG_TOP, ST, SS = 100.0, 80.0, 4e-3, 3e-3
LE = np.array([2.0, 1.0, 0.5])
O1, D1 = np.array([0.0, -100.0, -300.0]), np.array([0.0, 100.0, 300.0]) / math.hypot(100.0, 300.0)


def scene(name: str, base_dir=None, estimator: str = "freeflight", **medium) -> jaxvpt.Scene:
    """A 1x1 scene of the ray's setup; ``medium`` adds to ``sigma_t``, ``sigma_s`` and the box."""
    d = dict(width=1, height=1, spp=1, max_depth=1, estimator=estimator,
             camera=dict(eye=[0.0, 0.0, -300.0], look_at=[0.0, 0.0, 0.0], fov=10.0),
             light=dict(corner=[-50.0, LIGHT_Y, -50.0], edge1=[100.0, 0.0, 0.0], edge2=[0.0, 0.0, 100.0],
                        radiance=LE.tolist()),
             medium=dict(sigma_t=ST, sigma_s=SS, box_min=[-200.0, -200.0, -200.0], box_max=[200.0, FOG_TOP, 200.0],
                         **medium))
    return jaxvpt.scene_from_dict(d, name, base_dir=base_dir)


def reference(rho, n_ray: int = 96, n_light: int = 32, n_depth: int = 48) -> np.ndarray:
    """Single scattering along the ray (RGB) for the density profile ``rho(y)``, with
    ``n_ray`` nodes along the ray, ``n_light`` per side of the light and ``n_depth`` along
    each optical depth."""
    xt, wt = np.polynomial.legendre.leggauss(n_ray)
    xl, wl = np.polynomial.legendre.leggauss(n_light)
    xs, ws = np.polynomial.legendre.leggauss(n_depth)
    ta, tb = 100.0 / D1[2], 500.0 / D1[2]  # z from -200 to 200
    t, wt = ta + (xt + 1) * (tb - ta) / 2, wt * (tb - ta) / 2
    lx, wl = (xl + 1) * 50 - 50, wl * 50
    y = O1[1] + t * D1[1]
    cam = np.array([np.sum(ws * (ti - ta) / 2 * rho(O1[1] + (ta + (xs + 1) * (ti - ta) / 2) * D1[1])) for ti in t])
    z = O1[2] + t * D1[2]
    Y, Z, LX, LZ = (a[..., None, None] if a.ndim == 1 else a for a in (y, z, *np.meshgrid(lx, lx, indexing="ij")))
    r2 = LX**2 + (LIGHT_Y - Y) ** 2 + (LZ - Z) ** 2
    r = np.sqrt(r2)
    frac = np.clip((FOG_TOP - Y) / (LIGHT_Y - Y), 0, 1)  # the shadow ray's part in the fog
    # along the shadow ray the height rises linearly from y to FOG_TOP over frac * r
    shadow = np.sum(ws[:, None, None, None] * rho(Y[None] + (xs[:, None, None, None] + 1) / 2 * (FOG_TOP - Y[None]))
                    / 2, axis=0) * frac * r
    W = wt[:, None, None] * wl[None, :, None] * wl[None, None, :]
    val = np.sum(W * (Y < FOG_TOP) * np.exp(-ST * cam)[:, None, None] * SS * rho(Y) / (4 * np.pi)
                 * (LIGHT_Y - Y) / r / r2 * np.exp(-ST * shadow))
    return val * LE
