"""Procedural textures, heights and skies, so that every preset runs with no asset on disk.

All functions return float32 numpy arrays ``(H, W, C)`` of *linear* values,
row 0 at the top (uv (0, 0) at the top-left, as glTF and Mitsuba's bitmap).
"""
from __future__ import annotations

import numpy as np

from materials.cubefaces import FACES, face_directions


def _uv_grid(width: int, height: int):
    """Texel-centre coordinates u (right) and v (down), each in (0, 1)."""
    u = (np.arange(width, dtype=np.float32) + 0.5) / width
    v = (np.arange(height, dtype=np.float32) + 0.5) / height
    return np.meshgrid(u, v)


def checker(size: int = 256, squares: int = 8, colors=((0.8, 0.8, 0.8), (0.1, 0.1, 0.1))) -> np.ndarray:
    """A two-colour checkerboard (linear RGB)."""
    u, v = _uv_grid(size, size)
    parity = (np.floor(u * squares) + np.floor(v * squares)) % 2
    a, b = (np.asarray(c, np.float32) for c in colors)
    return np.where(parity[..., None] > 0, b, a).astype(np.float32)


def uv_test_texture(size: int = 256) -> np.ndarray:
    """The course's TP8 level-0 texture stand-in: a u->red, v->green gradient with a checker.

    It is asymmetric on purpose: a flipped or rotated mapping shows at once
    (black corner at uv (0, 0), the top-left; yellow at uv (1, 1)).
    """
    u, v = _uv_grid(size, size)
    parity = ((np.floor(u * 8) + np.floor(v * 8)) % 2).astype(np.float32)
    rgb = np.stack([u, v, 0.25 + 0.5 * parity], axis=-1)
    return (rgb ** 2.2).astype(np.float32)  # an sRGB-looking gradient, stored linear


def bricks(size: int = 256, rows: int = 8, mortar: float = 0.06) -> tuple[np.ndarray, np.ndarray]:
    """A running-bond brick wall: (albedo RGB, height in [0, 1]) with recessed mortar joints."""
    u, v = _uv_grid(size, size)
    row = np.floor(v * rows)
    offset = 0.5 * (row % 2)
    bu = (u * rows / 2 + offset) % 1.0  # bricks twice as wide as tall
    bv = (v * rows) % 1.0
    # Distance to the nearest joint, in brick-height units, shapes a bevelled brick.
    d = np.minimum(np.minimum(bu, 1 - bu) * 2.0, np.minimum(bv, 1 - bv))
    height = np.clip((d - mortar * 0.5) / mortar, 0.0, 1.0).astype(np.float32)
    rng = np.random.default_rng(7)
    tint = rng.uniform(0.8, 1.1, size=(rows + 1, 2 * rows + 2))
    col = np.floor(u * rows / 2 + offset).astype(int)
    brick_rgb = np.array([0.45, 0.16, 0.08], np.float32)[None, None, :] * tint[row.astype(int), col][..., None]
    mortar_rgb = np.array([0.55, 0.53, 0.5], np.float32)
    albedo = np.where(height[..., None] > 0.5, brick_rgb, mortar_rgb).astype(np.float32)
    return albedo, height[..., None]


def height_bumps(size: int = 128, bumps: int = 4) -> np.ndarray:
    """A grid of smooth round bumps (cos² profile), height in [0, 1], 1 channel."""
    u, v = _uv_grid(size, size)
    cu = (u * bumps) % 1.0 - 0.5
    cv = (v * bumps) % 1.0 - 0.5
    r = np.sqrt(cu ** 2 + cv ** 2) / 0.45
    h = np.where(r < 1.0, np.cos(0.5 * np.pi * np.minimum(r, 1.0)) ** 2, 0.0)
    return h.astype(np.float32)[..., None]


def height_ramp(size: int = 64, axis: str = "u") -> np.ndarray:
    """A linear ramp rising along +u (or +v), from 0 to 1: a known, constant slope."""
    u, v = _uv_grid(size, size)
    return (u if axis == "u" else v).astype(np.float32)[..., None]


