"""Image I/O and colour: sRGB curves against colour-science, round trips, clear errors, float textures."""
import numpy as np
import pytest

import materials  # noqa: F401
import mitsuba as mi

from scenes import AssetError
from scenes.images import (bitmap_texture, image_from_bytes, linear_to_srgb, read_image, srgb_to_linear,
                           write_data_png, write_image)


def test_srgb_curves_match_colour_science():
    colour = pytest.importorskip("colour")
    x = np.linspace(0, 1, 257, dtype=np.float32)
    np.testing.assert_allclose(srgb_to_linear(x), colour.models.eotf_sRGB(x), atol=1e-6)
    np.testing.assert_allclose(linear_to_srgb(x), colour.models.eotf_inverse_sRGB(x), atol=1e-6)
    np.testing.assert_allclose(srgb_to_linear(linear_to_srgb(x)), x, atol=1e-6)


def test_png_round_trip_is_within_quantisation(tmp_path, rng):
    image = rng.uniform(0, 1, size=(9, 7, 3)).astype(np.float32)
    write_image(tmp_path / "a.png", image)
    back = read_image(tmp_path / "a.png", "srgb")
    assert back.shape == image.shape and back.dtype == np.float32
    # 8-bit sRGB steps are at most ~1/255 in encoded space.
    np.testing.assert_allclose(linear_to_srgb(back), linear_to_srgb(image), atol=0.5 / 255 + 1e-6)


def test_exr_round_trip_is_exact_and_hdr(tmp_path, rng):
    image = (rng.uniform(0, 10, size=(5, 6, 3))).astype(np.float32)
    write_image(tmp_path / "a.exr", image)
    np.testing.assert_array_equal(read_image(tmp_path / "a.exr"), image)


def test_data_png_is_linear(tmp_path):
    ramp = np.linspace(0, 1, 16, dtype=np.float32).reshape(4, 4)
    write_data_png(tmp_path / "m.png", ramp)
    np.testing.assert_allclose(read_image(tmp_path / "m.png", "linear")[..., 0], ramp, atol=0.5 / 255 + 1e-6)


def test_rows_stay_top_to_bottom(tmp_path):
    image = np.zeros((2, 1, 3), np.float32)
    image[0] = 1.0  # white top row
    write_image(tmp_path / "t.png", image)
    back = read_image(tmp_path / "t.png")
    assert back[0, 0, 0] == pytest.approx(1.0) and back[1, 0, 0] == pytest.approx(0.0)


def test_missing_and_corrupt_files_name_the_file(tmp_path):
    with pytest.raises(AssetError, match="nope.png: no such image file"):
        read_image(tmp_path / "nope.png")
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(AssetError, match="bad.png: cannot read image"):
        read_image(bad)
    with pytest.raises(AssetError, match="blob: cannot decode image"):
        image_from_bytes(b"not an image", "blob")


def test_refuses_to_write_nan(tmp_path):
    with pytest.raises(ValueError, match="NaN"):
        write_image(tmp_path / "n.png", np.full((2, 2, 3), np.nan, np.float32))
    assert not (tmp_path / "n.png").exists()


def test_bitmap_texture_is_float_differentiable_and_reusable(shared_asset):
    texture = bitmap_texture(shared_asset("tp", "metalnessmap.png"), "linear", channels=1)
    first, second = mi.load_dict(texture), mi.load_dict(texture)  # the dict can be loaded twice
    params = mi.traverse(second)
    assert params.flags("data") & mi.ParamFlags.NonDifferentiable.value == 0
    data = params["data"]
    assert type(data).__name__ == "TensorXf" and data.shape[2] == 1
    expected = read_image(shared_asset("tp", "metalnessmap.png"), "linear")[..., 0]
    np.testing.assert_allclose(np.array(mi.traverse(first)["data"])[..., 0], expected, atol=1e-6)


def test_8bit_srgb_decoding_by_table_equals_the_formula(tmp_path):
    from PIL import Image

    from scenes.images import read_image, srgb_to_linear

    codes = np.arange(256, dtype=np.uint8)
    rgba = np.stack([codes, codes[::-1], codes, codes[::-1]], axis=-1).reshape(16, 16, 4)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "ramp.png")
    image = read_image(tmp_path / "ramp.png", "srgb")
    assert image.dtype == np.float32 and image.shape == (16, 16, 4)
    np.testing.assert_array_equal(image[..., :3], srgb_to_linear(rgba[..., :3] / np.float32(255.0)))
    np.testing.assert_allclose(image[..., 3], rgba[..., 3] / 255.0, rtol=1e-6)  # alpha stays linear
    np.testing.assert_allclose(read_image(tmp_path / "ramp.png", "linear")[..., :3], rgba[..., :3] / 255.0,
                               rtol=1e-6)
