"""The texture course (TP8): textured quad, bump and normal mapping, skybox, mirror.

Course levels: 0, a textured quad (two triangles with UVs); 1, bump mapping
from a height map and normal mapping; 2, a cube-map skybox and an object that
mirrors it (R = I - 2 (N.I) N).
"""
from __future__ import annotations

import math
import os
from pathlib import Path

from .. import procedural
from ..errors import AssetError
from ..meshes import quad
from . import register
from .common import (DEFAULT_SIZE, DEFAULT_SPP, ambient, camera, course_point_light, environment, integrator,
                     texture_or_default)
from .options import FOV, LIGHT, SIZE, SPP, Choice, Flag, Image, Number, Optional

# The quad seen from +z, filling most of the frame.
_QUAD_CAMERA = dict(origin=(0, 0, 3.2), target=(0, 0, 0), fov=40.0)
# Bump and normal maps read best at an angle, lit from the side.
_RELIEF_CAMERA = dict(origin=(0, -1.6, 2.6), target=(0, 0, 0), fov=45.0)
_RELIEF_LIGHT = (-1.8, 0.6, 0.9)
# Photometric stereo in colour: three lights 120 degrees apart in azimuth, 35 degrees above the plane, red,
# green and blue. Under one light a diffuse pixel shows n.l, one equation for a normal's two slopes (shape
# from shading is ill-posed); three independent light directions, one per channel, fix both.
_PHOTOMETRIC_LIGHTS = [((2.0 * math.cos(math.radians(35)) * math.cos(a), 2.0 * math.cos(math.radians(35)) * math.sin(a),
                         2.0 * math.sin(math.radians(35))), colour)
                       for a, colour in ((math.radians(-150), (1.0, 0.0, 0.0)), (math.radians(-30), (0.0, 1.0, 0.0)),
                                         (math.radians(90), (0.0, 0.0, 1.0)))]
RELIEF_LIGHTING = ("side", "photometric")
_LOOKS = {"front": (0, 0, -1), "back": (0, 0, 1), "left": (-1, 0, 0), "right": (1, 0, 0),
          "up": (0, 1, 0), "down": (0, -1, 0)}

_BRICKS = "procedural bricks"
_SKYBOX = Optional(Image("a cube-map folder, an image file, or sky", arrays=False), "the procedural sky")
#: A bump height step in texel widths: beyond a few hundred the relief is all grazing slopes.
_BUMP_SCALE = Number(-1000.0, 1000.0)


@register("textured_quad", "TP8 level 0", dict(
    texture=Optional(Image(), "the procedural uv test texture"), lit=Flag(), size=SIZE, spp=SPP))
