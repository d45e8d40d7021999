"""The PBR course (TP9): the Phong family, emission and occlusion, and glTF metallic-roughness spheres.

Level 0 is the course's own model (``phong``) with albedo, metalness,
roughness (specular) and ambient-occlusion maps; level 1 adds emission
(Mitsuba's ``area`` emitter with a textured radiance); level 2 is a known PBR
model (``gltf_pbr``, glTF 2.0 appendix B). The course's light, a point light
at (-2, 1, -1.5) of colour (1, 1, 1), is every preset's default, and its
"ambient" term is a dim constant environment light.
"""
from __future__ import annotations

from materials.phong import SHININESS_MAX

from .. import procedural
from . import register
from .common import (COURSE_LIGHT_POSITION, DEFAULT_SIZE, DEFAULT_SPP, ambient, camera, course_point_light,
                     environment, integrator, rgb_or_texture, texture_or_default)
from .options import LIGHT, SIZE, SPP, Colour, Image, Number, Optional

# Looking from the light's side (the light is at z = -1.5) so the lit hemisphere faces the camera.
_SPHERE_CAMERA = dict(origin=(0.0, 0.3, -3.6), target=(0, 0, 0), fov=38.0)
_DEFAULT_DIFFUSE = (0.8, 0.25, 0.1)

# The rules of the options the presets share (options.py).
_COLOUR_OR_IMAGE = Colour(0.0, 1.0, image=True)
_SHININESS = Number(0.0, SHININESS_MAX)
_LIGHT = Optional(LIGHT, "no point light")
#: The constant environment's radiance: the course's "ambient" is a few hundredths of the light.
_AMBIENT = Number(0.0, 100.0)
_PHONG_RULES = dict(diffuse=_COLOUR_OR_IMAGE, shininess=_SHININESS, light_position=_LIGHT, ambient_level=_AMBIENT,
                    size=SIZE, spp=SPP)


def _phong_rules(without: tuple = (), **extra) -> dict:
    """The Phong family's shared rules, less the options a preset lacks, plus its own."""
    return {**{k: v for k, v in _PHONG_RULES.items() if k not in without}, **extra}

#: Spheres per side of the pbr_spheres grid: count² shapes and BSDFs; 32 (1024 spheres) loads in a fraction
#: of a second, and far more would only shrink each sphere below a pixel.
MAX_SPHERE_COUNT = 32


def _phong_scene(bsdf: dict, size, spp: int, light_position, ambient_level, emitter: dict | None = None) -> dict:
    sphere = {"type": "sphere", "radius": 1.0, "bsdf": bsdf,
              # Poles on the y axis, so that latitude-longitude maps stand upright.
              "to_world": _upright_sphere()}
    if emitter is not None:
        sphere["emitter"] = emitter
    scene = {"type": "scene", "integrator": integrator(max_depth=4),
             "sensor": camera(**_SPHERE_CAMERA, size=size, spp=spp), "sphere": sphere,
             "ambient": ambient(ambient_level)}
    if light_position is not None:
        scene["light"] = course_point_light(position=light_position)
    return scene


def _upright_sphere():
    import mitsuba as mi

    # Mitsuba's sphere has its poles on z; rotate them onto y (glTF/OpenGL's up).
    return mi.ScalarTransform4f().rotate([1, 0, 0], -90.0)


def _phong(diffuse=_DEFAULT_DIFFUSE, specular=0.5, shininess=60.0, metalness=0.0, occlusion=1.0,
           metal_color=(0.664, 0.824, 0.850)) -> dict:
    return {"type": "phong",
            "diffuse": rgb_or_texture(diffuse, "srgb", 3),
            "specular": rgb_or_texture(specular, "linear", 1),
            "shininess": rgb_or_texture(shininess, "linear", 1),
            "metalness": rgb_or_texture(metalness, "linear", 1),
            "occlusion": rgb_or_texture(occlusion, "linear", 1),
            "metal_color": {"type": "rgb", "value": list(map(float, metal_color))}}


