"""Image I/O and colour handling: PNG, JPEG (8/16-bit) and OpenEXR, sRGB <-> linear.

It lives in ``materials`` because the plugins read image files themselves (the
``cubemap`` emitter its faces) and a plugin never imports a scene builder;
``scenes.images`` re-exports every name for the code above.

Every image comes in as float32 ``(height, width, channels)`` in *linear*
values, row 0 at the top (the glTF and Mitsuba convention: uv (0, 0) is the
top-left texel). Colour images (albedo, base colour, skyboxes) are sRGB-encoded
on disk and decoded here; data images (height, normal, metallic, roughness,
occlusion) are taken as they are (``colorspace="linear"``).

Why float: Mitsuba 3.9 stores 8-bit bitmaps as uint8, which carries no
gradient; a texture that may be fitted must be float32 (``bitmap_texture``).
This module imports neither Mitsuba nor Dr.Jit, except ``bitmap_texture``.

Refused, in one ``AssetError`` naming the file: a missing or unreadable file, a
PNG whose image data stops early (Pillow would fill the missing rows with
zeros), and an image larger than ``max_image_pixels()`` (checked from the file's
header, before anything is decoded: read whole, an 8000x8000 RGB PNG took 4.9 s and a
peak of 1.31 GB of memory on a 2-core x86_64 CPU, shared; refused, under a millisecond).
"""
from __future__ import annotations

import os
import struct
import zlib
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .errors import AssetError

COLOR_SPACES = ("srgb", "linear")
_LDR_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tga", ".tif", ".tiff")

#: Largest image read, in pixels: 8192 x 4096, an 8k equirectangular panorama (0.4 GB as float32
#: RGB once decoded). ``PBRFIT_MAX_IMAGE_PIXELS`` sets another bound.
MAX_IMAGE_PIXELS = 8192 * 4096
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def max_image_pixels() -> int:
    """The bound on an image's pixel count: ``PBRFIT_MAX_IMAGE_PIXELS`` when set, else ``MAX_IMAGE_PIXELS``."""
    text = os.environ.get("PBRFIT_MAX_IMAGE_PIXELS", "").strip()
    try:
        return int(text) if text else MAX_IMAGE_PIXELS
    except ValueError:
        raise AssetError(None, f"PBRFIT_MAX_IMAGE_PIXELS must be a whole number of pixels, got {text!r}") from None


def check_image_size(name, width: int, height: int) -> None:
    """Refuse an image of more than ``max_image_pixels()`` pixels before it is decoded."""
    limit = max_image_pixels()
    if int(width) * int(height) > limit:
        example = ", 8192x4096" if limit == MAX_IMAGE_PIXELS else ""
        raise AssetError(name, f"image is {width}x{height} pixels ({width * height / 1e6:.1f} megapixels), over "
                               f"pbrfit's limit of {limit} pixels ({limit / 1e6:.1f} megapixels{example}); "
                               "downscale it, or raise the limit with PBRFIT_MAX_IMAGE_PIXELS")


