"""The `pbrfit` command: renders to PNG/EXR, and one clear line (exit 2) for every user mistake."""
import subprocess
import sys

import numpy as np
import pytest

from fitting.cli import main
from scenes.images import read_image


def test_render_png_and_exr(tmp_path, capsys):
    assert main(["render", "textured_quad", "--size", "32x24", "--spp", "2", "--out", str(tmp_path / "q.png")]) == 0
    assert main(["render", "textured_quad", "--size", "32x24", "--spp", "2", "--out", str(tmp_path / "q.exr")]) == 0
    png, exr = read_image(tmp_path / "q.png"), read_image(tmp_path / "q.exr")
    assert png.shape == (24, 32, 3) and exr.shape[:2] == (24, 32)
    # The PNG is the sRGB encoding of the EXR's linear values.
    np.testing.assert_allclose(png, np.clip(exr[..., :3], 0, 1), atol=0.01)


def test_render_takes_course_assets(tmp_path, shared_asset):
    out = tmp_path / "bump.png"
    code = main(["render", "bump", "--height", str(shared_asset("tp", "bumpmap.png")), "--size", "24x24",
                 "--spp", "2", "--out", str(out)])
    assert code == 0 and out.is_file()


@pytest.mark.parametrize("argv, message", [
    (["render", "nope", "--out", "x.png"], "unknown preset 'nope'"),
    (["render", "bump", "--height", "/no/such.png", "--out", "x.png"], "/no/such.png: no such file"),
    (["render", "skybox", "--height", "{asset}", "--out", "x.png"], "takes no --height"),
    (["render", "bump", "--size", "12by3", "--out", "x.png"], "--size: must look like WIDTHxHEIGHT"),
    (["render", "bump", "--out", "x.gif"], "must end in .png"),
    (["render", "bump", "--height", "{bad_image}", "--out", "x.png"], "cannot read image"),
    (["render", "skybox", "--skybox", "{empty_dir}", "--out", "x.png"], "cube map is missing face px"),
])
def test_user_errors_are_one_line(tmp_path, capsys, argv, message):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    (tmp_path / "empty").mkdir()
    argv = [a.format(asset=bad, bad_image=bad, empty_dir=tmp_path / "empty") for a in argv]
    argv = [str(tmp_path / a) if a.startswith("x.") else a for a in argv]
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pbrfit: error: "), err
    assert message in lines[0], lines[0]
    assert "Traceback" not in err
    assert not list(tmp_path.glob("x.*")), "nothing is written on error"


def test_console_script_help_runs():
    result = subprocess.run([sys.executable, "-m", "fitting.cli", "--help"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and "render" in result.stdout and "demo" in result.stdout


def test_render_model_in_the_skybox(tmp_path, shared_asset):
    out = tmp_path / "box.png"
    code = main(["render", "--model", str(shared_asset("gltf", "valid", "BoxTextured-glTF-Binary", "BoxTextured.glb")),
                 "--size", "24x24", "--spp", "2", "--out", str(out)])
    assert code == 0 and read_image(out).mean() > 0.01


def test_broken_model_is_one_line(tmp_path, capsys, shared_asset):
    broken = shared_asset("gltf", "malformed", "MissingBin", "BoxTextured.gltf")
    code = main(["render", "--model", str(broken), "--size", "24x24", "--out", str(tmp_path / "x.png")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "BoxTextured.gltf" in err[0], err
    assert not (tmp_path / "x.png").exists()


def test_a_fit_from_the_command_line_says_what_its_steps_and_its_analysis_took(tmp_path, capsys):
    config = tmp_path / "fit.toml"
    config.write_text('[scene]\npreset = "pbr_spheres"\n\n[target]\nviews = 2\nresolution = 16\nspp = 8\n\n'
                      '[fit]\nparams = ["metallic"]\niterations = 4\nspp = 2\nprogress = false\n')
    out = tmp_path / "out"
    assert main(["fit", str(config), "--out", str(out)]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("pbrfit: done in ") and " 4 steps (and " in line and " s of analysis)" in line, line
    assert (out / "index.html").is_file() and str(out / "index.html") in line
