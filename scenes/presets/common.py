"""Building blocks shared by the presets: camera, lights, environments, textures."""
from __future__ import annotations

import numpy as np

from ..environments import environment  # noqa: F401  (the presets' environments: scenes.environments)
from ..images import bitmap_texture
from .options import FOV, SPP, parse_size  # noqa: F401  (parse_size is used from here by the command line)

#: The course's light: a point light at (-2, 1, -1.5) of colour (1, 1, 1).
COURSE_LIGHT_POSITION = (-2.0, 1.0, -1.5)
DEFAULT_SIZE = (256, 256)
DEFAULT_SPP = 64


def camera(origin, target=(0, 0, 0), up=(0, 1, 0), fov: float = 40.0, size=DEFAULT_SIZE, spp: int = DEFAULT_SPP,
           pixel_format: str = "rgb") -> dict:
    """A perspective camera with an ``hdrfilm`` (box filter: no blur across pixels, exact for fitting)."""
    import mitsuba as mi

    w, h = parse_size(size)
    # Checked here too, for scenes built in Python without a preset; Mitsuba's own refusal would be a traceback.
    spp, fov = SPP.check("spp", spp), FOV.check("fov", fov)
    return {
        "type": "perspective",
        "fov": float(fov),
        "fov_axis": "smaller",
        "to_world": mi.ScalarTransform4f().look_at(origin=list(map(float, origin)), target=list(map(float, target)),
                                                   up=list(map(float, up))),
        "film": {"type": "hdrfilm", "width": w, "height": h, "pixel_format": pixel_format,
                 "rfilter": {"type": "box"}},
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }


def course_point_light(position=COURSE_LIGHT_POSITION, color=(1.0, 1.0, 1.0), target=(0.0, 0.0, 0.0)) -> dict:
    """The course's point light, calibrated to look as the course's shader did at the object.

    The course's shader computed colour = albedo × light colour × cos θ, with no
    falloff; physically, a Lambertian surface under irradiance E shows
    albedo × E / π, and Mitsuba's point light falls off as 1/d². So the
    intensity is colour × π × d², d the distance to ``target`` (the object's
    centre): there a white diffuse surface facing the light shows the course's
    colour, (1, 1, 1) by default.
    """
    d2 = float(np.sum((np.asarray(position, float) - np.asarray(target, float)) ** 2))
    return {"type": "point", "position": list(map(float, position)),
            "intensity": {"type": "rgb", "value": [float(c) * np.pi * d2 for c in color]}}


def ambient(level=0.05) -> dict:
    """The course's "ambient" term as what it is physically: a constant environment light."""
    value = [float(level)] * 3 if np.isscalar(level) else list(map(float, level))
    # Next-event estimation picks one light per sample in proportion to its sampling
    # weight; at weight 1 half the samples would go to this dim fill light and the
    # point light's shading would carry binomial noise. BSDF sampling (MIS) still finds it.
    return {"type": "constant", "radiance": {"type": "rgb", "value": value}, "sampling_weight": 0.05}


def texture_or_default(image, colorspace: str, default, channels: int | None = None, **kwargs) -> dict:
    """A float bitmap texture from a path, an array, or (None) the procedural ``default`` array."""
    return bitmap_texture(default if image is None else image, colorspace, channels=channels, **kwargs)


def rgb_or_texture(value, colorspace: str = "srgb", channels: int = 3) -> dict:
    """A constant (number or RGB triple, linear), an image path / array, or a texture dict (kept)."""
    if isinstance(value, dict):
        return value
    if isinstance(value, (int, float)):
        return {"type": "rgb", "value": [float(value)] * 3} if channels == 3 else {"type": "uniform", "value": float(value)}
    if isinstance(value, (tuple, list)) and len(value) == 3 and all(isinstance(v, (int, float)) for v in value):
        return {"type": "rgb", "value": list(map(float, value))}
    return bitmap_texture(value, colorspace, channels=channels)


def integrator(max_depth: int = 6, hide_emitters: bool = False) -> dict:
    return {"type": "path", "max_depth": int(max_depth), "hide_emitters": bool(hide_emitters)}
