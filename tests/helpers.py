"""Shared test helpers: scene builders, statistical comparisons."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from scipy import special

import jaxvpt
from jaxvpt import walks
from jaxvpt.numerics.vec import V3
from jaxvpt.rendering import accumulate as render_mod

ROOT = Path(__file__).resolve().parent.parent
SCENES = ROOT / "scenes"
FIT_SIZE = 16
FIT_CONFIG = jaxvpt.FitConfig(spp=4, max_depth=6)  # every fit test renders with these: one program
DENSE4 = {"sigma_s": 3.2e-3, "sigma_t": 4e-3}  # the fit tests' start: 4x cornell_fog's truth (equiangular renders)
# the size of every render whose test needs no size of its own: tests share its programs
TINY = dict(width=8, height=8, spp=4, max_depth=4)


def scene_dict(name: str = "cornell_fog") -> dict:
    return tomllib.loads((SCENES / f"{name}.toml").read_text())


def load(name: str = "cornell_fog", **kw) -> jaxvpt.Scene:
    return jaxvpt.load_scene(SCENES / f"{name}.toml", **kw)


def tiny(name: str = "cornell_fog", **kw) -> jaxvpt.Scene:
    """A bundled scene at the shared test size :data:`TINY` (``kw`` overrides settings)."""
    return load(name, **(TINY | kw))


# ----------------------------------------------------------------------------- AD, one program per structure


# the values the AD tests differentiate, by name; g and the exposure where the scene has them
AD_VALUES = (
    ("sigma_s", lambda s: s.medium.sigma_s),
    ("sigma_t", lambda s: s.medium.sigma_t),
    ("quads_albedo", lambda s: s.quads.albedo),
    ("boxes_albedo", lambda s: s.boxes.albedo),
    ("radiance", lambda s: s.lights.radiance),
    ("g", lambda s: s.medium.g),
    ("scale_height", lambda s: getattr(s.medium, "scale_height", None)),
    ("base_y", lambda s: getattr(s.medium, "base", None)),
    ("exposure", lambda s: s.camera.exposure),
)


def ad_names(scene) -> tuple:
    """The names of :func:`ad_leaves`, in their order."""
    return tuple(n for n, get in AD_VALUES if get(scene) is not None)


def ad_leaves(scene) -> tuple:
    """The values of :data:`AD_VALUES` that ``scene`` has."""
    return tuple(get(scene) for _, get in AD_VALUES if get(scene) is not None)


def _image_of(scene, key):
    return lambda xs: jaxvpt.render(eqx.tree_at(ad_leaves, scene, xs), key=key)


@eqx.filter_jit
def image_jvp(scene, key, tangents):
    """AD's image and its derivative along ``tangents`` (one per :func:`ad_leaves`):
    every forward-mode test of a scene structure shares this one program."""
    return jax.jvp(_image_of(scene, key), (ad_leaves(scene),), (tangents,))


@eqx.filter_jit
def image_sum_grad(scene, key):
    """Reverse mode: the gradient of the image's sum with respect to each of :func:`ad_leaves`."""
    return jax.grad(lambda xs: _image_of(scene, key)(xs).sum())(ad_leaves(scene))


def along(scene, **parts):
    """Tangents for :func:`image_jvp`: ``parts`` for the values named (:func:`ad_names`),
    zero for the others."""
    names = ad_names(scene)
    assert set(parts) <= set(names), parts
    return tuple(jnp.broadcast_to(jnp.asarray(parts.get(n, 0.0), x.dtype), x.shape)
                 for n, x in zip(names, ad_leaves(scene)))


def generic_tangents(scene, seed: int = 0):
    """Tangents that move every value of :func:`ad_leaves` (a derivative along them is
    finite only if every partial derivative is)."""
    rng = np.random.default_rng(seed)
    return tuple(jnp.asarray(rng.uniform(0.5, 1.5, np.shape(x)), x.dtype) for x in ad_leaves(scene))


def with_values(scene, **kw):
    """A copy of ``scene`` with some medium/camera values replaced (same structure)."""
    for k, v in kw.items():
        if k in ("sigma_s", "sigma_t"):
            scene = eqx.tree_at(lambda s, k=k: getattr(s.medium, k), scene, jnp.asarray(v, jnp.float32))
        elif k in ("eye", "look_at"):
            scene = eqx.tree_at(lambda s, k=k: getattr(s.camera, k), scene, jnp.asarray(v, jnp.float32))
        else:
            raise KeyError(k)
    return scene


def sidak_alpha(n: int, alpha: float) -> float:
    return 1.0 - (1.0 - alpha) ** (1.0 / n)


def two_sided_p(z):
    return special.erfc(np.abs(z) / np.sqrt(2.0))


def assert_agree(m1, se1, m2, se2, alpha: float = 1e-3, what: str = ""):
    """Per-entry z-test that two Monte Carlo means estimate the same value.

    Sidak-corrected over all entries (familywise error ``alpha``).  Entries
    where both standard errors are zero must agree exactly (up to float32).
    """
    m1, se1, m2, se2 = (np.asarray(a, np.float64).ravel() for a in (m1, se1, m2, se2))
    se = np.sqrt(se1**2 + se2**2)
    exact = se == 0
    assert np.allclose(m1[exact], m2[exact], rtol=1e-5, atol=1e-7), f"{what}: zero-variance entries differ"
    z = (m1[~exact] - m2[~exact]) / se[~exact]
    p = two_sided_p(z)
    thr = sidak_alpha(max(len(p), 1), alpha)
    worst = int(np.argmin(p)) if len(p) else None
    assert len(p) == 0 or p.min() >= thr, (
        f"{what}: worst |z| = {abs(z[worst]):.2f} (p = {p[worst]:.2e} < {thr:.2e}), "
        f"values {m1[~exact][worst]:.5g} vs {m2[~exact][worst]:.5g}"
    )
    return z


def trace_ray(scene, origin, direction, n: int, key, chunk: int = 1 << 14):
    """Mean and standard error of the radiance along one ray, from n paths."""
    seeds = render_mod.path_seeds(scene, key)

    @jax.jit
    def run(start):
        idx = start + jnp.arange(chunk, dtype=jnp.uint32)
        o = V3(*(jnp.full(chunk, c, jnp.float32) for c in origin))
        d = np.asarray(direction, np.float64)
        d = d / np.linalg.norm(d)
        dd = V3(*(jnp.full(chunk, c, jnp.float32) for c in d))
        L = walks.trace(scene, o, dd, seeds[1:], idx).stack(axis=-1)
        return L.sum(0), (L * L).sum(0)

    s = np.zeros(3)
    s2 = np.zeros(3)
    for i in range(n // chunk):
        a, b = run(jnp.uint32(i * chunk))
        s += np.asarray(a, np.float64)
        s2 += np.asarray(b, np.float64)
    m = s / n
    var = (s2 / n - m * m) * n / (n - 1)
    return m, np.sqrt(np.maximum(var, 0) / n)


def stats(scene, seed: int = 0, **kw):
    r = jaxvpt.render_stats(scene, key=jax.random.key(seed), **kw)
    return np.asarray(r.mean), np.asarray(r.stderr)


def deep(d):
    return copy.deepcopy(d)
