"""A density grid medium: coefficients ``sigma rho(x)`` with ``rho`` a voxel grid, tracked.

``sigma_s`` and ``sigma_t`` (grey or per channel) hold where the density is 1, so the
albedo is the same everywhere; ``density`` is a ``(nz, ny, nx)`` array over the medium box
(:mod:`.grid`: Mitsuba 3's ``gridvolume`` convention).  The optical depth has no closed
form, so distances are sampled by delta tracking and shadow rays attenuated by ratio
tracking against a majorant grid (:mod:`.tracking`), both unbiased in every channel and
without truncation.  ``majorant_cells`` (static) splits the box for the majorants (None: a
quarter of the voxels per axis, 1 to 8: on ``blobs``' 16^3 grid 1^3, 2^3 and 4^3 cells render within
20% of each other, 8^3 and 16^3 cells 1.5x and 2.5x slower than 4^3, ``grid_cost.md``; a finer
split bounds a high-contrast grid more tightly);
``headroom`` scales them above the density's bound, so that no tentative collision is
certainly real (the null-collision weights' derivatives need ``1 - sigma_t rho / mu > 0``);
a batch of walks narrows to the lanes still walking down to ``narrow_to`` lanes (static:
the renderer's blocks of 1024 lanes narrow once, to 256, ``narrowing_cost.md``).

A walk's random numbers are hashed from the path's own uniforms (two per walk: the
distance's and the light sample's), so the image is a deterministic function of the key
and each walk replays from its seed.  Only ``estimator = "freeflight"`` is defined here.
``gradients`` (static) picks the derivative mode: ``"forward"`` (plain loops: ``jax.jvp``,
``jax.jacfwd``) or ``"reverse"`` (:mod:`.replay`: ``jax.grad`` with respect to every voxel,
the walks replayed in the backward pass); both render the same numbers.  The one-pass
derivatives of :func:`jaxvpt.render_derivatives` need medium lengths, which a grid does not have.
"""

from __future__ import annotations

from typing import Optional

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ...numerics.vec import V3
from ..geometry import AABB
from . import grid, replay, tracking
from .homogeneous import BoxMedium, spectrum
from .medium import Event

sg = jax.lax.stop_gradient
SHADOW_STREAM = 1  # tells a vertex's shadow walk from its distance walk


def refuse(what: str):
    raise ValueError(f"a density grid medium has no {what}: it is rendered with estimator = 'freeflight' "
                     "(delta and ratio tracking), differentiated with jax.jvp")


class GridMedium(BoxMedium):
    """Coefficients ``sigma_s rho``, ``sigma_t rho`` with ``rho`` the trilinear density of the
    grid ``density`` over the box ``bounds`` (see the module docstring)."""

    sigma_s: Float[Array, "*3"]
    sigma_t: Float[Array, "*3"]
    bounds: AABB
    density: Float[Array, "nz ny nx"]
    g: Optional[Float[Array, ""]] = None
    majorant_cells: Optional[tuple] = eqx.field(static=True, default=None)
    headroom: float = eqx.field(static=True, default=1.1)
    gradients: str = eqx.field(static=True, default="forward")
    narrow_to: int = eqx.field(static=True, default=256)
    sigma_sample: None = None  # (no proposal: tracking samples the current sigma_t)

    def __check_init__(self):
        if self.gradients not in ("forward", "reverse"):
            raise ValueError(f"GridMedium: gradients must be 'forward' (jax.jvp) or 'reverse' (jax.grad), "
                             f"got {self.gradients!r}")

    @property
    def tracked(self) -> bool:
        return True

    def majorants(self):
        """The detached majorant grid (``headroom`` times the density's bound per cell)."""
        cells = self.majorant_cells or tuple(min(max(n // 4, 1), 8) for n in self.density.shape)
        cells = tuple(min(m, n) for m, n in zip(cells, self.density.shape))
        return sg(grid.majorant_grid(self.density, cells)) * self.headroom

    def sample_event(self, estimator, o, d, a, length, u_branch, u_dist) -> Event:
        if estimator != "freeflight":
            raise ValueError(f"a density grid medium is rendered with estimator = 'freeflight' (delta tracking); "
                             f"got estimator = {estimator!r}")
        a0 = jnp.where(length > 0, a, 0.0)
        t, w, hit = self._walks(False, o, d, a0, a0 + length, tracking.seed_from_uniforms(u_branch, u_dist))
        return Event(hit, t, _channels(w, self.chromatic))

    def shadow_transmittance(self, o, d, dist, u1, u2):
        a, length = self.segment(o, d, dist)
        a0 = jnp.where(length > 0, a, 0.0)
        _, w, _ = self._walks(True, o, d, a0, a0 + length, tracking.seed_from_uniforms(u1, u2, SHADOW_STREAM))
        return _channels(w, self.chromatic)

    def _walks(self, ratio: bool, o: V3, d: V3, t0, t1, seed):
        """``(t, weight, hit)`` of a batch of walks (any batch shape): plain loops (forward mode)
        or :func:`.replay.walks` (reverse mode), the same numbers either way."""
        lo = tuple(self.bounds.lo[k] for k in range(3))
        hi = tuple(self.bounds.hi[k] for k in range(3))
        maj = self.majorants()
        sigma_s = jnp.zeros_like(self.sigma_t) if ratio else self.sigma_s
        shape = jnp.shape(t0)
        flat = [jnp.broadcast_to(v, shape).reshape(-1) for v in (o.x, o.y, o.z, d.x, d.y, d.z, t0, t1, seed)]
        if self.gradients == "reverse":
            out = replay.walks(ratio, self.narrow_to, self.density, self.sigma_t, sigma_s, maj, lo, hi,
                               jnp.stack(flat[:3], -1), jnp.stack(flat[3:6], -1), *flat[6:])
        else:
            c = tracking.walks(self.density, maj, self.sigma_t, sigma_s, lo, hi, tuple(flat[:3]), tuple(flat[3:6]),
                               *flat[6:], ratio=ratio, min_width=self.narrow_to)
            out = (jnp.where(c["hit"], c["t"], flat[7]), c["weight"], c["hit"])  # (ratio tracking never hits)
        return jax.tree.map(lambda x: x.reshape(shape + x.shape[1:]), out)

    def scattering(self, x):
        lo, hi = tuple(self.bounds.lo[k] for k in range(3)), tuple(self.bounds.hi[k] for k in range(3))
        return spectrum(self.sigma_s) * grid.density(self.density, lo, hi, x.x, x.y, x.z)

    def transmittance(self, length):
        refuse("closed-form transmittance")

    def medium_length(self, o, d, a, s):
        refuse("medium length")

    def shadow_length(self, o, d, dist):
        refuse("medium length")

    def freeflight_pdf(self, o, d, a, s):
        refuse("free-flight density for MIS (equiangular estimators)")


def _channels(w, chromatic: bool):
    """A walk's weight as the renderer multiplies it: the array (grey) or a :class:`V3`."""
    return V3(w[..., 0], w[..., 1], w[..., 2]) if chromatic else w
