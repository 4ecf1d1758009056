"""Stages: intermediate results that the compiled program computes once.

XLA's CPU backend builds single-output loop fusions, and it duplicates a
shared elementwise producer into every consumer.  A bounce has many
consumers of the same few heavy values (the three components of a normal,
the three colour channels of a throughput all read the nearest hit and the
shadow ray's visibility), so without a boundary the primitive tests are
compiled into each of them: the nearest-hit search would be computed about
ten times per bounce.  ``lax.optimization_barrier`` does not help: the CPU
pipeline removes it before fusion.  A branch of ``lax.cond`` is its own
computation whose outputs are buffers, so :func:`stage` runs a function as
the taken branch of a ``cond`` on a predicate that is always true but not a
compile-time constant (the bounce index ``>= 0``).  The other branch returns
zeros and is never taken.  Semantics, vmap and autodiff are those of calling
the function; only the fusion changes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def stage(go, f, *args):
    """``f(*args)``, computed as its own stage when ``go`` is a traced True.

    ``go`` must be true; where it is a Python bool (outside the bounce loop)
    this is a plain call.
    """
    if isinstance(go, bool):
        return f(*args)

    def skip(*a):
        return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(f, *a))

    return jax.lax.cond(go, f, skip, *args)
