"""Reading and checking plugin parameters: numbers, colours and textures, range-checked at load time.

Shared by the BSDF plugins so that every one fails the same way, in its
constructor, with a message naming the plugin, the parameter and the value
("gltf_pbr: `roughness` must lie in [0, 1], got 1.7"), never deep inside a render.
"""
from __future__ import annotations

import numpy as np
import mitsuba as mi


def _fmt(value) -> str:
    return np.array2string(np.asarray(value, dtype=float), precision=4) if np.ndim(value) else f"{float(value):g}"


def check_range(plugin: str, name: str, value, lo: float, hi: float | None) -> None:
    """Raise ValueError('`name` must lie in [lo, hi], got v') for numbers or colours out of range."""
    arr = np.asarray(value, dtype=float)
    bad = ~np.isfinite(arr) | (arr < lo) | ((arr > hi) if hi is not None else False)
    if np.any(bad):
        span = f"[{lo:g}, {hi:g}]" if hi is not None else f">= {lo:g}"
        raise ValueError(f"{plugin}: `{name}` must lie in {span}, got {_fmt(value)}")


def read_texture(props: mi.Properties, plugin: str, name: str, default, lo: float, hi: float | None,
                 channels: int) -> mi.Texture:
    """Property ``name`` as a texture (a float, an RGB colour or a texture), range-checked.

    ``channels`` = 1 for scalar maps (read with eval_1), 3 for colours. Bitmap texels are checked
    too, so a bad map fails at load time with the offending extreme value.
    """
    raw = props[name] if name in props else default
    if isinstance(raw, bool) or isinstance(raw, str):
        raise ValueError(f"{plugin}: `{name}` must be a number, a colour or a texture, got {raw!r}")
    if isinstance(raw, mi.Texture):
        _check_texture(plugin, name, raw, lo, hi, channels)
        return raw
    try:
        value = np.asarray(raw, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{plugin}: `{name}` must be a number, a colour or a texture, "
                         f"got {type(raw).__name__}") from None
    check_range(plugin, name, value, lo, hi)
    if channels == 1:
        if value.ndim != 0:
            raise ValueError(f"{plugin}: `{name}` is a scalar parameter, got the colour {_fmt(value)}")
        return mi.load_dict({"type": "uniform", "value": float(value)})
    if value.size not in (1, 3):
        raise ValueError(f"{plugin}: `{name}` must be a float or an RGB triple, got {_fmt(value)}")
    rgb = [float(c) for c in np.broadcast_to(value.ravel(), (3,))]
    return mi.load_dict({"type": "rgb", "value": rgb})


def _check_texture(plugin: str, name: str, texture: mi.Texture, lo: float, hi: float | None, channels: int):
    """Channel count and texel range of a texture given as a parameter (bitmaps and constants)."""
    params = mi.traverse(texture)
    for key in ("data", "value"):
        if key not in params:
            continue
        arr = np.array(params[key], dtype=float)
        if key == "data" and arr.ndim == 3 and channels == 1 and arr.shape[2] != 1:
            raise ValueError(f"{plugin}: `{name}` needs a 1-channel texture, got {arr.shape[2]} channels "
                             "(e.g. scenes.images.bitmap_texture(..., channels=1))")
        if arr.size == 0:
            continue
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{plugin}: `{name}` texture holds non-finite values")
        if arr.min() < lo or (hi is not None and arr.max() > hi):
            span = f"[{lo:g}, {hi:g}]" if hi is not None else f">= {lo:g}"
            extreme = arr.min() if arr.min() < lo else arr.max()
            raise ValueError(f"{plugin}: `{name}` texture values must lie in {span}, got {extreme:g}")


def check_finite_texture(plugin: str, name: str, texture: mi.Texture) -> None:
    """Raise ValueError when a texture's texels are not all finite (a NaN height would render black pixels)."""
    params = mi.traverse(texture)
    for key in ("data", "value"):
        if key in params:
            arr = np.array(params[key], dtype=float)
            if arr.size and not np.all(np.isfinite(arr)):
                raise ValueError(f"{plugin}: `{name}` texture holds non-finite values")
