"""The one tangent-frame convention of ``bump`` and ``normal_map`` (``materials.frames.tangent_frame``).

Both plugins must read a slope the same way on every uv layout: a height ramp fed to ``bump``
and the normal map ``scenes.procedural.normals_from_height`` makes of it (glTF +Y up) must give
the same lit image, on a quad whose uv map is mirrored as well as on a plain one, from the uv
frame or from glTF vertex tangents (TANGENT.w = -1 on a mirrored map, as MikkTSpace writes it).
"""
from __future__ import annotations

import numpy as np
import pytest

import materials  # noqa: F401  (first: libLLVM, variant, plugins)
import mitsuba as mi

from bsdf_checks import looking_down_sensor
from scenes.images import bitmap_texture, write_image
from scenes.procedural import normals_from_height

SIZE = 16
TILT = 30.0  # degrees of the ramp's normal
ALBEDO = 0.8


def quad(uvs, tangent=None, sign=None, bsdf=None):
    """The quad z = 0 facing +z over [-1, 1]², corners (-1, 1), (1, 1), (1, -1), (-1, -1) with ``uvs``."""
    positions = np.array([[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]], np.float32)
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    mesh = mi.Mesh("quad", 4, 2, props, has_vertex_normals=True, has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(positions.ravel())
    params["vertex_normals"] = mi.Float(np.tile([0, 0, 1.0], 4).astype(np.float32))
    params["vertex_texcoords"] = mi.Float(np.asarray(uvs, np.float32).ravel())
    params["faces"] = mi.UInt32(np.array([0, 3, 2, 0, 2, 1], np.uint32))
    params.update()
    if tangent is not None:
        mesh.add_attribute("vertex_tangent", 3, mi.Float(np.tile(np.asarray(tangent, np.float32), 4)))
        mesh.add_attribute("vertex_bitangent_sign", 1, mi.Float(np.full(4, sign, np.float32)))
    return mesh


#: uv layouts: name -> (corner uvs, world direction of +u, world direction of +v, glTF tangent, TANGENT.w).
LAYOUTS = {
    "glTF": ([[0, 0], [1, 0], [1, 1], [0, 1]], [1, 0, 0], [0, -1, 0], [1, 0, 0], 1.0),
    "mirrored_u": ([[1, 0], [0, 0], [0, 1], [1, 1]], [-1, 0, 0], [0, -1, 0], [-1, 0, 0], -1.0),
    "mirrored_v": ([[0, 1], [1, 1], [1, 0], [0, 0]], [1, 0, 0], [0, 1, 0], [1, 0, 0], -1.0),
}


def ramp(axis: str) -> np.ndarray:
    t = np.linspace(0.0, 1.0, SIZE, dtype=np.float32)
    h = np.tile(t[None, :], (SIZE, 1)) if axis == "u" else np.tile(t[:, None], (1, SIZE))
    return h[..., None]


def strength() -> float:
    """Scale (bump) = strength (normal map) that tilts the ramp's normal by TILT (one step is 1/(SIZE-1))."""
    return float(np.tan(np.radians(TILT)) * (SIZE - 1))


def render(mesh, to_light) -> np.ndarray:
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
        "sensor": looking_down_sensor(8, spp=4),  # the central half: away from the maps' borders
        "quad": mesh,
        "light": {"type": "directional", "direction": [float(-x) for x in to_light],
                  "irradiance": {"type": "rgb", "value": 1.0}},
    })
    return np.array(mi.render(scene, seed=3))[..., :3]


@pytest.mark.parametrize("use_tangents", [False, True], ids=["uv_frame", "vertex_tangents"])
@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("axis", ["u", "v"])
def test_bump_and_normal_map_light_a_slope_alike(layout, axis, use_tangents, tmp_path):
    uvs, u_dir, v_dir, tangent, w = LAYOUTS[layout]
    diffuse = {"type": "diffuse", "reflectance": {"type": "rgb", "value": ALBEDO}}
    height = ramp(axis)
    bump = {"type": "bump", "scale": strength(), "bsdf": diffuse,
            "height": bitmap_texture(height, "linear", channels=1, wrap_mode="clamp")}
    nmap = {"type": "normal_map", "bsdf": diffuse,
            "normals": bitmap_texture(normals_from_height(height, strength()), "linear", channels=3)}
    # The height rises along +axis, so the surface faces -axis in the world, whatever the layout.
    rising = np.array(u_dir if axis == "u" else v_dir, float)
    normal = np.cos(np.radians(TILT)) * np.array([0, 0, 1.0]) - np.sin(np.radians(TILT)) * rising
    to_light = np.cos(np.radians(50)) * -rising + np.sin(np.radians(50)) * np.array([0, 0, 1.0])
    extra = dict(tangent=tangent, sign=w) if use_tangents else {}
    img_bump = render(quad(uvs, bsdf=bump, **extra), to_light)
    img_nmap = render(quad(uvs, bsdf=nmap, **extra), to_light)
    write_image(tmp_path / "bump.png", img_bump)
    write_image(tmp_path / "normal_map.png", img_nmap)
    expected = ALBEDO / np.pi * float(normal @ to_light)
    flat = ALBEDO / np.pi * float(to_light[2])
    assert expected > 1.1 * flat, "the test slope barely changes the shading: vacuous comparison"
    assert np.isclose(img_bump.mean(), expected, rtol=0.01), \
        f"{layout}, {axis}-ramp: bump gives {img_bump.mean():.4f}, the slope's {expected:.4f} (images in {tmp_path})"
    assert np.abs(img_bump - img_nmap).max() < 2e-3 * expected, \
        f"{layout}, {axis}-ramp: bump and normal_map differ by {np.abs(img_bump - img_nmap).max():.2e}"
