"""The demo gallery: every picture written as it is rendered, failures reported without losing the rest."""
import json

import pytest

from fitting import demo


def test_demo_writes_each_image_and_reports_failures(tmp_path, monkeypatch):
    items = [
        ("TP8 textures", "Quad", "textured_quad", dict(size=(16, 16), spp=1)),
        ("TP8 textures", "Broken bump", "bump", dict(height=str(tmp_path / "missing.png"), size=(16, 16), spp=1)),
        ("TP8 textures", "Sky", "skybox", dict(size=(16, 16), spp=1)),
    ]
    monkeypatch.setattr(demo, "_gallery", lambda quick: items)
    monkeypatch.setattr(demo, "_gltf_gallery", lambda quick: [])
    with pytest.raises(RuntimeError, match="1 demo item"):
        demo.run_demo(tmp_path / "out", fit=False)
    out = tmp_path / "out"
    page = (out / "index.html").read_text()
    assert "images/00_textured_quad.png" in page and "images/02_skybox.png" in page
    assert "missing.png: no such image file" in page
    assert (out / "images" / "00_textured_quad.png").is_file() and (out / "images" / "02_skybox.png").is_file()
    record = json.loads((out / "gallery.json").read_text())
    assert [e["error"] is None for e in record] == [True, False, True]
    # Display only: the path-traced quad is denoised and kept as rendered beside it; the sky is left alone.
    assert record[0]["raw_image"] == "images/raw/00_textured_quad.png" and record[0]["denoise_seconds"] is not None
    assert (out / record[0]["raw_image"]).is_file() and record[2]["raw_image"] is None
    assert "images/raw/00_textured_quad.png" in page


def test_reference_docs_are_up_to_date():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "docs" / "make_reference.py"
    spec = importlib.util.spec_from_file_location("make_reference", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["--check"]) == 0, "run: python docs/make_reference.py"
