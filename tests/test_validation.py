"""Every validation error: one test each, asserting the message."""

import subprocess
import sys

import pytest
from helpers import SCENES, deep, scene_dict

import jaxvpt


def _set(d, path, value):
    keys = path.split(".")
    for k in keys[:-1]:
        d = d[int(k)] if k.isdigit() else d[k]
    last = keys[-1]
    if value is _DEL:
        del d[last]
    elif last.isdigit():
        d[int(last)] = value
    else:
        d[last] = value


_DEL = object()

CASES = [
    ("medium.sigma_s", 0.002, "cornell_fog.toml: medium.sigma_s = 0.002 exceeds medium.sigma_t = 0.001"),
    ("medium.sigma_t", -1.0, "medium.sigma_t = -1.0 must be >= 0"),
    ("medium.sigma_s", "a lot", "medium.sigma_s = 'a lot' must be a number"),
    ("medium.sigma_t", float("nan"), "medium.sigma_t = nan must be finite"),
    ("medium.box_min", [0, 0], "medium.box_min = [0, 0] must be a list of 3 numbers"),
    ("medium.box_max", [556.0, 0.0, 559.2], "must be below medium.box_max"),
    ("medium.colour", 1, "unknown key medium.colour"),
    ("medium.g", 1.0, "medium.g = 1.0 must be < 1"),
    ("medium.g", -1, "medium.g = -1 must be > -1"),
    ("medium.g", "forward", "medium.g = 'forward' must be a number"),
    ("medium.scale_height", 0.0, "medium.scale_height = 0.0 must be > 0"),
    ("medium.scale_height", -250, "medium.scale_height = -250 must be > 0"),
    ("medium.scale_height", "tall", "medium.scale_height = 'tall' must be a number"),
    ("medium.scale_height", float("inf"), "medium.scale_height = inf must be finite"),
    ("medium.base_y", 100.0, "medium.base_y is where height fog has its sigma_s and sigma_t; it needs"),
    ("quad.0.albedo", [0.8, 1.2, 0.8], "quad[0].albedo[1] = 1.2 must be <= 1"),
    ("quad.1.albedo", [-0.1, 0.5, 0.5], "quad[1].albedo[0] = -0.1 must be >= 0"),
    ("quad.2.edge2", [1112.0, 0.0, 0.0], "quad[2]: edge1 and edge2 span zero area"),
    ("box.0.size", [166.0, 0.0, 166.0], "box[0].size = [166.0, 0.0, 166.0] must be positive"),
    ("box.1.center", [278.0, 273.0, -900.0], "camera.eye [278.0, 273.0, -900.0] is inside box[1]"),
    ("light.edge1", [0.0, 0.0, 0.0], "light: edge1 and edge2 span zero area (a light must have positive area)"),
    ("light.radiance", [15.0, -1.0, 5.0], "light.radiance[1] = -1.0 must be >= 0"),
    ("light", _DEL, "missing key <top>.light"),
    ("camera.fov", 180.0, "camera.fov = 180.0 must be < 180"),
    ("camera.fov", 0, "camera.fov = 0 must be > 0"),
    ("camera.look_at", [278.0, 273.0, -900.0], "camera.look_at equals camera.eye"),
    ("camera.up", [0.0, 0.0, 1.0], "camera.up is parallel to the viewing direction"),
    ("width", 0, "width = 0 must be >= 1"),
    ("height", 2.5, "height = 2.5 must be an integer"),
    ("spp", True, "spp = True must be an integer"),
    ("max_depth", -1, "max_depth = -1 must be >= 0"),
    ("estimator", "magic", "estimator = 'magic' must be one of seed, freeflight"),
    ("colour", "blue", "unknown key <top>.colour"),
]


@pytest.mark.parametrize("path,value,message", CASES,
                         ids=[c[0] + ("=deleted" if c[1] is _DEL else "=" + repr(c[1])) for c in CASES])
def test_validation_error(path, value, message):
    d = deep(scene_dict())
    _set(d, path, value)
    with pytest.raises(jaxvpt.SceneError) as e:
        jaxvpt.scene_from_dict(d, "cornell_fog.toml")
    assert message in str(e.value)
    assert str(e.value).startswith("cornell_fog.toml: ")


def test_bad_override():
    with pytest.raises(jaxvpt.SceneError, match="cornell_fog.toml: spp = 0 must be >= 1"):
        jaxvpt.load_scene(SCENES / "cornell_fog.toml", spp=0)
    with pytest.raises(jaxvpt.SceneError, match="unknown setting colour"):
        jaxvpt.load_scene(SCENES / "cornell_fog.toml", colour=1)


def test_render_override_validated():
    s = jaxvpt.load_scene(SCENES / "cornell_fog.toml", width=2, height=2)
    with pytest.raises(jaxvpt.SceneError, match="estimator = 'nope' must be one of"):
        jaxvpt.render(s, key=__import__("jax").random.key(0), estimator="nope")


def test_unreadable_and_malformed(tmp_path):
    with pytest.raises(jaxvpt.SceneError, match="cannot read scene file"):
        jaxvpt.load_scene(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("width = = 3")
    with pytest.raises(jaxvpt.SceneError, match="bad.toml: not valid TOML"):
        jaxvpt.load_scene(bad)


def test_cli_bad_input_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((SCENES / "cornell_fog.toml").read_text().replace("sigma_s = 0.8e-3", "sigma_s = 0.002"))
    r = subprocess.run(
        [sys.executable, "-m", "jaxvpt.cli", "render", str(bad), "-o", str(tmp_path / "x.exr")],
        capture_output=True, text=True,
    )
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "medium.sigma_s = 0.002 exceeds medium.sigma_t = 0.001" in lines[0]
    assert not (tmp_path / "x.exr").exists()
