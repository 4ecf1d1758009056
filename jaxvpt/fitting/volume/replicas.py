"""Replicas: independent fits of the same targets, and their Monte Carlo error bars.

A density fit is a function of its render keys: Adam's last iterate is random, and no
formula gives its spread.  ``VolumeConfig.replicas = R`` runs ``R`` fits from the same
start with independent keys; the result is their mean, and its error bar per value is the
standard error of that mean, ``std / sqrt(R)`` with the sample standard deviation
(``ddof = 1``, unbiased for the variance since the replicas are independent).  It measures
the fit's Monte Carlo noise only: not the targets' own noise (the targets are the same in
every replica) nor the fit's bias (finite steps, the prior, what the views cannot see);
the held-out view measures those (``experiments/results/density_replicas.md``).
"""

from __future__ import annotations

from typing import Optional

import jax
import numpy as np

REPLICA_STREAM = 2_000_003  # tells replica r's key (r >= 1) from the stage and step keys of a fit


def replica_key(key, r: int):
    """Replica ``r``'s key: ``key`` itself for the first (one replica is the plain fit)."""
    return key if r == 0 else jax.random.fold_in(key, REPLICA_STREAM + r)


def combine(fits: list) -> tuple[dict, Optional[dict]]:
    """``(mean, stderr)`` of the replicas' values (a list of dicts of arrays): the mean per
    value (float32 where the values are) and its standard error, None for one replica."""
    mean = {k: np.mean([f[k] for f in fits], axis=0).astype(np.asarray(fits[0][k]).dtype) for k in fits[0]}
    if len(fits) < 2:
        return mean, None
    stderr = {k: (np.std([f[k] for f in fits], axis=0, ddof=1) / np.sqrt(len(fits))).astype(mean[k].dtype)
              for k in fits[0]}
    return mean, stderr
