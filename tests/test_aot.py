"""The stored executables (jaxvpt.aot): a later process loads and runs what an
earlier one compiled, also when JAX's own cache already held the program."""

import json
import os
import subprocess
import sys

SCRIPT = """
import json, sys
import jax, jax.numpy as jnp
import jaxvpt
from jaxvpt.runtime import aot
jaxvpt.enable_compilation_cache()  # $JAXVPT_CACHE_DIR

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
import jaxvpt
from jaxvpt.runtime import aot
jaxvpt.enable_compilation_cache()  # $JAXVPT_CACHE_DIR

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


SPREAD = """
import json
import jax, jax.numpy as jnp
jax.config.update("jax_num_cpu_devices", 2)
import jaxvpt
from jaxvpt.runtime import aot, devices
jaxvpt.enable_compilation_cache()  # $JAXVPT_CACHE_DIR

devs = tuple(jax.devices())

def spread(x):  # one program on both devices: each adds its half of the range
    return devices.spread(lambda start, count, x: x * count + 0.0 * start, devs, 4, x)

def plain(x):
    return x.sum() * 2.0

like = jax.ShapeDtypeStruct((3,), jnp.float32)
x = jax.device_put(jnp.arange(3.0), devs[0])  # (an argument on one device, as a fit's state is)
t = aot.prepare([("aot-spread", spread, (x,), like, devices.replicated(devs))])
a = aot.compiled("aot-spread", spread, (x,), like, devices.replicated(devs))
b = aot.compiled("aot-plain", plain, (a,), jax.ShapeDtypeStruct((), jnp.float32))
print(json.dumps([a.tolist(), float(b), t["compile"] > 0]))
"""


def test_programs_on_two_devices_store_and_load(tmp_path):
    """In a process with two devices, a program spread over both and a one-device program
    that takes its output compile, store, and load in a later process (each on the devices
    it was compiled for, its arguments moved there), and with the cache off compile the same
way and store nothing."""
    env = os.environ | {"JAXVPT_CACHE_DIR": str(tmp_path)}
    runs = [subprocess.run([sys.executable, "-c", SPREAD], env=env, capture_output=True, text=True) for _ in range(2)]
    for out in runs:
        assert out.returncode == 0, out.stderr[-2000:]
    # the first process compiles (prepare), the second loads
    assert [json.loads(o.stdout.strip().splitlines()[-1]) for o in runs] == [[[0.0, 4.0, 8.0], 24.0, True],
                                                                             [[0.0, 4.0, 8.0], 24.0, False]]
    assert len(list(tmp_path.glob("aot-*.xla"))) == 2
    # with the cache off the same executables are compiled and kept in memory, their arguments moved the same way
    off = subprocess.run([sys.executable, "-c", SPREAD], env=os.environ | {"JAXVPT_CACHE_DIR": "off"},
                         capture_output=True, text=True, cwd=tmp_path)
    assert off.returncode == 0, off.stderr[-2000:]
    assert json.loads(off.stdout.strip().splitlines()[-1]) == [[0.0, 4.0, 8.0], 24.0, True]
    assert len(list(tmp_path.glob("aot-*.xla"))) == 2


LAPACK = """
import json
import jax, jax.numpy as jnp
import jaxvpt
from jaxvpt.runtime import aot
jaxvpt.enable_compilation_cache()  # $JAXVPT_CACHE_DIR

def fn(x):  # LAPACK calls on the CPU, as the solver's update has for three or more values
    a = x @ x.T + jnp.eye(3)
    return jnp.linalg.eigh(a)[0].sum() + jnp.linalg.inv(a).sum()

x = jnp.arange(9.0, dtype=jnp.float32).reshape(3, 3) / 10
print(json.dumps(float(aot.compiled("aot-lapack", fn, (x,), jax.ShapeDtypeStruct((), jnp.float32)))))
"""


def test_stored_executable_with_lapack_calls_runs_in_a_later_process(tmp_path):
    """A process that only loads an executable calling LAPACK runs it (JAX sets its LAPACK
    kernels up when it lowers such an op; without that the loaded program crashed)."""
    env = os.environ | {"JAXVPT_CACHE_DIR": str(tmp_path)}
    runs = [subprocess.run([sys.executable, "-c", LAPACK], env=env, capture_output=True, text=True) for _ in range(2)]
    assert [r.returncode for r in runs] == [0, 0], runs[-1].stderr[-2000:]
    assert len(list(tmp_path.glob("aot-lapack-*.xla"))) == 1
    assert runs[0].stdout.strip().splitlines()[-1] == runs[1].stdout.strip().splitlines()[-1]


def test_stored_programs_are_named_by_all_of_jaxvpts_source():
    """A stored program's name hashes every module of the package (a change anywhere, in
    the solver as in the runtime, compiles anew instead of loading a stale program)."""
    import jaxvpt
    from jaxvpt.runtime import aot

    root = os.path.dirname(jaxvpt.__file__)
    modules = {os.path.relpath(p, root) for p in aot.source_files()}
    for d, _, files in os.walk(root):
        for f in files:
            if f.endswith(".py"):
                assert os.path.relpath(os.path.join(d, f), root) in modules
    assert os.path.join("fitting", "solver", "stochastic_gn.py") in modules
