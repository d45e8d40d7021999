"""`pbrfit render`: every mistake a tester found is one `pbrfit: error:` line and exit 2, nothing written.

Each case here leaked a traceback, or was silently accepted, before the checks of
`scenes/presets/options.py` and `fitting/cli.py`.
"""
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from fitting.cli import main
from scenes.images import read_image

TINY = ["--size", "8x8", "--spp", "1"]


def run(argv, capsys):
    """(exit code, the stderr lines) of ``pbrfit ARGV`` run in-process."""
    code = main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return code, err.strip().splitlines()


def assert_one_line_error(code, lines, *fragments):
    assert code == 2, lines
    assert len(lines) == 1 and lines[0].startswith("pbrfit: error: "), lines
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


@pytest.mark.parametrize("argv, fragments", [
    (["bump", "--spp", "-1"], ["--spp: must be a whole number in [1, 65536], got -1"]),
    # --spp 0 used to render with the preset's own spp and exit 0.
    (["bump", "--spp", "0"], ["--spp: must be a whole number in [1, 65536], got 0"]),
    (["bump", "--spp", "many"], ["--spp: invalid int value: 'many'"]),
    (["bump", "--seed", "-1"], ["--seed: must be a whole number in [0, 4294967295], got -1"]),
    (["bump", "--seed", str(2**32)], ["--seed:", "got 4294967296"]),
    (["mirror", "--set", "roughness=abc"], ["roughness: must be a number in [0, 1], got 'abc'"]),
    (["mirror", "--set", "roughness=nan"], ["roughness:", "got nan"]),
    (["mirror", "--set", "roughness=-1"], ["roughness:", "got -1"]),
    (["mirror", "--set", "roughness=5"], ["roughness:", "got 5"]),
    (["textured_quad", "--set", "lit=maybe"], ["lit: must be true or false, got 'maybe'"]),
    (["textured_quad", "--set", "lit=1"], ["lit: must be true or false, got 1"]),
    (["bump", "--set", "scale=inf"], ["scale:", "got inf"]),
    (["skybox", "--set", "fov=0"], ["fov: must be a number in [0.01, 179], got 0"]),
    (["bump", "--size", "5000x5000"], ["--size: 5000x5000 is 25,000,000 pixels, more than the limit"]),
    (["bump", "--set", "size=nan"], ["size: must look like WIDTHxHEIGHT"]),
    # An option given twice used to go silently to the last one.
    (["bump", "--size", "8x8", "--set", "size=16x16"], ["--set size: size is already given by --size"]),
    (["skybox", "--skybox", "{tmp}", "--env", "{tmp}"], ["--env: skybox is already given by --skybox"]),
])
def test_render_mistakes_are_one_line(tmp_path, capsys, argv, fragments):
    out = tmp_path / "x.png"
    # Small and quick, unless the case is about the size or the samples.
    sized = (argv + (["--size", "8x8"] if not any("size" in a for a in argv) else [])
             + (["--spp", "1"] if "--spp" not in argv else []))
    sized = [a.format(tmp=tmp_path) for a in sized]
    code, lines = run(["render", *sized, "--out", str(out)], capsys)
    assert_one_line_error(code, lines, *fragments)
    assert not out.exists()


def test_model_spp_is_checked(tmp_path, capsys, shared_asset):
    duck = shared_asset("models", "Duck", "Duck.glb")
    code, lines = run(["render", "--model", str(duck), "--spp", "-1", "--out", str(tmp_path / "x.png")], capsys)
    assert_one_line_error(code, lines, "--spp: must be a whole number")


def test_model_refuses_the_flags_it_would_ignore(tmp_path, capsys):
    """--set and the preset's image flags used to be dropped without a word when rendering a model."""
    model = tmp_path / "any.glb"
    code, lines = run(["render", "--model", str(model), "--set", "roughness=0.5", "--height", str(tmp_path),
                       "--out", str(tmp_path / "x.png")], capsys)
    assert_one_line_error(code, lines, "--model takes no --height, --set")


def test_presets_lists_each_options_limits(capsys):
    assert main(["presets"]) == 0
    out = capsys.readouterr().out
    assert "count=5: a whole number in [2, 32]" in out
    assert "roughness=0.0: a number in [0, 1]" in out
    assert "lit=False: true or false" in out


