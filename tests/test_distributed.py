"""Renders and fits past one device: two CPU devices in one process, and two
processes on localhost joined by ``jax.distributed``, give the one-device image
and fit; a run that loses a process stops with a clear error instead of hanging."""

import json
import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from helpers import ROOT, SCENES

from jaxvpt import io
from jaxvpt.runtime.distributed import DistributedError, launch_settings

RENDER = ["render", str(SCENES / "cornell_fog.toml"), "--width", "16", "--height", "16", "--spp", "8", "-q",
          "--seed", "3"]
ENV = os.environ | {"JAX_NUM_CPU_DEVICES": "1", "PYTHONUNBUFFERED": "1"}


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _jaxvpt(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "jaxvpt.cli", *args], cwd=ROOT, env=ENV, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kw)


def test_launch_settings_from_flags_and_environment():
    """Flags, else JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID, else a
    Slurm or Open MPI job of several tasks (JAX detects the rest), else one process;
    incomplete or impossible settings are refused with what to give."""
    assert launch_settings(environ={}) is None
    assert launch_settings("127.0.0.1:1234", 2, 1, environ={}) == dict(coordinator="127.0.0.1:1234",
                                                                       num_processes=2, process_id=1)
    env = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:99", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "3"}
    assert launch_settings(environ=env)["process_id"] == 3
    assert launch_settings(environ={"SLURM_STEP_NUM_TASKS": "8"})["launcher"] == "Slurm"
    assert launch_settings(environ={"SLURM_STEP_NUM_TASKS": "1"}) is None
    for args, words in [(("127.0.0.1:1234", 2, None), "all three"), (("localhost", 2, 0), "HOST:PORT"),
                        (("127.0.0.1:1234", 2, 2), "from 0 to 1")]:
        with pytest.raises(DistributedError, match=words):
            launch_settings(*args, environ={})
    with pytest.raises(DistributedError, match="JAX_NUM_PROCESSES"):
        launch_settings(environ={"JAX_NUM_PROCESSES": "two"})


TWO_DEVICES = """
import jax, jax.numpy as jnp, numpy as np, equinox as eqx
jax.config.update("jax_num_cpu_devices", 2)
import jaxvpt
scene = jaxvpt.load_scene("scenes/cornell_fog.toml", width=16, height=16, spp=8, chunk=256)
key, one = jax.random.key(3), jax.devices()[:1]
a, b = jaxvpt.render_stats(scene, key=key, devices=one), jaxvpt.render_stats(scene, key=key)
assert len(b.mean.sharding.device_set) == 2
c = jaxvpt.render_progressive(scene, key=key, progress=False, group=3)  # groups of 3 chunks, the last one short
for x in (b, c):
    np.testing.assert_allclose(np.asarray(x.mean), np.asarray(a.mean), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(x.stderr), np.asarray(a.stderr), rtol=1e-4, atol=1e-6)
def total(st, devices=None):
    return jaxvpt.render(eqx.tree_at(lambda s: s.medium.sigma_t, scene, st), key=key, devices=devices).sum()
g1, g2 = jax.grad(total)(jnp.float32(1e-3), one), jax.grad(total)(jnp.float32(1e-3))
np.testing.assert_allclose(float(g2), float(g1), rtol=1e-5)
print("same")
"""