def normals_from_height(height: np.ndarray, strength: float = 1.0) -> np.ndarray:
    """Tangent-space normal map (RGB = 0.5 m + 0.5, +Y up as glTF) of a height field.

    Central differences in texel units, as the course's bump slides; the
    tangent frame's +Y (bitangent) points to decreasing v (up the image), so a
    height rising down the image tilts the normal towards -Y.
    """
    h = np.pad(np.asarray(height, np.float32)[..., 0], 1, mode="edge")  # clamp at the borders
    du = 0.5 * (h[1:-1, 2:] - h[1:-1, :-2]) * strength
    dv_down = 0.5 * (h[2:, 1:-1] - h[:-2, 1:-1]) * strength
    dv_up = -dv_down
    m = np.stack([-du, -dv_up, np.ones_like(du)], axis=-1)
    m /= np.linalg.norm(m, axis=-1, keepdims=True)
    return (0.5 * m + 0.5).astype(np.float32)


def stripes(size: int = 128, count: int = 4, axis: str = "u", low: float = 0.0, high: float = 1.0) -> np.ndarray:
    """Alternating bands of two values (a metalness or roughness map), 1 channel."""
    u, v = _uv_grid(size, size)
    t = u if axis == "u" else v
    return np.where(np.floor(t * count) % 2 > 0, high, low).astype(np.float32)[..., None]


def smooth_field(size: int = 64, seed: int = 0, low: float = 0.0, high: float = 1.0, frequency: int = 3) -> np.ndarray:
    """A smooth random field in [low, high] (a sum of a few random sinusoids), 1 channel."""
    rng = np.random.default_rng(seed)
    u, v = _uv_grid(size, size)
    f = np.zeros_like(u)
    for _ in range(6):
        ku, kv = rng.integers(-frequency, frequency + 1, size=2)
        f += np.sin(2 * np.pi * (ku * u + kv * v) + rng.uniform(0, 2 * np.pi))
    f = (f - f.min()) / max(float(f.max() - f.min()), 1e-6)
    return (low + (high - low) * f).astype(np.float32)[..., None]


def ambient_occlusion_stripes(size: int = 128) -> np.ndarray:
    """An AO-like map: soft dark grooves (1 = unoccluded), 1 channel."""
    u, v = _uv_grid(size, size)
    groove = np.exp(-(((u * 4) % 1.0 - 0.5) ** 2) / 0.01) + np.exp(-(((v * 4) % 1.0 - 0.5) ** 2) / 0.01)
    return np.clip(1.0 - 0.6 * groove, 0.0, 1.0).astype(np.float32)[..., None]


# --- procedural skies ---------------------------------------------------------------------------

def procedural_environment(width: int = 256) -> np.ndarray:
    """The structured sky ``"sky"``: a linear equirectangular map (H = W/2) for Mitsuba's ``envmap``.

    A blue gradient, a bright ground bounce, two sun-like lobes and stripes along the horizon.
    Structured light on purpose: under a uniform environment a rough and a smooth surface look
    alike, so roughness cannot be recovered. Every fit config's ``environment = "sky"`` is this map.
    """
    h = width // 2
    v = (np.arange(h) + 0.5) / h
    u = (np.arange(width) + 0.5) / width
    theta = v[:, None] * np.pi  # 0 at +Y (Mitsuba's envmap: v=0 is up)
    phi = u[None, :] * 2 * np.pi
    d = np.stack([np.sin(theta) * np.cos(phi), np.cos(theta) + 0 * phi, np.sin(theta) * np.sin(phi)], -1)
    up = np.clip(d[..., 1], -1, 1)
    sky = np.where(up[..., None] > 0, (1 - up[..., None]) * np.array([0.9, 0.9, 1.0]) + up[..., None] * np.array(
        [0.25, 0.4, 0.9]), np.array([0.35, 0.3, 0.25]) * (1 + up[..., None]) + 0.05)
    for direction, power, size in (((0.5, 0.6, 0.62), 6.0, 0.15), ((-0.7, 0.3, -0.6), 2.0, 0.3)):
        s = np.asarray(direction) / np.linalg.norm(direction)
        cosang = np.clip(d @ s, -1, 1)
        sky = sky + power * np.exp((cosang - 1) / (size * size))[..., None]
    # Stripes along the horizon: texture that rough and smooth reflections tell apart.
    sky = sky + 0.5 * (np.sin(phi * 12) > 0)[..., None] * np.exp(-(up / 0.15) ** 2)[..., None]
    return sky.astype(np.float32)