def test_a_huge_sphere_count_is_refused_before_building(tmp_path):
    """count=100000 reached 3.4 GB in 30 s and was still building: now refused at once. In a subprocess with a
    time limit, so that a regression fails the test instead of filling the machine's memory."""
    argv = [sys.executable, "-m", "fitting.cli", "render", "pbr_spheres", "--set", "count=100000",
            "--out", str(tmp_path / "x.png")]
    result = subprocess.run(argv, capture_output=True, text=True, timeout=60, cwd=Path(__file__).parents[2])
    lines = result.stderr.strip().splitlines()
    assert_one_line_error(result.returncode, lines, "count: must be a whole number in [2, 32], got 100000")


@pytest.mark.parametrize("count", [20, 32])
def test_many_spheres_render(tmp_path, capsys, count):
    """count=20 (400 gltf_pbr BSDFs) failed with a RecursionError 5 runs in 6, count=32 every time
    (scenes/loader.py says why)."""
    out = tmp_path / "grid.png"
    code, lines = run(["render", "pbr_spheres", "--set", f"count={count}", *TINY, "--out", str(out)], capsys)
    assert code == 0, lines
    assert read_image(out).shape == (8, 8, 3)


def test_jpeg_output_is_refused_with_the_reason(tmp_path, capsys):
    out = tmp_path / "x.jpg"
    code, lines = run(["render", "bump", *TINY, "--out", str(out)], capsys)
    assert_one_line_error(code, lines, "JPEG output is not written (lossy)", ".png", ".exr")
    assert not out.exists()


def test_output_onto_an_existing_folder(tmp_path, capsys):
    folder = tmp_path / "render.png"
    folder.mkdir()
    code, lines = run(["render", "bump", *TINY, "--out", str(folder)], capsys)
    assert_one_line_error(code, lines, f"{folder}: is a folder")
    assert not any(folder.iterdir())


def test_output_under_a_file(tmp_path, capsys):
    parent = tmp_path / "notes.txt"
    parent.write_text("a file, not a folder")
    code, lines = run(["render", "bump", *TINY, "--out", str(parent / "deeper" / "x.png")], capsys)
    assert_one_line_error(code, lines, f"{parent} is a file, not a folder")
    assert parent.read_text() == "a file, not a folder"


def _unwritable_folder(tmp_path):
    """A folder this process cannot create files in: a read-only one (not as root), else a system one."""
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    for candidate in (locked, "/sys", "/proc"):
        try:
            with tempfile.TemporaryFile(dir=candidate):
                pass
        except OSError:
            return candidate
    pytest.skip("every candidate folder is writable here")


def test_output_in_a_read_only_folder(tmp_path, capsys):
    folder = _unwritable_folder(tmp_path)
    start = time.perf_counter()
    code, lines = run(["render", "bump", "--size", "64x64", "--spp", "64", "--out", os.path.join(folder, "x.png")],
                      capsys)
    assert_one_line_error(code, lines, "cannot be written in")
    assert time.perf_counter() - start < 5.0, "refused before rendering"
    (tmp_path / "locked").chmod(0o700)


def test_a_good_render_leaves_only_its_image(tmp_path, capsys):
    """The image is written beside its name and renamed: no partial file is left behind."""
    out = tmp_path / "sub" / "q.exr"
    code, _ = run(["render", "textured_quad", *TINY, "--seed", str(2**32 - 1), "--out", str(out)], capsys)
    assert code == 0
    assert [p.name for p in out.parent.iterdir()] == ["q.exr"]
    assert np.isfinite(read_image(out)).all()


def test_argument_mistakes_are_one_line_too(capsys):
    code, lines = run(["render", "bump"], capsys)
    assert_one_line_error(code, lines, "the following arguments are required: --out")


def test_a_failed_write_keeps_the_render(tmp_path):
    """Past the checks, a write can still fail (a full disk): the render is kept and the line says where."""
    from fitting.cli import UserError, _write_output

    folder = _unwritable_folder(tmp_path)
    image = np.full((4, 6, 3), 0.25, np.float32)
    with pytest.raises(UserError, match="x.png: cannot be written .*; the render is kept in ") as caught:
        _write_output(Path(folder) / "x.png", image)
    kept = Path(str(caught.value).rsplit("kept in ", 1)[1])
    try:
        np.testing.assert_allclose(read_image(kept), image)
    finally:
        kept.unlink()
    (tmp_path / "locked").chmod(0o700)