def srgb_to_linear(values):
    """IEC 61966-2-1 sRGB decoding (the piecewise curve, not gamma 2.2)."""
    v = np.asarray(values, dtype=np.float32)
    return np.where(v <= 0.04045, v / 12.92, ((np.maximum(v, 0.04045) + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(values):
    """IEC 61966-2-1 sRGB encoding of linear values (clipped to [0, 1] first)."""
    v = np.clip(np.asarray(values, dtype=np.float32), 0.0, 1.0)
    return np.where(v <= 0.0031308, v * 12.92, 1.055 * np.power(v, 1 / 2.4) - 0.055).astype(np.float32)


def _decode_colour(array: np.ndarray, colorspace: str) -> np.ndarray:
    if colorspace == "linear":
        return array
    out = array.copy()
    colour_channels = 3 if array.shape[2] >= 3 else 1
    out[..., :colour_channels] = srgb_to_linear(array[..., :colour_channels])
    return out  # alpha stays linear, as glTF and PNG define it


def read_image(path, colorspace: str = "srgb") -> np.ndarray:
    """Read an image as linear float32 (H, W, C), C in {1, 2, 3, 4}.

    ``colorspace`` says how an 8/16-bit file is encoded: ``"srgb"`` (colour
    images) or ``"linear"`` (data maps). OpenEXR is always linear.
    Raises ``AssetError`` naming the file when it is missing or unreadable.
    """
    if colorspace not in COLOR_SPACES:
        raise ValueError(f"colorspace must be one of {COLOR_SPACES}, got {colorspace!r}")
    path = Path(path)
    if not path.is_file():
        raise AssetError(path, "no such image file" if not path.exists() else "not a file")
    if path.suffix.lower() == ".exr":
        return _read_exr(path)
    try:
        from PIL import Image

        with _strict_decoding(), Image.open(path) as im:
            check_image_size(path, *im.size)
            if im.format == "PNG":
                _check_png_data(path.read_bytes(), path)
            im.load()
            return _pil_to_linear(im, colorspace)
    except AssetError:
        raise
    except Exception as exc:  # PIL raises many types for truncated or foreign files
        raise AssetError(path, f"cannot read image ({exc.__class__.__name__}: {exc})") from None


def image_from_bytes(data: bytes, name: str, colorspace: str = "srgb") -> np.ndarray:
    """Decode an in-memory PNG/JPEG (glTF buffer views, data URIs); ``name`` is used in errors."""
    import io

    from PIL import Image

    try:
        with _strict_decoding(), Image.open(io.BytesIO(data)) as im:
            check_image_size(name, *im.size)
            if im.format == "PNG":
                _check_png_data(data, name)
            im.load()
            return _pil_to_linear(im, colorspace)
    except AssetError:
        raise
    except Exception as exc:
        raise AssetError(name, f"cannot decode image ({exc.__class__.__name__}: {exc})") from None


@contextmanager
def _strict_decoding():
    """Pillow raises on a truncated file only while ``ImageFile.LOAD_TRUNCATED_IMAGES`` is False.

    It is a process-wide switch that another library may have turned on; it is held off while
    pbrfit decodes, and restored after.
    """
    from PIL import ImageFile

    before = ImageFile.LOAD_TRUNCATED_IMAGES
    ImageFile.LOAD_TRUNCATED_IMAGES = False
    try:
        yield
    finally:
        ImageFile.LOAD_TRUNCATED_IMAGES = before


def _png_scanline_bytes(width: int, height: int, bit_depth: int, colour_type: int, interlaced: bool) -> int:
    """Bytes of filtered scanlines a complete PNG image decompresses to (PNG spec, sections 7.2 and 8.2)."""
    samples = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}.get(colour_type, 4)

    def rows(w, h):
        return 0 if w == 0 or h == 0 else h * (1 + (w * samples * bit_depth + 7) // 8)

    if not interlaced:
        return rows(width, height)
    # Adam7: seven passes over sub-grids starting at (x0, y0) with steps (dx, dy).
    passes = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))
    return sum(rows((width - x0 + dx - 1) // dx, (height - y0 + dy - 1) // dy) for x0, y0, dx, dy in passes)


def _check_png_data(data: bytes, name) -> None:
    """Refuse a PNG whose compressed image data holds fewer rows than its header declares.

    Pillow decodes such a file (its chunks are complete, only the zlib stream ends early) and
    fills the missing rows with zeros; decompressing the stream here counts them instead.
    """
    if not data.startswith(_PNG_SIGNATURE):
        return
    offset, header, stream = len(_PNG_SIGNATURE), None, zlib.decompressobj()
    produced = 0
    while offset + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[offset:offset + 8])
        body = data[offset + 8:offset + 8 + length]
        offset += 12 + length
        if kind == b"IHDR" and len(body) >= 13:
            header = struct.unpack(">IIBBBBB", body[:13])
        elif kind == b"IDAT":
            # Count the bytes without keeping them: a 2048² face would otherwise be decompressed twice in memory.
            chunk = stream.decompress(body, 1 << 20)
            while chunk:
                produced += len(chunk)
                chunk = stream.decompress(stream.unconsumed_tail, 1 << 20)
        elif kind == b"IEND":
            break
    if header is None:
        return  # Pillow reports the broken header itself
    width, height, bit_depth, colour_type, _, _, interlace = header
    expected = _png_scanline_bytes(width, height, bit_depth, colour_type, interlace == 1)
    if produced < expected:
        row_bytes = max(1, expected // max(height, 1))
        raise AssetError(name, f"PNG image data ends early: about {produced // row_bytes} of its {height} rows "
                               "are present (a truncated or partly written file)")


#: sRGB decoding of the 256 8-bit codes: a table lookup is exact, and decodes a 2048² face without the
#: float intermediates of the formula (they tripled a face's memory while it was read).
_SRGB_TABLE = srgb_to_linear(np.arange(256, dtype=np.float32) / 255.0)


def _pil_to_linear(im, colorspace: str) -> np.ndarray:
    """A PIL image -> linear float32 (H, W, C); 8-bit colour channels through ``_SRGB_TABLE``."""
    mode = im.mode
    if mode not in ("I;16", "I;16B", "I;16L", "I", "F") and colorspace == "srgb":
        if mode not in ("L", "LA", "RGB", "RGBA"):
            im = im.convert("RGBA" if "A" in mode or "transparency" in im.info else "RGB")
        codes = np.asarray(im)
        if codes.ndim == 2:
            codes = codes[..., None]
        out = _SRGB_TABLE[codes]
        if codes.shape[2] in (2, 4):  # alpha stays linear, as glTF and PNG define it
            out[..., -1] = codes[..., -1] / np.float32(255.0)
        return np.ascontiguousarray(out, dtype=np.float32)
    return _decode_colour(_pil_to_float(im), colorspace)


def _pil_to_float(im) -> np.ndarray:
    mode = im.mode
    if mode in ("I;16", "I;16B", "I;16L", "I"):
        array = np.asarray(im, dtype=np.float32) / 65535.0
    elif mode == "F":
        array = np.asarray(im, dtype=np.float32)
    else:
        if mode not in ("L", "LA", "RGB", "RGBA"):
            im = im.convert("RGBA" if "A" in mode or "transparency" in im.info else "RGB")
        array = np.asarray(im, dtype=np.float32) / 255.0
    if array.ndim == 2:
        array = array[..., None]
    return np.ascontiguousarray(array, dtype=np.float32)


def _read_exr(path: Path) -> np.ndarray:
    try:
        import OpenEXR

        with OpenEXR.File(str(path), header_only=True) as exr:
            (x0, y0), (x1, y1) = exr.header()["dataWindow"]
    except Exception as exc:
        raise AssetError(path, f"cannot read OpenEXR image ({exc.__class__.__name__}: {exc})") from None
    check_image_size(path, int(x1) - int(x0) + 1, int(y1) - int(y0) + 1)
    try:
        with OpenEXR.File(str(path)) as exr:
            channels = exr.channels()
            if "RGBA" in channels:
                array = channels["RGBA"].pixels
            elif "RGB" in channels:
                array = channels["RGB"].pixels
            else:
                names = sorted(channels)
                array = np.stack([channels[n].pixels for n in names], axis=-1)
    except Exception as exc:
        raise AssetError(path, f"cannot read OpenEXR image ({exc.__class__.__name__}: {exc})") from None
    array = np.asarray(array, dtype=np.float32)
    if array.ndim == 2:
        array = array[..., None]
    return np.ascontiguousarray(array)


def write_image(path, linear, exposure: float = 1.0) -> Path:
    """Write linear values: ``.exr`` as float32 HDR, ``.png``/``.jpg`` tonemapped (clip) to sRGB 8-bit."""
    path = Path(path)
    array = np.asarray(linear, dtype=np.float32)
    if array.ndim == 2:
        array = array[..., None]
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{path}: refusing to write an image with NaN or infinite values")
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix.lower()
    if suffix == ".exr":
        import OpenEXR

        if array.shape[2] == 1:
            channels = {"Y": np.ascontiguousarray(array[..., 0])}
        else:
            channels = {"RGBA" if array.shape[2] == 4 else "RGB": np.ascontiguousarray(array[..., : min(4, array.shape[2])])}
        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        with OpenEXR.File(header, channels) as exr:
            exr.write(str(path))
    elif suffix in _LDR_SUFFIXES:
        from PIL import Image

        encoded = linear_to_srgb(array * exposure)
        if array.shape[2] == 4:  # alpha is not sRGB-encoded
            encoded[..., 3] = np.clip(array[..., 3], 0, 1)
        data = np.round(encoded * 255.0).astype(np.uint8)
        Image.fromarray(data[..., 0] if data.shape[2] == 1 else data[..., : min(4, data.shape[2])]).save(path)
    else:
        raise ValueError(f"{path}: unknown image format {suffix!r}; use .png, .jpg or .exr")
    return path


def write_data_png(path, values) -> Path:
    """Write a data map (metallic, roughness, height in [0, 1]) as a linear 8-bit PNG."""
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    array = np.asarray(values, dtype=np.float32)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[..., 0]
    Image.fromarray(np.round(np.clip(array, 0, 1) * 255).astype(np.uint8)).save(path)
    return path


def as_image(image, colorspace: str = "srgb") -> np.ndarray:
    """A path (read) or an array (taken as linear already) -> float32 (H, W, C)."""
    if isinstance(image, (str, os.PathLike)):
        return read_image(image, colorspace)
    array = np.asarray(image, dtype=np.float32)
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3:
        raise ValueError(f"an image array must be (H, W) or (H, W, C), got shape {array.shape}")
    return np.ascontiguousarray(array)


def bitmap_texture(image, colorspace: str = "srgb", channels: int | None = None, filter_type: str = "bilinear",
                   wrap_mode: str = "repeat", to_uv=None) -> dict:
    """A Mitsuba ``bitmap`` texture dict holding *float32 linear* texels (differentiable).

    ``image`` is a path or an array (linear). ``channels`` keeps the first N
    channels (1 for scalar maps, 3 for colours); a single channel given where 3
    are asked for is repeated. ``to_uv`` is a ``mi.ScalarTransform4f`` (e.g.
    from KHR_texture_transform).
    """
    import mitsuba as mi

    array = as_image(image, colorspace)
    if channels is not None:
        if array.shape[2] < channels:
            array = np.repeat(array[..., :1], channels, axis=2)
        array = np.ascontiguousarray(array[..., :channels])
    if array.shape[2] == 2:  # Mitsuba bitmaps are 1, 3 or 4 channels
        array = np.ascontiguousarray(array[..., :1])
    # A float32 mi.Bitmap (not a TensorXf: Mitsuba moves a tensor out of the dict
    # on load, so the same dict could not be loaded twice) with raw=True stays
    # float32 and linear inside the texture.
    texture = {"type": "bitmap", "bitmap": mi.Bitmap(array), "raw": True,
               "filter_type": filter_type, "wrap_mode": wrap_mode}
    if to_uv is not None:
        texture["to_uv"] = to_uv
    return texture
