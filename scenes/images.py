"""Image I/O and colour handling: PNG, JPEG (8/16-bit) and OpenEXR, sRGB <-> linear.

Every image comes in as float32 ``(height, width, channels)`` in *linear*
values, row 0 at the top (the glTF and Mitsuba convention: uv (0, 0) is the
top-left texel). Colour images (albedo, base colour, skyboxes) are sRGB-encoded
on disk and decoded here; data images (height, normal, metallic, roughness,
occlusion) are taken as they are (``colorspace="linear"``).

Why float: Mitsuba 3.9 stores 8-bit bitmaps as uint8, which carries no
gradient; a texture that may be fitted must be float32 (``bitmap_texture``).
This module imports neither Mitsuba nor Dr.Jit, except ``bitmap_texture``.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import AssetError

COLOR_SPACES = ("srgb", "linear")
_LDR_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tga", ".tif", ".tiff")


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

        with Image.open(path) as im:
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
        with Image.open(io.BytesIO(data)) as im:
            im.load()
            return _pil_to_linear(im, colorspace)
    except Exception as exc:
        raise AssetError(name, f"cannot decode image ({exc.__class__.__name__}: {exc})") from None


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