def test_two_devices_in_one_process_give_the_one_device_image():
    """With two CPU devices, render, render_stats and render_progressive split the paths
    in one program per call and give the one-device image and errors (to float
    rounding); so does the gradient."""
    out = subprocess.run([sys.executable, "-c", TWO_DEVICES], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0 and out.stdout.strip().endswith("same"), out.stderr[-2000:]


def test_two_processes_give_the_one_process_image(tmp_path):
    """``jaxvpt render`` in two processes on localhost (one CPU device each): process 0
    writes the image one process renders with the same seed; process 1 writes nothing."""
    flags = ["--coordinator", f"127.0.0.1:{_port()}", "--num-processes", "2"]
    procs = [_jaxvpt(*RENDER, "-o", str(tmp_path / f"p{i}.exr"), *flags, "--process-id", str(i)) for i in (0, 1)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs[0][1][-2000:] + outs[1][1][-2000:]
    single = _jaxvpt(*RENDER, "-o", str(tmp_path / "one.exr"))
    _, err = single.communicate(timeout=600)
    assert single.returncode == 0, err[-2000:]
    assert "wrote" in outs[0][0] and "wrote" not in outs[1][0] and not (tmp_path / "p1.exr").exists()
    one, two = io.read_exr(tmp_path / "one.exr"), io.read_exr(tmp_path / "p0.exr")
    np.testing.assert_allclose(two, one, rtol=1e-5, atol=1e-6)


def test_two_processes_fit_as_one(tmp_path):
    """``jaxvpt fit`` in two processes (one CPU device each) makes the decisions one
    process makes with the same seed: the same iterates, renders and estimate (to float
    rounding); only process 0 writes the JSON."""
    target = tmp_path / "target.exr"
    make = _jaxvpt(*RENDER[:-2], "--spp", "64", "--max-depth", "4", "--seed", "9", "-o", str(target))
    assert make.wait(timeout=600) == 0
    fit = ["fit", str(target), "--scene", str(SCENES / "cornell_fog.toml"), "--spp", "2", "--max-depth", "4",
           "--max-steps", "6", "--init", "sigma_s=1.2e-3,sigma_t=1.5e-3", "--no-progress"]
    flags = ["--coordinator", f"127.0.0.1:{_port()}", "--num-processes", "2"]
    procs = [_jaxvpt(*fit, "--json", str(tmp_path / f"p{i}.json"), *flags, "--process-id", str(i)) for i in (0, 1)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs[0][1][-2000:] + outs[1][1][-2000:]
    single = _jaxvpt(*fit, "--json", str(tmp_path / "one.json"))
    assert single.wait(timeout=600) == 0
    assert not (tmp_path / "p1.json").exists() and "sigma_s" not in outs[1][0]
    one, two = (json.loads((tmp_path / f).read_text()) for f in ("one.json", "p0.json"))
    assert (one["iterations"], one["renders"]) == (two["iterations"], two["renders"])
    flat = lambda r: np.array([[v[p] for p in ("sigma_s", "sigma_t")] for v in r["value_history"]])  # noqa: E731
    np.testing.assert_allclose(flat(two), flat(one), rtol=1e-4)


def test_a_process_that_dies_stops_the_others_with_a_clear_error(tmp_path):
    """Killing one of two rendering processes makes the other exit within a bounded time,
    saying that it lost a process of the run (code 3; or, if it died before the join, that
    the run could not start; or JAX's abort after the heartbeat timeout, naming a dead
    task), and it writes no image."""
    flags = ["--coordinator", f"127.0.0.1:{_port()}", "--num-processes", "2", "--join-timeout", "30"]
    # (long enough that the kill comes mid-run on a fast machine too: 4096 spp finished within 15 s)
    big = [a if a not in ("16", "8") else {"16": "64", "8": "65536"}[a] for a in RENDER]
    p0 = _jaxvpt(*big, "-o", str(tmp_path / "p0.exr"), *flags, "--process-id", "0")
    p1 = _jaxvpt(*big, "-o", str(tmp_path / "p1.exr"), *flags, "--process-id", "1")
    time.sleep(15)  # (joined and compiling or rendering: a 64x64, 65536 spp render takes far longer)
    p1.kill()
    _, err = p0.communicate(timeout=180)  # (a hang fails here)
    p1.communicate()
    # in a collective: our message and code 3; elsewhere (e.g. compiling): JAX's coordination
    # service aborts it once the dead one has missed its heartbeats (30 s), saying so
    ours = p0.returncode == 3 and ("lost contact with another process" in err or "could not join" in err)
    jax_abort = p0.returncode in (-6, 134) and "another task died" in err
    assert ours or jax_abort, f"exit code {p0.returncode}:\n{err[-3000:]}"
    assert not (tmp_path / "p0.exr").exists()
