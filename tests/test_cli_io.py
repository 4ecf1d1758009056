"""CLI, EXR/PNG round trips, atomic writes, mesh export."""

import os
import subprocess
import sys

import numpy as np
import pytest
from helpers import SCENES

from jaxvpt import cli, io


def test_exr_roundtrip_and_rgb_channels(tmp_path):
    img = np.random.default_rng(0).random((5, 7, 3)).astype(np.float32) * 10
    io.write_exr(tmp_path / "a.exr", img)
    assert np.array_equal(io.read_exr(tmp_path / "a.exr"), img)
    import OpenEXR

    with OpenEXR.File({"type": OpenEXR.scanlineimage}, {c: img[..., i].copy() for i, c in enumerate("RGB")}) as f:
        f.write(str(tmp_path / "sep.exr"))
    assert np.array_equal(io.read_exr(tmp_path / "sep.exr"), img)


def test_read_exr_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such file"):
        io.read_exr(tmp_path / "missing.exr")
    (tmp_path / "junk.exr").write_bytes(b"not an exr")
    with pytest.raises(ValueError, match="junk.exr: not a readable EXR"):
        io.read_exr(tmp_path / "junk.exr")


def test_atomic_write_leaves_nothing_on_interrupt(tmp_path, monkeypatch):
    import OpenEXR

    io.write_exr(tmp_path / "out.exr", np.ones((2, 2, 3), np.float32))
    before = (tmp_path / "out.exr").read_bytes()

    def boom(self, path):
        with open(path, "wb") as f:
            f.write(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(OpenEXR.File, "write", boom)
    with pytest.raises(KeyboardInterrupt):
        io.write_exr(tmp_path / "out.exr", np.zeros((2, 2, 3), np.float32))
    assert (tmp_path / "out.exr").read_bytes() == before  # old file intact
    assert sorted(os.listdir(tmp_path)) == ["out.exr"]  # no temp left behind


def test_png_preview(tmp_path):
    img = np.linspace(0, 2, 4 * 4 * 3).reshape(4, 4, 3)
    io.write_png(tmp_path / "p.png", img)
    import matplotlib.image

    png = matplotlib.image.imread(tmp_path / "p.png")
    assert png.shape[:2] == (4, 4)
    assert io.to_srgb8(np.array([0.0, 0.5, 1.0, 4.0])).tolist() == [0, 188, 255, 255]


@pytest.mark.parametrize("fmt", ["ply", "obj", "glb"])
def test_export_mesh(tmp_path, fmt):
    import trimesh

    cli.main(["export", str(SCENES / "cornell_fog.toml"), str(tmp_path / f"m.{fmt}")])
    m = trimesh.load(tmp_path / f"m.{fmt}", force="mesh")
    # 5 walls + 1 light + 2 boxes x 6 faces = 18 quads = 36 triangles
    assert len(m.faces) == 36
    assert np.allclose(m.bounds, [[0, 0, 0], [556, 548.8, 559.2]], atol=1e-3)


def test_cli_render_writes_exr_and_png(tmp_path, capsys):
    rc = cli.main([
        "render", str(SCENES / "cornell_fog.toml"), "--width", "8", "--height", "6", "--spp", "2",
        "--max-depth", "2", "-o", str(tmp_path / "r.exr"), "--png", str(tmp_path / "r.png"), "-q",
    ])
    assert rc == 0
    img = io.read_exr(tmp_path / "r.exr")
    assert img.shape == (6, 8, 3) and np.all(np.isfinite(img)) and img.max() > 0
    assert (tmp_path / "r.png").exists()
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert "M paths/s" in last and "compile" in last


def test_cli_rejects_bad_output_and_args(tmp_path):
    assert cli.main(["render", str(SCENES / "cornell_fog.toml"), "-o", str(tmp_path / "x.png")]) == 2
    r = subprocess.run([sys.executable, "-m", "jaxvpt.cli", "render", str(SCENES / "cornell_fog.toml"),
                        "--spp", "0", "-o", str(tmp_path / "x.exr")], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "jaxvpt render: error: cornell_fog.toml: spp = 0 must be >= 1"]


def test_importing_jaxvpt_leaves_the_cpu_cores_to_the_cli():
    """Nothing at import time starts JAX's backend, so the CLI can expose every core as a device."""
    import os
    import subprocess
    import sys

    code = ("import jaxvpt, jaxvpt.cli as c; c.use_all_cpu_cores(); import jax; "
            "print(len(jax.local_devices()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert int(out.stdout.strip().splitlines()[-1]) == (os.cpu_count() or 1)


def test_atomic_write_gives_an_ordinary_file_mode(tmp_path):
    """Atomically written files get 0666 minus the umask, not mkstemp's 0600."""
    umask = os.umask(0o022)
    try:
        io.write_json(tmp_path / "r.json", {"a": 1})
        assert (tmp_path / "r.json").stat().st_mode & 0o777 == 0o644
    finally:
        os.umask(umask)


def test_the_cli_leaves_a_set_device_count_alone():
    """``JAX_NUM_CPU_DEVICES`` in the environment is the user's device count, not replaced by the cores."""
    import subprocess
    import sys

    code = "import jaxvpt.cli as c; c.use_all_cpu_cores(); import jax; print(len(jax.local_devices()))"
    env = os.environ | {"JAX_NUM_CPU_DEVICES": "1"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    assert int(out.stdout.strip().splitlines()[-1]) == 1


def test_every_command_prints_its_help():
    """``--help`` of each command formats (a stray ``%`` in a help text breaks argparse)."""
    import contextlib
    import io

    from jaxvpt.cli import build_parser

    parser = build_parser()
    for name in ("render", "fit", "export"):
        out = io.StringIO()
        with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as stop:
            parser.parse_args([name, "--help"])
        assert stop.value.code == 0 and name in out.getvalue()
