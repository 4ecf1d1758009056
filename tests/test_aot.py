"""The stored executables (jaxvpt.aot): a later process loads and runs what an
earlier one compiled, also when JAX's own cache already held the program."""

import json
import os
import subprocess
import sys

SCRIPT = """
import json, sys
import jax, jax.numpy as jnp
from jaxvpt import aot

def fn(key, x):
    u = jax.random.uniform(key, (256,))
    return jnp.where(u > 0.5, jnp.sin(x * u), jnp.cos(x + u).astype(jnp.float16).astype(jnp.float32)).sum()

out = aot.compiled("aot-test", fn, (jax.random.key(3), jnp.float32(0.25)), jax.ShapeDtypeStruct((), jnp.float32))
print(json.dumps(float(out)))
"""


def _run(cache):
    env = os.environ | {"JAXVPT_CACHE_DIR": str(cache)}
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_stored_executable_loads_in_a_later_process(tmp_path):
    first = _run(tmp_path)
    stored = list(tmp_path.glob("aot-test-*.xla"))
    assert len(stored) == 1 and stored[0].stat().st_mode & 0o777 == 0o600
    stamp = stored[0].stat().st_mtime_ns
    assert _run(tmp_path) == first and stored[0].stat().st_mtime_ns == stamp  # loaded, not compiled anew
    # without the stored file the program compiles again (whatever JAX's cache holds) and the
    # file it stores then runs in the next process
    stored[0].unlink()
    assert _run(tmp_path) == first
    assert _run(tmp_path) == first and len(list(tmp_path.glob("aot-test-*.xla"))) == 1


REPEAT = """
import json
import jax, jax.numpy as jnp
from jaxvpt import aot

def fn(x, c, flag):
    return (x * c).sum() + (1.0 if flag else 0.0)

like = jax.ShapeDtypeStruct((), jnp.float32)
calls = [(jnp.ones(3), 2.0, False), (jnp.ones(3), 3.0, False), (jnp.ones(5), 2.0, False), (jnp.ones(3), 2.0, True)]
print(json.dumps([float(aot.compiled("aot-repeat", fn, args, like)) for args in calls]))
"""


def test_repeated_calls_follow_new_values_shapes_and_static_arguments(tmp_path):
    """Later calls of the same program take their arrays and floats anew; a new shape or
    static argument is another program."""
    env = os.environ | {"JAXVPT_CACHE_DIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", REPEAT], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1]) == [6.0, 9.0, 10.0, 7.0]
    assert len(list(tmp_path.glob("aot-repeat-*.xla"))) == 3
