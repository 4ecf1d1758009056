"""jaxvpt as a released package: the wheel holds every subpackage and the bundled scenes,
installs into a fresh environment and renders a bundled scene from another directory;
importing jaxvpt changes no global JAX setting."""

import json
import os
import shutil
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest
from helpers import ROOT

PACKAGES = sorted(p.parent.relative_to(ROOT).as_posix() for p in (ROOT / "jaxvpt").rglob("__init__.py"))
SCENES = sorted(p.name for p in (ROOT / "jaxvpt" / "scene" / "bundled").glob("*.toml"))
GRIDS = sorted(p.name for p in (ROOT / "jaxvpt" / "scene" / "bundled").glob("*.npy"))  # the scenes' density files


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    """Built from a private copy of the sources: setuptools builds in the source tree, and
    test workers building the checkout at once race for its ``build/``."""
    out, src = tmp_path_factory.mktemp("wheel"), tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    shutil.copytree(ROOT / "jaxvpt", src / "jaxvpt", ignore=shutil.ignore_patterns("__pycache__"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(src)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    (whl,) = out.glob("jaxvpt-*.whl")
    return whl


def test_the_wheel_holds_every_subpackage_and_the_bundled_scenes(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    missing = [p for p in PACKAGES if f"{p}/__init__.py" not in names]
    assert not missing, f"subpackages missing from the wheel: {missing}"
    assert len(SCENES) >= 7 and all(f"jaxvpt/scene/bundled/{s}" in names for s in SCENES)
    assert GRIDS and all(f"jaxvpt/scene/bundled/{g}" in names for g in GRIDS)
    assert not any(n.startswith(("tests/", "experiments/")) for n in names)


def test_the_installed_wheel_renders_a_bundled_scene_from_another_directory(wheel, tmp_path):
    """A fresh environment (its dependencies seen from this one's site-packages, jaxvpt from
    the wheel alone): import, load a bundled scene by name, render it, and the command line."""
    env_dir = tmp_path / "env"
    venv.EnvBuilder(system_site_packages=True, with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "-q", str(wheel)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    work = tmp_path / "elsewhere"
    work.mkdir()
    # as a user runs it: no path into the checkout, no cache, XLA's own code generator
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "XLA_FLAGS")} | {"JAXVPT_CACHE_DIR": "off"}
    code = ("import json, jax, jaxvpt; s = jaxvpt.load_scene('cornell_fog', width=4, height=3, spp=2, max_depth=2); "
            "i = jaxvpt.render(s, key=jax.random.key(0)); "
            "g = jaxvpt.load_scene('blobs').medium.density; "  # (its grid file is package data too)
            "print(json.dumps([jaxvpt.__file__, list(jaxvpt.bundled_scenes()), list(i.shape), bool((i > 0).any()), "
            "list(g.shape)]))")
    r = subprocess.run([str(py), "-c", code], cwd=work, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    where, names, shape, lit, grid = json.loads(r.stdout.strip().splitlines()[-1])
    assert Path(where).resolve().is_relative_to(env_dir.resolve()), f"imported {where}, not the installed wheel"
    assert names == [s[:-5] for s in SCENES] and shape == [3, 4, 3] and lit and grid == [16, 16, 16]
    r = subprocess.run([str(env_dir / "bin" / "jaxvpt"), "render", "nofog", "--width", "4", "--height", "3",
                        "--spp", "1", "--max-depth", "1", "-q", "-o", "out.exr"], cwd=work, env=env,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (work / "out.exr").stat().st_size > 0


CONFIG = """
import json, jax
before = dict(jax.config.values)
import jaxvpt, jaxvpt.cli
after = dict(jax.config.values)
print(json.dumps(sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))))
"""


def test_importing_jaxvpt_changes_no_jax_setting():
    r = subprocess.run([sys.executable, "-c", CONFIG], capture_output=True, text=True, env=os.environ)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout.strip().splitlines()[-1]) == []


def test_the_compilation_cache_is_turned_on_by_an_explicit_call(tmp_path):
    code = ("import jax, jaxvpt; assert not jax.config.jax_compilation_cache_dir; "
            "print(jaxvpt.enable_compilation_cache()); print(jax.config.jax_compilation_cache_dir)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env=os.environ | {"JAXVPT_CACHE_DIR": str(tmp_path / "c")})
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.split() == [str(tmp_path / "c")] * 2


def test_no_public_name_shadows_a_module():
    """Every module is reachable by its dotted name as an attribute: no function or class
    that a package exports has the name of one of its modules, and no import cycle stops
    a package from importing."""
    import importlib
    import pkgutil

    import jaxvpt

    shadowed = []
    for info in pkgutil.walk_packages(jaxvpt.__path__, "jaxvpt."):
        module = importlib.import_module(info.name)
        parent, _, name = info.name.rpartition(".")
        if getattr(importlib.import_module(parent), name, module) is not module:
            shadowed.append(info.name)
    assert not shadowed, f"shadowed by a name of their package: {shadowed}"