def textured_quad(texture=None, lit: bool = False, size=DEFAULT_SIZE, spp: int = 16) -> dict:
    """A textured quad: the course's two triangles with UVs, unlit (the texture as is) or lit.

    ``texture``: an image path (sRGB) or array (linear); default the
    procedural uv test texture, black at uv (0, 0) = the top-left corner.
    Unlit shows the texture's colours exactly (an emitting quad, black BSDF);
    lit puts a diffuse quad under the course's point light.
    """
    tex = texture_or_default(texture, "srgb", procedural.uv_test_texture(), channels=3)
    if lit:
        shape = quad("quad", bsdf={"type": "diffuse", "reflectance": tex})
        lights = {"light": course_point_light(position=(-2.0, 1.0, 1.5)), "ambient": ambient(0.05)}
    else:
        shape = quad("quad", bsdf={"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}},
                     emitter={"type": "area", "radiance": tex})
        lights = {}
    return {"type": "scene", "integrator": integrator(max_depth=2), "sensor": camera(**_QUAD_CAMERA, size=size, spp=spp),
            "quad": shape, **lights}


def _relief_scene(bsdf: dict, size, spp: int, light_position, lighting: str = "side") -> dict:
    shape = quad("plane", bsdf=bsdf)
    scene = {"type": "scene", "integrator": integrator(max_depth=3),
             "sensor": camera(**_RELIEF_CAMERA, size=size, spp=spp), "plane": shape, "ambient": ambient(0.03)}
    if lighting == "side":
        scene["light"] = course_point_light(position=light_position)
    elif lighting == "photometric":
        for i, (position, colour) in enumerate(_PHOTOMETRIC_LIGHTS):
            scene[f"light_{'rgb'[i]}"] = course_point_light(position=position, color=colour)
    else:
        raise ValueError(f"lighting must be one of {', '.join(RELIEF_LIGHTING)}, got {lighting!r}")
    return scene


@register("bump", "TP8 level 1", dict(
    height=Optional(Image(), _BRICKS), texture=Optional(Image(), "the bricks' colours"), scale=_BUMP_SCALE,
    light_position=LIGHT, lighting=Choice(RELIEF_LIGHTING), size=SIZE, spp=SPP))
def bump(height=None, texture=None, scale: float = 4.0, light_position=_RELIEF_LIGHT, lighting: str = "side",
         size=DEFAULT_SIZE, spp: int = DEFAULT_SPP) -> dict:
    """Bump mapping: a quad whose normal is perturbed by a height map, lit from the side.

    ``height``: a height-map path (linear; the course's ``bumpmap.png``) or
    array; default procedural bricks. ``texture``: the albedo (sRGB);
    default the bricks' colours. ``scale``: the bump plugin's ``scale``.
    ``lighting``: ``side`` (the course's one light, at ``light_position``) or
    ``photometric`` (red, green and blue lights from three sides: each channel
    then sees the relief under its own light, which fixes both slopes).
    """
    albedo, heights = procedural.bricks(256)
    bsdf = {"type": "bump", "scale": float(scale),
            "height": texture_or_default(height, "linear", heights, channels=1),
            "bsdf": {"type": "diffuse", "reflectance": texture_or_default(texture, "srgb", albedo, channels=3)}}
    return _relief_scene(bsdf, size, spp, light_position, lighting)


@register("normal_map", "TP8 level 1", dict(
    normals=Optional(Image(), "derived from the procedural bricks"), texture=Optional(Image(), "the bricks' colours"),
    flip_y=Flag(), light_position=LIGHT, lighting=Choice(RELIEF_LIGHTING), size=SIZE, spp=SPP))
def normal_map(normals=None, texture=None, flip_y: bool = False, light_position=_RELIEF_LIGHT,
               lighting: str = "side", size=DEFAULT_SIZE, spp: int = DEFAULT_SPP) -> dict:
    """Normal mapping: a quad shaded with a tangent-space normal map, lit from the side.

    ``normals``: a normal-map path (linear RGB = 0.5 m + 0.5; e.g. the course's
    ``brique_norm.png``) or array; default derived from the procedural bricks.
    ``flip_y`` for DirectX-style maps. ``lighting``: as for ``bump``.
    """
    albedo, heights = procedural.bricks(256)
    bsdf = {"type": "normal_map", "flip_y": bool(flip_y),
            "normals": texture_or_default(normals, "linear", procedural.normals_from_height(heights, 4.0), channels=3),
            "bsdf": {"type": "diffuse", "reflectance": texture_or_default(texture, "srgb", albedo, channels=3)}}
    return _relief_scene(bsdf, size, spp, light_position, lighting)


@register("skybox", "TP8 level 2", dict(
    skybox=_SKYBOX, look=Choice(tuple(_LOOKS)), fov=FOV, scale=Number(0.0, 1e4), size=SIZE, spp=SPP))
def skybox(skybox=None, look="front", fov: float = 90.0, scale: float = 1.0, size=DEFAULT_SIZE, spp: int = 4) -> dict:
    """The skybox alone, seen from its centre.

    ``skybox``: a cube-map folder (e.g. ``skybox_lake/``), an equirectangular
    image, one image for all six faces (the parrot ``pic.png``), or a procedural
    sky: ``"cube_sky"`` (the default) or ``"sky"`` (the fits' structured sky); see
    ``scenes.environments``. ``look``: front (-z), back, left, right, up, down.
    """
    up = (0, 0, -1) if look in ("up", "down") else (0, 1, 0)
    return {"type": "scene", "integrator": integrator(max_depth=1),
            "sensor": camera(origin=(0, 0, 0), target=_LOOKS[look], up=up, fov=fov, size=size, spp=spp),
            "sky": environment(skybox, scale=scale)}


@register("mirror", "TP8 level 2", dict(
    skybox=_SKYBOX, mesh=Optional(Image("a .ply, .obj, .glb or .gltf file", arrays=False), "the sphere alone"),
    roughness=Number(0.0, 1.0), size=SIZE, spp=SPP))
def mirror(skybox=None, mesh=None, roughness: float = 0.0, size=DEFAULT_SIZE, spp: int = 32) -> dict:
    """A mirror sphere (the course's reflect(I, N)) inside the skybox, and optionally any mesh beside it.

    The mirror is Mitsuba's ``conductor`` with ``material="none"`` (a perfect
    reflector; ``roughness`` > 0 gives a ``roughconductor``). ``mesh``: a .ply,
    .obj, .glb or .gltf file placed, mirror-finished, beside the sphere.
    """
    if roughness > 0:
        bsdf = {"type": "roughconductor", "material": "none", "alpha": float(roughness) ** 2}
    else:
        bsdf = {"type": "conductor", "material": "none"}
    scene = {"type": "scene", "integrator": integrator(max_depth=8),
             "sensor": camera(origin=(0, 0.4, 3.4), target=(0, 0, 0), fov=50.0, size=size, spp=spp),
             "sky": environment(skybox),
             "sphere": {"type": "sphere", "radius": 0.8, "bsdf": bsdf}}
    if mesh is not None:
        # Sphere on the left, the mesh (fitted in a 0.9 box) on the right.
        scene["sphere"].update(radius=0.6, center=[-0.7, 0.0, 0.0])
        scene.update(_place_mirror_mesh(mesh, bsdf))
    return scene


def _place_mirror_mesh(mesh, bsdf: dict) -> dict:
    """The shapes of a mesh file, mirror-finished, fitted in a unit box to the right of the sphere."""
    import mitsuba as mi

    path = Path(os.fspath(mesh))
    if not path.is_file():
        raise AssetError(path, "no such mesh file")
    suffix = path.suffix.lower()
    placement = mi.ScalarTransform4f().translate([0.75, 0.0, 0.0]).scale(0.9)
    if suffix in (".ply", ".obj"):
        return {"mesh": {"type": suffix[1:], "filename": str(path), "bsdf": bsdf, "to_world": placement}}
    if suffix in (".glb", ".gltf"):
        from ..gltf import load_gltf

        model = load_gltf(path, normalize=True, auto_camera=True, to_world=placement, bsdf=bsdf, environment=None)
        return {f"mesh_{k}": v for k, v in model.items() if k not in ("type", "integrator", "sensor")
                and not (isinstance(v, dict) and v.get("type") in ("point", "spot", "directional"))}
    raise AssetError(path, f"unsupported mesh format {suffix!r}; use .ply, .obj, .glb or .gltf")