@register("phong", "TP9 level 0", _phong_rules(specular=Number(0.0, 1.0)))
def phong(diffuse=_DEFAULT_DIFFUSE, specular: float = 0.5, shininess: float = 60.0,
          light_position=COURSE_LIGHT_POSITION, ambient_level: float = 0.05, size=DEFAULT_SIZE,
          spp: int = DEFAULT_SPP) -> dict:
    """The course's Phong sphere: diffuse colour plus an energy-normalised specular lobe."""
    return _phong_scene(_phong(diffuse, specular, shininess), size, spp, light_position, ambient_level)


@register("phong_albedo", "TP9 level 0", _phong_rules(
    without=("diffuse",), albedo=Optional(Image(), "the procedural uv test texture")))
def phong_albedo(albedo=None, shininess: float = 60.0, light_position=COURSE_LIGHT_POSITION,
                 ambient_level: float = 0.05, size=DEFAULT_SIZE, spp: int = DEFAULT_SPP) -> dict:
    """The "albedo" material: the diffuse colour from a texture (``DuckTexture.png``, ``WaterBottleTexture.png``)."""
    diffuse = texture_or_default(albedo, "srgb", procedural.uv_test_texture(256), channels=3)
    return _phong_scene(_phong(diffuse=diffuse, shininess=shininess), size, spp, light_position, ambient_level)


@register("phong_metalness", "TP9 level 0", _phong_rules(
    metalness=Optional(Image(), "procedural stripes"), metal_color=Colour(0.0, 1.0)))
def phong_metalness(metalness=None, diffuse=_DEFAULT_DIFFUSE, shininess: float = 60.0,
                    metal_color=(0.664, 0.824, 0.850), light_position=COURSE_LIGHT_POSITION,
                    ambient_level: float = 0.05, size=DEFAULT_SIZE, spp: int = DEFAULT_SPP) -> dict:
    """The metalness blend: colour = R·metal + (1 − R)·dielectric from a metalness map (``metalnessmap.png``)."""
    metal = texture_or_default(metalness, "linear", procedural.stripes(128, count=6, axis="u"), channels=1)
    bsdf = _phong(diffuse=diffuse, shininess=shininess, metalness=metal, metal_color=metal_color)
    return _phong_scene(bsdf, size, spp, light_position, ambient_level)


@register("phong_roughness", "TP9 level 0", _phong_rules(
    roughness=Optional(Image(), "procedural stripes")))
def phong_roughness(roughness=None, diffuse=_DEFAULT_DIFFUSE, shininess: float = 60.0,
                    light_position=COURSE_LIGHT_POSITION, ambient_level: float = 0.05, size=DEFAULT_SIZE,
                    spp: int = DEFAULT_SPP) -> dict:
    """The course's "roughness map" material: the specular term multiplied by a map."""
    spec = texture_or_default(roughness, "linear", procedural.stripes(128, count=6, axis="v", low=0.1, high=0.9), channels=1)
    return _phong_scene(_phong(diffuse=diffuse, specular=spec, shininess=shininess), size, spp, light_position,
                        ambient_level)


@register("phong_ao", "TP9 level 1", _phong_rules(
    without=("shininess",), occlusion=Optional(Image(), "procedural grooves")))
def phong_ao(occlusion=None, diffuse=_DEFAULT_DIFFUSE, light_position=COURSE_LIGHT_POSITION,
             ambient_level: float = 0.05, size=DEFAULT_SIZE, spp: int = DEFAULT_SPP) -> dict:
    """Ambient occlusion: the result multiplied by an AO map (``AOmap.png``, ``AOmap2.png``)."""
    ao = texture_or_default(occlusion, "linear", procedural.ambient_occlusion_stripes(128), channels=1)
    return _phong_scene(_phong(diffuse=diffuse, occlusion=ao), size, spp, light_position, ambient_level)


