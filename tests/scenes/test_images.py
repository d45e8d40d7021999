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


# ------------------------------------------------------------------------------ refused images

def png_bytes(width: int, height: int, rows_present: int, interlace: int = 0) -> bytes:
    """A structurally complete RGB PNG (IHDR, one IDAT, IEND, right CRCs) whose image data holds only
    ``rows_present`` of its ``height`` filtered scanlines: what a partly written file decodes to."""
    import struct
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    rows = b"".join(b"\x00" + bytes([200]) * (3 * width) for _ in range(rows_present))
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, interlace)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(rows))
            + chunk(b"IEND", b""))


def test_png_with_missing_rows_is_refused(tmp_path):
    """4 of 64 rows: Pillow alone decodes it and fills 60 rows with zeros; pbrfit names the file."""
    from PIL import ImageFile

    path = tmp_path / "cut.png"
    path.write_bytes(png_bytes(64, 64, 4))
    with pytest.raises(AssetError, match=r"cut.png: PNG image data ends early: about 4 of its 64 rows"):
        read_image(path)
    with pytest.raises(AssetError, match=r"blob.png: PNG image data ends early"):
        image_from_bytes(path.read_bytes(), "blob.png")
    # The same file complete reads, so the check counts rows rather than refusing this writer's PNGs.
    (tmp_path / "whole.png").write_bytes(png_bytes(64, 64, 64))
    assert read_image(tmp_path / "whole.png", "linear").shape == (64, 64, 3)
    ImageFile.LOAD_TRUNCATED_IMAGES = True  # another library's choice must not let a cut file through
    try:
        with pytest.raises(AssetError, match="ends early"):
            read_image(path)
    finally:
        ImageFile.LOAD_TRUNCATED_IMAGES = False


def test_interlaced_and_pillow_written_pngs_are_complete(tmp_path, rng):
    """Adam7 and every colour type Pillow writes pass the row count (no false refusals)."""
    from PIL import Image

    for mode, channels in (("L", 1), ("LA", 2), ("RGB", 3), ("RGBA", 4)):
        data = (rng.uniform(0, 255, size=(13, 11, channels))).astype(np.uint8)
        Image.fromarray(data[..., 0] if channels == 1 else data, mode).save(tmp_path / f"{mode}.png")
        assert read_image(tmp_path / f"{mode}.png", "linear").shape == (13, 11, channels)
    Image.fromarray(np.full((5, 5), 40000, np.uint16)).save(tmp_path / "deep.png")  # 16-bit grey
    assert read_image(tmp_path / "deep.png", "linear").shape == (5, 5, 1)
    interlaced = png_bytes(9, 7, 0, interlace=1)  # Adam7 pass sizes, no data: still refused
    (tmp_path / "adam7.png").write_bytes(interlaced)
    with pytest.raises(AssetError, match="ends early"):
        read_image(tmp_path / "adam7.png")
    from materials.image_io import _png_scanline_bytes

    # 9 x 7 RGB Adam7: passes of 2x1, 1x1, 3x1, 2x2, 5x2, 4x4, 9x3 pixels -> sum of h * (1 + 3 w).
    assert _png_scanline_bytes(9, 7, 8, 2, True) == sum(h * (1 + 3 * w) for w, h in
                                                        ((2, 1), (1, 1), (3, 1), (2, 2), (5, 2), (4, 4), (9, 3)))


def test_image_over_the_size_limit_is_refused_before_decoding(tmp_path, monkeypatch):
    """An 8000 x 8000 PNG header is refused at once, naming the file and the limit."""
    import time

    from scenes.images import MAX_IMAGE_PIXELS

    huge = tmp_path / "huge.png"
    huge.write_bytes(png_bytes(8000, 8000, 1))  # a tiny file: decoding it would allocate 8000² pixels
    start = time.perf_counter()
    with pytest.raises(AssetError, match=rf"huge.png: image is 8000x8000 pixels .*limit of {MAX_IMAGE_PIXELS} pixels"):
        read_image(huge)
    assert time.perf_counter() - start < 1.0, "the size was not checked before decoding"
    assert MAX_IMAGE_PIXELS == 8192 * 4096  # an 8k panorama still reads
    small = tmp_path / "small.exr"
    write_image(small, np.ones((4, 5, 3), np.float32))
    monkeypatch.setenv("PBRFIT_MAX_IMAGE_PIXELS", "19")
    with pytest.raises(AssetError, match=r"small.exr: image is 5x4 pixels .*limit of 19 pixels"):
        read_image(small)
    write_image(tmp_path / "small.png", np.ones((4, 5, 3), np.float32))
    with pytest.raises(AssetError, match=r"small.png: image is 5x4 pixels"):
        read_image(tmp_path / "small.png")
    monkeypatch.setenv("PBRFIT_MAX_IMAGE_PIXELS", "20")
    assert read_image(small).shape == (4, 5, 3)
