"""The README's commands and Python run as written, at a tiny size.

Shell blocks run in a fresh, empty directory (``pip install`` and the test
command itself are skipped; the scenes are the bundled ones, by name); every ``jaxvpt render`` / ``jaxvpt fit``
gets a tiny size appended (argparse keeps the last value).  Python blocks run
one after another in one namespace, with image sizes and step counts shrunk.
The fits use the fit tests' size and settings, so they load the session's
compiled step.
"""

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import FIT_CONFIG, FIT_SIZE

ROOT = Path(__file__).resolve().parents[1]
N = str(FIT_SIZE)
TINY = {"render": ["--width", N, "--height", N, "--spp", "4", "--max-depth", "8", "-q"],  # (one program)
        "fit": ["--max-steps", "2", "--no-progress", "--spp", str(FIT_CONFIG.spp),
                "--max-depth", str(FIT_CONFIG.max_depth)]}
SHRINK = [(r"width=\d+", f"width={N}"), (r"height=\d+", f"height={N}"), (r"max_steps=\d+", "max_steps=2"),
          (r"max_depth=64, rr_depth=3", "max_depth=3"), (r"spp=256", "spp=8"),
          (r"jaxvpt\.fit\(scene, target, ", "jaxvpt.fit(scene, target, max_steps=2, config=FIT_CONFIG, "),
          (r"jaxvpt\.fit_setup\(scene, target, ", "jaxvpt.fit_setup(scene, target, config=FIT_CONFIG, ")]


def blocks(text: str, lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", text, flags=re.S | re.M)


README = (ROOT / "README.md").read_text()


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("readme")


def shell_commands():
    """``(words, background)`` of every ``jaxvpt`` command (a line ending in ``&`` runs
    in the background, beside the next ones)."""
    for block in blocks(README, "sh"):
        for line in block.strip().splitlines():
            background = line.rstrip().endswith("&") and not line.rstrip().endswith("&&")
            for cmd in line.rstrip().rstrip("&").split("&&"):
                words = shlex.split(cmd)
                if words and words[0] == "jaxvpt":
                    yield words, background


def _free_port() -> str:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return str(s.getsockname()[1])


def test_readme_has_the_two_commands_and_examples():
    sh = blocks(README, "sh")
    assert sh[0].startswith("pip install -e . && jaxvpt render")
    assert sh[1].strip() == "pip install -e '.[test]' && pytest -q"
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert "python3 -m pip install -q -e '.[test]'" in ci and ci[-1] == "python3 -m pytest -q"
    assert len(blocks(README, "python")) >= 3 and len(list(shell_commands())) >= 3
    assert any(background for _, background in shell_commands())  # (the two-process example)


def test_readme_shell_and_python_run(workdir, monkeypatch):
    port, pending = _free_port(), []  # (the README's coordinator port may be taken here)
    env = os.environ | {"COLUMNS": "100", "JAX_NUM_CPU_DEVICES": "1"}
    for words, background in shell_commands():
        words = [w.replace("127.0.0.1:12345", f"127.0.0.1:{port}") for w in words]
        run = subprocess.Popen([sys.executable, "-m", "jaxvpt.cli", *words[1:], *TINY.get(words[1], [])], cwd=workdir,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        pending.append((words, run))
        if not background:
            for words, run in pending:
                _, err = run.communicate(timeout=900)
                assert run.returncode == 0, f"{shlex.join(words)}:\n{err}"
            pending = []
    monkeypatch.chdir(workdir)
    namespace = {"FIT_CONFIG": FIT_CONFIG}
    for block in blocks(README, "python"):
        for pattern, repl in SHRINK:
            block = re.sub(pattern, repl, block)
        exec(compile(block, "README.md", "exec"), namespace)
    assert namespace["image"].shape == (FIT_SIZE, FIT_SIZE, 3) and namespace["J"].shape == (FIT_SIZE, FIT_SIZE, 3, 2)
    assert set(namespace["result"].values) == {"sigma_s", "sigma_t"}
    assert set(namespace["hg"].values) == {"sigma_s", "sigma_t", "g"}
    assert set(namespace["photo"].values) == {"sigma_s", "sigma_t", "exposure"}
    assert len(namespace["rgb"].values["sigma_t"]) == 3
    assert float(namespace["sigma_t"]) > 0
    assert namespace["smoke"].density.shape == (16, 16, 16) and len(namespace["smoke"].history["loss"]) == 2
