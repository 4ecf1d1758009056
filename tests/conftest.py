"""Test settings: strict dtype and rank promotion; JAX's persistent compilation cache in a
temporary directory for the session (so subprocesses and notebook kernels reuse programs);
the session's shared scene, target and fit (each program compiled once)."""

import os
import shutil
import tempfile

# never the user's cache; xdist's workers inherit the controller's directory
_OWN_CACHE = None
if "JAXVPT_TEST_CACHE_DIR" not in os.environ:
    _OWN_CACHE = os.environ["JAXVPT_TEST_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxvpt-test-cache-")
os.environ["JAXVPT_CACHE_DIR"] = os.environ["JAXVPT_TEST_CACHE_DIR"]

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from helpers import DENSE4, FIT_CONFIG, FIT_SIZE, load  # noqa: E402

import jaxvpt  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")
jaxvpt.enable_compilation_cache()  # the directory above


def pytest_unconfigure(config):
    if _OWN_CACHE and not hasattr(config, "workerinput"):  # the process that made it removes it
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


@pytest.fixture(autouse=True)
def _strict_dtypes():
    with jax.numpy_dtype_promotion("strict"):
        yield


@pytest.fixture(scope="session")
def scene():
    """cornell_fog at the fit tests' size."""
    return load("cornell_fog", width=FIT_SIZE, height=FIT_SIZE)


@pytest.fixture(scope="session")
def target(scene):
    """A 512-spp render of cornell_fog's truth at the fit tests' depth (key 99)."""
    return np.asarray(jaxvpt.render(scene, key=jax.random.key(99), spp=512, max_depth=FIT_CONFIG.max_depth))


@pytest.fixture(scope="session")
def fitted(scene, target):
    """The default solver from a start 4x too dense (both coefficients), key 1."""
    return jaxvpt.fit(scene, target, init=DENSE4, config=FIT_CONFIG,
                      key=jax.random.key(1), max_steps=64)
