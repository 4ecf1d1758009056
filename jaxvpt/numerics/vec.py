"""Three-vectors as a pytree of three same-shaped component arrays.

Every vector inside the renderer is a :class:`V3` ``(x, y, z)`` whose
components are arrays of the batch shape (or scalars for constants).  Keeping
components as separate arrays (structure of arrays) lets XLA's CPU backend
fuse a whole bounce into straight-line elementwise loops: a ``(3, N)`` array
would be built with ``concatenate`` and read back with ``slice``, and each
of those ends a fusion and costs a round trip through memory.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array


class V3(NamedTuple):
    x: Array
    y: Array
    z: Array

    @staticmethod
    def of(a) -> "V3":
        """From an array whose leading axis has length 3 (e.g. a ``(3,)`` leaf)."""
        return V3(a[0], a[1], a[2])

    def stack(self, axis: int = 0) -> Array:
        x, y, z = jnp.broadcast_arrays(self.x, self.y, self.z)
        return jnp.stack([x, y, z], axis=axis)

    def __add__(self, o):
        o = _lift(o)
        return V3(self.x + o.x, self.y + o.y, self.z + o.z)

    __radd__ = __add__

    def __sub__(self, o):
        o = _lift(o)
        return V3(self.x - o.x, self.y - o.y, self.z - o.z)

    def __rsub__(self, o):
        return _lift(o) - self

    def __neg__(self):
        return V3(-self.x, -self.y, -self.z)

    def __mul__(self, s):
        if isinstance(s, V3):
            return V3(self.x * s.x, self.y * s.y, self.z * s.z)
        return V3(self.x * s, self.y * s, self.z * s)

    __rmul__ = __mul__

    def __truediv__(self, s):
        return V3(self.x / s, self.y / s, self.z / s)

    def map(self, f) -> "V3":
        return V3(f(self.x), f(self.y), f(self.z))


def _lift(o) -> V3:
    return o if isinstance(o, V3) else V3(o, o, o)


def where(cond, a: V3, b: V3) -> V3:
    a, b = _lift(a), _lift(b)
    return V3(jnp.where(cond, a.x, b.x), jnp.where(cond, a.y, b.y), jnp.where(cond, a.z, b.z))


def select(cond, a, b):
    """``jnp.where`` for arrays or :class:`V3` spectra (a V3 where either is one)."""
    return where(cond, a, b) if isinstance(a, V3) or isinstance(b, V3) else jnp.where(cond, a, b)


def dot(a: V3, b: V3):
    return a.x * b.x + a.y * b.y + a.z * b.z


def cross(a: V3, b: V3) -> V3:
    return V3(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x)


def norm(a: V3):
    return jnp.sqrt(dot(a, a))


def normalize(a: V3) -> V3:
    """Unit vector; the zero vector maps to zero (no NaN, also in gradients)."""
    n2 = dot(a, a)
    ok = n2 > 0
    return a * jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, n2, 1.0)), 0.0)


def orthonormal_basis(n: V3) -> tuple[V3, V3]:
    """Two unit tangents ``(s, t)`` with ``(s, t, n)`` right-handed.

    Branchless construction of Duff et al. (2017), valid for any unit ``n``.
    """
    sign = jnp.where(n.z >= 0, 1.0, -1.0).astype(jnp.result_type(n.z))
    a = -1.0 / (sign + n.z)
    b = n.x * n.y * a
    s = V3(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x)
    t = V3(b, sign + n.y * n.y * a, -n.y)
    return s, t


def to_world(local: V3, n: V3) -> V3:
    """Map a vector given in the frame (s, t, n) of :func:`orthonormal_basis`."""
    s, t = orthonormal_basis(n)
    return s * local.x + t * local.y + n * local.z