@register("emission", "TP9 level 1", _phong_rules(
    without=("shininess",), emissive=Optional(_COLOUR_OR_IMAGE, "procedural stripes"), strength=Number(0.0, 1e4)))
def emission(emissive=None, strength: float = 2.0, diffuse=(0.3, 0.3, 0.3), light_position=None,
             ambient_level: float = 0.02, size=DEFAULT_SIZE, spp: int = DEFAULT_SPP) -> dict:
    """An emissive sphere (textured radiance × ``strength``) lighting a floor, in a dim room.

    Emission is Mitsuba's ``area`` emitter with a textured ``radiance``; the
    sphere keeps a ``phong`` BSDF, as glTF's emissive materials keep theirs.
    """
    import mitsuba as mi

    # Mitsuba's area emitter has no scale of its own: scale the texels (or the colour) instead.
    radiance = rgb_or_texture(emissive, "srgb", 3) if emissive is not None else texture_or_default(
        None, "srgb", procedural.stripes(128, count=8, axis="v", low=0.05, high=1.0), channels=3)
    radiance = _scaled(radiance, float(strength))
    scene = _phong_scene(_phong(diffuse=diffuse), size, spp, light_position, ambient_level,
                         emitter={"type": "area", "radiance": radiance})
    scene["sphere"]["to_world"] = mi.ScalarTransform4f().translate([0, 0.1, 0]).scale(0.7).rotate([1, 0, 0], -90.0)
    scene["floor"] = {"type": "disk", "to_world": mi.ScalarTransform4f().translate([0, -0.6, 0]).rotate([1, 0, 0], -90).scale(3.0),
                      "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.6, 0.6, 0.6]}}}
    return scene


def _scaled(texture_dict: dict, factor: float) -> dict:
    """A texture dict (``rgb`` or float ``bitmap``) with its values multiplied by ``factor``."""
    import mitsuba as mi
    import numpy as np

    if factor == 1.0:
        return texture_dict
    if texture_dict["type"] == "rgb":
        return {**texture_dict, "value": [v * factor for v in texture_dict["value"]]}
    return {**texture_dict, "bitmap": mi.Bitmap(np.asarray(texture_dict["bitmap"], dtype=np.float32) * factor)}


@register("pbr_spheres", "TP9 level 2", dict(
    base_color=_COLOUR_OR_IMAGE, count=Number(2, MAX_SPHERE_COUNT, integer=True),
    skybox=Optional(Image("a cube-map folder, an image file, or sky", arrays=False), "the procedural sky"),
    light_position=_LIGHT, size=SIZE, spp=SPP))
def pbr_spheres(base_color=(0.9, 0.55, 0.2), count: int = 5, skybox=None, light_position=None,
                size=DEFAULT_SIZE, spp: int = DEFAULT_SPP) -> dict:
    """A grid of ``gltf_pbr`` spheres: metallic 0 → 1 left to right, roughness 0 → 1 top to bottom, in the skybox."""
    import mitsuba as mi

    n = count
    base = rgb_or_texture(base_color, "srgb", 3)  # an image is read once, not once per sphere
    spacing = 2.2
    half = 0.5 * spacing * (n - 1)
    scene = {"type": "scene", "integrator": integrator(max_depth=4),
             "sensor": camera(origin=(0, 0, 4.2 * n), target=(0, 0, 0), fov=2 * 14.5, size=size, spp=spp),
             "sky": environment(skybox)}
    for row in range(n):
        for col in range(n):
            metallic = col / (n - 1)
            roughness = row / (n - 1)
            scene[f"sphere_r{row}_m{col}"] = {
                "type": "sphere", "radius": 1.0,
                "to_world": mi.ScalarTransform4f().translate([col * spacing - half, half - row * spacing, 0.0]),
                "bsdf": {"type": "gltf_pbr", "base_color": base,
                         "metallic": {"type": "uniform", "value": metallic},
                         "roughness": {"type": "uniform", "value": roughness}},
            }
    if light_position is not None:
        scene["light"] = course_point_light(position=light_position)
    return scene