def sky_radiance(d, sun_direction=(0.5, 0.45, 0.74), sun_radius_deg: float = 2.0, sun_radiance: float = 400.0,
                 zenith=(0.12, 0.28, 0.75), horizon=(0.75, 0.8, 0.9), ground=(0.09, 0.08, 0.07)):
    """Linear RGB radiance of the procedural sky along unit directions ``d`` (..., 3), world +Y up.

    A horizon-to-zenith gradient above the horizon, a darker ground below (blended over a few
    degrees so the horizon is not a hard edge), and a small disc of ``sun_radiance`` times a warm
    white of angular radius ``sun_radius_deg`` around ``sun_direction``.
    """
    d = np.asarray(d, dtype=np.float64)
    elevation = np.arcsin(np.clip(d[..., 1], -1.0, 1.0))
    zenith, horizon, ground = (np.asarray(c, np.float64) for c in (zenith, horizon, ground))
    up = np.clip(elevation / (np.pi / 2), 0.0, 1.0)[..., None] ** 0.6  # fast blue-up above the horizon
    sky = horizon * (1.0 - up) + zenith * up
    below = np.clip(-elevation / np.radians(4.0), 0.0, 1.0)[..., None]  # ground fades in over 4 degrees
    colour = sky * (1.0 - below) + ground * below
    sun = np.asarray(sun_direction, dtype=np.float64)
    sun = sun / np.linalg.norm(sun)
    in_disc = (d @ sun) >= np.cos(np.radians(sun_radius_deg))
    colour = colour + in_disc[..., None] * sun_radiance * np.array([1.0, 0.93, 0.82])
    return colour


def sky_cube_faces(size: int = 128, sun_direction=(0.5, 0.45, 0.74), sun_radius_deg: float = 2.0,
                   sun_radiance: float = 400.0, supersample: int = 3, **colours) -> dict[str, np.ndarray]:
    """The sunny sky ``"cube_sky"`` as the six faces of an OpenGL cube map (``materials.cubefaces``).

    Returns ``{"px", "nx", "py", "ny", "pz", "nz"} -> float32 (size, size, 3)`` linear RGB, row 0 at
    the top of each face as the ``cubemap`` emitter expects (``mi.TensorXf(face)`` for in-memory use).
    Each texel averages ``supersample``² directions, so the sun's disc edge is antialiased.
    ``colours`` may set ``zenith``, ``horizon`` and ``ground`` (linear RGB), see ``sky_radiance``.
    """
    if int(size) < 1:
        raise ValueError(f"size must be >= 1, got {size}")
    size, ss = int(size), max(1, int(supersample))
    # Sub-texel sample positions in face coordinates, (size * ss) per axis.
    coords = (np.arange(size * ss) + 0.5) / (size * ss) * 2.0 - 1.0
    a, b = np.meshgrid(coords, coords, indexing="xy")  # a: columns (s), b: rows (t)
    faces = {}
    for index, key in enumerate(FACES):
        rgb = sky_radiance(face_directions(index, a, b), sun_direction, sun_radius_deg, sun_radiance,
                           **colours)
        faces[key] = rgb.reshape(size, ss, size, ss, 3).mean(axis=(1, 3)).astype(np.float32)
    return faces
