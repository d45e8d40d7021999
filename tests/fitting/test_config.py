"""Config files: a valid TOML loads with its defaults; every mistake is one clear line naming file and key."""
from pathlib import Path

import pytest

import materials  # noqa: F401
from fitting import ConfigError, load_config, run_fit_command

GOOD = """
[scene]
preset = "pbr_spheres"
environment = "sky"

[target]
views = 6
resolution = 64

[fit]
params = ["roughness"]
iterations = 50

[fit.init]
roughness = 0.4
"""


def write(tmp_path, text, name="fit.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_good_config_loads_with_defaults(tmp_path):
    config = load_config(write(tmp_path, GOOD))
    assert config.scene.preset == "pbr_spheres"
    assert config.target.resolution == [64, 64]
    assert config.fit.iterations == 50 and config.fit.init == {"roughness": 0.4}
    assert config.fit.loss == "l2" and config.fit.mapping == "auto"
    assert config.base_dir == tmp_path.resolve()


@pytest.mark.parametrize("change,message", [
    (("iterations = 50", "iteration = 50"), r"\[fit\] has no key 'iteration' \(did you mean 'iterations'\?\)"),
    (("iterations = 50", "iterations = -3"), r"fit.iterations must be a positive integer, got -3"),
    (('params = ["roughness"]', "params = []"), r"fit.params must be a non-empty list"),
    (('preset = "pbr_spheres"', 'preset = "pbr_spheres"\ngltf = "a.glb"'), r"exactly one of 'gltf'"),
    (("resolution = 64", "resolution = 3"), r"target.resolution must be an integer >= 8"),
    (("roughness = 0.4", 'roughness = "high"'), r"fit.init.roughness must be a number"),
    (("iterations = 50", 'iterations = 50\nloss = "l3"'), r"fit.loss must be one of l2, l1, relative, tonemapped"),
    (("[target]", "[targets]"), r"unknown table \[targets\] \(did you mean 'target'\?\)"),
])
def test_config_errors_are_clear(tmp_path, change, message):
    path = write(tmp_path, GOOD.replace(*change))
    with pytest.raises(ConfigError, match=message) as info:
        load_config(path)
    assert str(info.value).startswith(str(path)), "the message must name the file first"
    assert "\n" not in str(info.value)


def test_invalid_toml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_config(write(tmp_path, "[scene\npreset = 1"))
    with pytest.raises(ConfigError, match="cannot read the config"):
        load_config(tmp_path / "absent.toml")


def test_command_prints_one_line_for_user_errors(tmp_path, capsys):
    code = run_fit_command(write(tmp_path, GOOD.replace("iterations = 50", "iterations = 0")), tmp_path / "out")
    out = capsys.readouterr().err.strip()
    assert code == 2
    assert out.startswith("pbrfit: error: ") and "fit.iterations" in out and "\n" not in out


def test_example_configs_load():
    from pathlib import Path

    examples = sorted((Path(__file__).resolve().parents[2] / "examples").glob("*.toml"))
    assert examples, "examples/*.toml missing"
    for path in examples:
        config = load_config(path)
        assert config.fit.params, path


def test_constant_rate_must_be_positive():
    from fitting.config import ConfigError, config_from_dict

    with pytest.raises(ConfigError, match="fit.constant_lr must be a positive number, got -1"):
        config_from_dict({"scene": {"preset": "pbr_spheres"}, "fit": {"params": ["metallic"], "constant_lr": -1}})


def test_a_broken_asset_in_the_scene_is_named_by_the_command(tmp_path, capsys):
    """A cube-map folder without its faces: the plugin's AssetError reaches the user as one line naming it."""
    (tmp_path / "sky_faces").mkdir()
    config = write(tmp_path, GOOD.replace('environment = "sky"', 'environment = "sky_faces"'))
    code = run_fit_command(config, tmp_path / "out")
    out = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in out
    assert out.startswith("pbrfit: error: ") and "sky_faces" in out and "Traceback" not in out
