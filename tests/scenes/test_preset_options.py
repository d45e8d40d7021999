"""Every option of every preset: a bad value is one line naming the option, or a completed, finite render.

The table throws the same values at each option as `pbrfit render --set NAME=VALUE`
would (NaN, infinities, negative, huge, wrong types); none may leak a traceback,
hang building a huge scene, or render NaN.
"""
import numpy as np
import pytest

import mitsuba as mi

import scenes
from fitting.cli import main
from fitting.render import load_scene, render
from scenes.images import read_image
from scenes.meshes import quad
from scenes.presets.options import MAX_PIXELS, Colour, Flag, Number, Point, check_options, parse_size

BAD_VALUES = ["nan", "inf", "-inf", "-1", "-1e9", "1e12", "abc", "true", "1,2", "0"]
CASES = [(name, option) for name, entry in scenes.PRESETS.items() for option in entry.options]


@pytest.mark.parametrize("preset, option", CASES, ids=[f"{p}-{o}" for p, o in CASES])
def test_every_bad_value_is_one_line_or_a_finite_render(tmp_path, capsys, preset, option):
    outcomes = {}
    for value in BAD_VALUES:
        out = tmp_path / f"{len(outcomes)}.exr"
        settings = {"size": "8x8", "spp": "1", option: value}
        argv = ["render", preset, *[a for k, v in settings.items() for a in ("--set", f"{k}={v}")], "--out", str(out)]
        code = main(argv)
        err = capsys.readouterr().err
        assert "Traceback" not in err, (value, err)
        if code == 0:
            assert np.isfinite(read_image(out)).all(), f"{option}={value} rendered NaN"
            outcomes[value] = "rendered"
            continue
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and lines[0].startswith("pbrfit: error: "), (value, err)
        # The line names the option, or the file the value was taken for.
        assert lines[0].startswith((f"pbrfit: error: {option}: ", f"pbrfit: error: {value}: ")), lines[0]
        assert not out.exists()
        outcomes[value] = "refused"
    # Non-finite numbers are never accepted, whatever the option.
    assert all(outcomes[v] == "refused" for v in ("nan", "inf", "-inf", "1e12")), outcomes


def test_every_default_passes_its_own_rule():
    for name, entry in scenes.PRESETS.items():
        check_options(name, entry.rules, entry.options)


def test_rules_refuse_what_they_should():
    roughness = Number(0.0, 1.0)
    for bad in (float("nan"), -0.1, 1.5, True, "0.5", None, (0.5,)):
        with pytest.raises(ValueError, match="^roughness: must be a number in \\[0, 1\\], got "):
            roughness.check("roughness", bad)
    assert roughness.check("roughness", 1) == 1.0
    with pytest.raises(ValueError, match="count: must be a whole number"):
        Number(2, 32, integer=True).check("count", 4.0)
    with pytest.raises(ValueError, match="lit: must be true or false, got 1"):
        Flag().check("lit", 1)
    assert Flag().check("lit", np.bool_(True)) is True
    with pytest.raises(ValueError, match="diffuse: must be a number or an R,G,B triple"):
        Colour().check("diffuse", (0.5, float("inf"), 0.5))
    with pytest.raises(ValueError, match="light_position: must be a point"):
        Point().check("light_position", [1.0, 2.0])
    assert Point().check("light_position", [1, 2, 3]) == (1.0, 2.0, 3.0)
    assert Point().check("light_position", np.array([1.0, 2.0, 3.0])) == (1.0, 2.0, 3.0)
    assert Colour().check("metal_color", np.array([0.5, 0.25, 1.0])) == (0.5, 0.25, 1.0)
    assert Colour().check("diffuse", 0.5) == (0.5, 0.5, 0.5)


def test_sizes_are_bounded_in_pixels():
    assert parse_size("4096x4096") == (4096, 4096)
    assert parse_size([8192, 16]) == (8192, 16)
    with pytest.raises(ValueError, match="size: 8192x8192 is 67,108,864 pixels, more than the limit of 16,777,216"):
        parse_size("8192x8192")
    with pytest.raises(ValueError, match="size: must be between 1x1 and 8192x8192"):
        parse_size((9000, 1))
    with pytest.raises(ValueError, match="size: must look like WIDTHxHEIGHT"):
        parse_size((64.5, 64))
    assert 4096 * 4096 == MAX_PIXELS


def test_option_arrays_must_be_finite():
    height = np.zeros((8, 8), np.float32)
    height[3, 3] = np.nan
    with pytest.raises(ValueError, match="height: the image array holds NaN or infinite values"):
        scenes.preset("bump", height=height)


def test_a_preset_refuses_before_building(monkeypatch):
    """The rule is checked first: a bad size never reaches the builder (which allocates the textures)."""
    from scenes import procedural

    def fail(*args, **kwargs):
        raise AssertionError("the preset started building")

    monkeypatch.setattr(procedural, "bricks", fail)
    with pytest.raises(ValueError, match="^spp: "):
        scenes.preset("bump", spp=0)


def test_many_python_plugins_load_without_recursing():
    """1024 gltf_pbr spheres (the largest count): the parallel loader nested their constructors into a
    RecursionError every time; loading serially gives the whole grid."""
    scene = load_scene(scenes.preset("pbr_spheres", count=32, size=(8, 8), spp=1))
    assert len(scene.shapes()) == 32 * 32


def test_render_checks_spp_and_seed():
    scene = scenes.preset("skybox", size=(4, 4), spp=1)
    with pytest.raises(ValueError, match="spp: must be a whole number in \\[1, 65536\\], got 0"):
        render(scene, spp=0, progress=False)
    with pytest.raises(ValueError, match="seed: must be a whole number in \\[0, 4294967295\\], got -1"):
        render(scene, seed=-1, progress=False)
    # The largest seed, over several passes: each pass's seed wraps to stay 32-bit.
    image = render(scene, spp=4, seed=2**32 - 1, pass_limit=1, progress=False)
    assert np.isfinite(image).all()


def test_a_mesh_bsdf_error_is_the_plugins_own_line():
    """make_mesh loaded its BSDF with a bare mi.load_dict: a plugin's refusal came out as a traceback."""
    with pytest.raises(ValueError, match="^phong: `specular` must lie in \\[0, 1\\], got 5$"):
        quad(bsdf={"type": "phong", "specular": 5.0})
    assert isinstance(quad(bsdf={"type": "phong", "specular": 0.5}), mi.Mesh)
