"""``cubemap``: an environment emitter (skybox) from the six faces of a cube map.

==============  =============================  ====================================================  ===============
name            type                           meaning and default                                   differentiable?
==============  =============================  ====================================================  ===============
px ... nz       str, mi.Bitmap or mi.TensorXf  one face each, OpenGL order +X, -X, +Y, -Y, +Z, -Z:   yes, as ``data``
                                               a file (.png/.jpg sRGB-decoded, .exr linear) or
                                               linear float pixels (H, W, 1|3|4); override
                                               ``folder`` and ``sides``
folder          str                            folder with files named px/nx/py/ny/pz/nz, or         --
                                               right/left/top/bottom/front/back, or
                                               rt/lf/up/dn/ft/bk (a prefix such as ``sorbin_rt`` is
                                               allowed), or roof/ground/sides; .png .jpg .jpeg .exr
sides           str, mi.Bitmap or mi.TensorXf  one image for the lateral faces (px, nx, pz, nz) not  --
                                               given otherwise (the course's woods skybox)
scale           float                          radiance multiplier (default 1)                       yes
bsphere_radius  float                          radius of a sphere at the origin bounding the scene   no
                                               (default 1000): the start of ``sample_ray`` (light
                                               tracing) and a floor for the shadow-ray length.
                                               Python plugins get no ``set_scene`` call in
                                               Mitsuba 3.9, so the scene bounds are not known
==============  =============================  ====================================================  ===============

``traverse`` exposes ``data`` (TensorXf of shape (6, N, N, 3), faces in the
order above, linear RGB; ``Differentiable``) and ``scale``. Changing ``data``
rebuilds the seam halo and the sampling distribution (``parameters_changed``).

Example::

    import materials, mitsuba as mi
    from scenes.procedural import sky_cube_faces
    faces = {k: mi.TensorXf(v) for k, v in sky_cube_faces(64).items()}
    scene = mi.load_dict({"type": "scene", "sky": {"type": "cubemap", **faces},
                          "sensor": {"type": "perspective"}})

Conventions (OpenGL, world +Y up). A world direction d is looked up with the
GL_TEXTURE_CUBE_MAP table: the major axis picks the face, then
(sc, tc, ma) = +X: (-z, -y, x), -X: (z, -y, x), +Y: (x, z, y), -Y: (x, -z, y),
+Z: (x, -y, z), -Z: (-x, -y, z); s = (sc/|ma| + 1)/2 is the image column from
the left, t = (tc/|ma| + 1)/2 the image row from the top (row 0 of the file),
which is how an image file uploaded with glTexImage2D without a flip is seen.

Filtering: bilinear within a face; each face is stored with a one-texel halo
copied from the neighbouring faces, so the filter runs across the cube's
edges without seams (no resampling to an equirectangular map).

Sampling: the bilinear filter makes the radiance an exact bilinear patch
between every four neighbouring texel centres, so each face splits into
(N + 1)^2 cells (half cells at the face edges). A discrete distribution picks
a cell by its luminance times its solid angle, then the cell's bilinear
luminance patch is sampled exactly in face coordinates (a, b); the
solid-angle density is P(cell) * bilinear / area(cell) * (1 + a^2 + b^2)^(3/2)
(the cube Jacobian dω = dA / (1 + a^2 + b^2)^(3/2)). The density is thus
proportional to the luminance up to the Jacobian's variation inside a cell,
as Mitsuba's ``envmap`` is up to sin(theta) inside its texels.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from .cubefaces import (FACE_ALIASES, FACE_NAMES, FACES, IMAGE_SUFFIXES, LATERAL,  # noqa: F401  (re-exported)
                        find_folder_faces, load_faces, np_direction_to_face, np_face_to_direction)
from .fittable import Fittable

LUMINANCE = np.array([0.2126, 0.7152, 0.0722], dtype=np.float64)  # Rec. 709 / sRGB primaries


# ---------------------------------------------------------------------------------------------
# The GL cube-map table in Dr.Jit (render time); its numpy twin (load time: halo, distribution)
# is ``cubefaces.np_direction_to_face``, and the tests check the two against each other.
# ---------------------------------------------------------------------------------------------

def dr_direction_to_face(d):
    """Dr.Jit version of ``np_direction_to_face``; also returns the face coordinates a, b."""
    ax, ay, az = dr.abs(d.x), dr.abs(d.y), dr.abs(d.z)
    is_x = (ax >= ay) & (ax >= az)
    is_y = ~is_x & (ay >= az)
    pos = dr.select(is_x, d.x > 0, dr.select(is_y, d.y > 0, d.z > 0))
    axis = dr.select(is_x, mi.UInt32(0), dr.select(is_y, mi.UInt32(1), mi.UInt32(2)))
    face = axis * 2 + dr.select(pos, mi.UInt32(0), mi.UInt32(1))
    ma = dr.maximum(dr.select(is_x, ax, dr.select(is_y, ay, az)), 1e-30)
    # sc: +X -z, -X z, ±Y x, +Z x, -Z -x;  tc: ±X -y, +Y z, -Y -z, ±Z -y
    sc = dr.select(is_x, dr.select(pos, -d.z, d.z), dr.select(is_y | pos, d.x, -d.x))
    tc = dr.select(is_y, dr.select(pos, d.z, -d.z), -d.y)
    inv = dr.rcp(ma)
    return face, sc * inv, tc * inv


def dr_face_to_direction(face, a, b):
    """Dr.Jit version of ``np_face_to_direction`` (unnormalised)."""
    axis = face // 2
    pos = (face & 1) == 0
    one = dr.select(pos, mi.Float(1.0), mi.Float(-1.0))
    x = dr.select(axis == 0, one, dr.select((axis == 2) & ~pos, -a, a))
    y = dr.select(axis == 1, one, -b)
    z = dr.select(axis == 0, dr.select(pos, -a, a), dr.select(axis == 1, dr.select(pos, b, -b), one))
    return mi.Vector3f(x, y, z)


def _halo_index(n):
    """Index (6, n+2, n+2) of the source texel of every texel of the padded faces.

    Interior texels map to themselves; the one-texel border of a face maps to the
    nearest texel of the neighbouring face, found by projecting the border texel's
    centre (just outside the face, |a| or |b| = 1 + 1/n) through the GL table.
    """
    w = n + 2
    # Interior: padded texel (f, j + 1, i + 1) holds real texel (f, j, i).
    f, jj, ii = np.meshgrid(np.arange(6, dtype=np.uint32), np.arange(w, dtype=np.uint32),
                            np.arange(w, dtype=np.uint32), indexing="ij")
    index = (f * n + np.clip(jj, 1, n) - 1) * n + np.clip(ii, 1, n) - 1
    # Border ring only (4n + 4 texels a face): project its centres through the table.
    ring = np.zeros((w, w), dtype=bool)
    ring[[0, -1], :] = True
    ring[:, [0, -1]] = True
    rj, ri = np.nonzero(ring)
    centre = lambda k: (k - 0.5) / n * 2.0 - 1.0  # face coordinate of a padded texel centre
    for face in range(6):
        g, s, t = np_direction_to_face(np_face_to_direction(np.full(ri.shape, face), centre(ri), centre(rj)))
        i = np.clip(np.floor(s * n).astype(np.int64), 0, n - 1)
        j = np.clip(np.floor(t * n).astype(np.int64), 0, n - 1)
        index[face, rj, ri] = (g * n + j) * n + i
    return index.astype(np.uint32)


def cubemap_dict(scale=1.0, bsphere_radius=None, **faces):
    """A ``cubemap`` scene-dict entry with its faces read and checked now, in Python.

    Takes the plugin's parameters (``px`` ... ``nz``, ``folder``, ``sides``: file names,
    ``mi.Bitmap``, ``mi.TensorXf`` or numpy arrays), ``scale`` and ``bsphere_radius``, and returns
    ``{"type": "cubemap", "px": mi.TensorXf, ..., "scale": scale}``. Use it in scene builders and
    commands: a bad face raises ``scenes.AssetError`` here, whereas inside ``mi.load_dict``
    Mitsuba re-raises every plugin error as a ``RuntimeError`` (whose message still carries ours).
    """
    unknown = set(faces) - set(FACES) - {"folder", "sides"}
    if unknown:
        raise ValueError(f"cubemap: unknown parameter(s) {sorted(unknown)}; expected px, nx, py, ny, pz, nz, "
                         "folder, sides, scale")
    data, _ = load_faces(faces.__getitem__, lambda k: faces.get(k) is not None)
    entry = {"type": "cubemap", "scale": float(scale), **{k: mi.TensorXf(data[i]) for i, k in enumerate(FACES)}}
    if bsphere_radius is not None:
        entry["bsphere_radius"] = float(bsphere_radius)
    return entry


def cube_to_equirect(data, width):
    """Resample cube faces (6, N, N, 3) to a (width/2, width, 3) latitude-longitude map for ``envmap``.

    Pixel centres use Mitsuba's ``envmap`` convention: u = phi / 2pi, v = theta / pi,
    direction (sin phi sin theta, cos theta, -cos phi sin theta). Bilinear, across face edges.
    """
    data = np.asarray(data, dtype=np.float32)
    n = data.shape[1]
    padded = data.reshape(-1, 3)[_halo_index(n).ravel()].reshape(6, n + 2, n + 2, 3)
    height = width // 2
    phi = (np.arange(width) + 0.5) / width * 2 * np.pi
    theta = (np.arange(height) + 0.5) / height * np.pi
    phi, theta = np.meshgrid(phi, theta, indexing="xy")
    d = np.stack([np.sin(phi) * np.sin(theta), np.cos(theta), -np.cos(phi) * np.sin(theta)], axis=-1)
    return np_cube_lookup(padded, d)


def np_cube_lookup(padded, d):
    """Bilinear lookup (the emitter's filter, in numpy) of directions d (..., 3) in padded faces."""
    n = padded.shape[1] - 2
    face, s, t = np_direction_to_face(d)
    x = np.clip(s * n + 0.5, 0.5, n + 0.5)
    y = np.clip(t * n + 0.5, 0.5, n + 0.5)
    x0 = np.minimum(np.floor(x).astype(np.int64), n)
    y0 = np.minimum(np.floor(y).astype(np.int64), n)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    p = padded
    top = p[face, y0, x0] * (1 - fx) + p[face, y0, x0 + 1] * fx
    bottom = p[face, y0 + 1, x0] * (1 - fx) + p[face, y0 + 1, x0 + 1] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# The emitter
# ---------------------------------------------------------------------------------------------

class CubeMapEmitter(mi.Emitter):
    """Environment emitter holding six cube-map faces; see the module docstring."""

    #: The faces' radiance (linear RGB, unbounded above) and its scale (materials/fittable.py).
    FITTABLE = {"data": Fittable(0.0, 1000.0, color=True), "scale": Fittable(0.0, 1000.0)}

    def __init__(self, props):
        mi.Emitter.__init__(self, props)
        if not mi.is_rgb:
            raise ValueError(f"cubemap: RGB variants only (the faces are RGB), not {mi.variant()}")

        data, self._labels = load_faces(lambda k: props[k], lambda k: k in props)
        scale = float(props["scale"]) if "scale" in props else 1.0
        if not np.isfinite(scale) or scale < 0:
            raise ValueError(f"cubemap: `scale` must be a finite number >= 0, got {scale}")
        radius = float(props["bsphere_radius"]) if "bsphere_radius" in props else 1000.0
        if not radius > 0:
            raise ValueError(f"cubemap: `bsphere_radius` must be > 0, got {radius}")
        self.m_scale = mi.Float(scale)
        self.m_radius = radius
        self.m_data = mi.TensorXf(data)
        del data  # the faces live on in m_data; the numpy copy would double the peak memory
        # An environment: infinite (no position) and varying with direction.
        self.m_flags = mi.EmitterFlags.Infinite | mi.EmitterFlags.SpatiallyVarying
        self.m_res = -1
        self.parameters_changed([])

    # -- parameters ---------------------------------------------------------------------------

    def traverse(self, cb):
        cb.put("data", self.m_data, mi.ParamFlags.Differentiable)
        cb.put("scale", self.m_scale, mi.ParamFlags.Differentiable)

    def parameters_changed(self, keys):
        if keys and "data" not in keys:
            dr.make_opaque(self.m_scale)
            return
        shape = tuple(self.m_data.shape)
        if len(shape) != 4 or shape[0] != 6 or shape[1] != shape[2] or shape[3] != 3 or shape[1] < 1:
            raise ValueError(f"cubemap: `data` must have shape (6, N, N, 3), got {shape}")
        n = shape[1]
        if n != self.m_res:
            self.m_res = n
            self.m_halo_index = mi.UInt32(_halo_index(n).ravel())
        # Padded faces (6, n+2, n+2, 3): the gather keeps gradients flowing to the real texels.
        idx3 = self.m_halo_index * 3
        flat = self.m_data.array
        padded = [dr.gather(mi.Float, flat, idx3 + c) for c in range(3)]
        self.m_padded = mi.Color3f(*padded)
        dr.eval(self.m_padded)
        dr.make_opaque(self.m_scale)
        self._rebuild_distribution()

    def _rebuild_distribution(self):
        """Sampling cells: the bilinear patches between texel centres, weighted by their integral.

        Eval is bilinear between texel centres, so each face splits into (n + 1)^2 cells whose
        corners are texel centres (half cells along the face edges, where the halo gives the
        corner values). Within a cell the luminance is exactly a bilinear patch, which
        ``warp.square_to_bilinear`` samples; a cell's weight is its corners' mean times its
        solid angle (area / (1 + a^2 + b^2)^(3/2) at its centre). So the density follows the
        radiance's luminance up to the slow variation of the Jacobian inside a cell.
        """
        n = self.m_res
        # Luminance in Dr.Jit, one array to numpy (not the three channels: six 2048² faces are 300 MB each way).
        r, g, b = (dr.detach(c) for c in self.m_padded)
        lum = dr.maximum(float(LUMINANCE[0]) * r + float(LUMINANCE[1]) * g + float(LUMINANCE[2]) * b, 0.0)
        lum = np.array(lum, dtype=np.float32).reshape(6, n + 2, n + 2)
        del r, g, b
        # Corner values: texel centres 1..n, and the face edges (padded 0.5 and n + 0.5, half way to the halo).
        lum = np.concatenate([0.5 * (lum[:, :1] + lum[:, 1:2]), lum[:, 1:-1], 0.5 * (lum[:, -2:-1] + lum[:, -1:])], 1)
        lum = np.concatenate([0.5 * (lum[:, :, :1] + lum[:, :, 1:2]), lum[:, :, 1:-1],
                              0.5 * (lum[:, :, -2:-1] + lum[:, :, -1:])], 2)
        edges = np.concatenate([[-1.0], (np.arange(1, n + 1) - 0.5) * 2.0 / n - 1.0, [1.0]])  # vertex a (or b)
        width, centre = np.diff(edges), 0.5 * (edges[1:] + edges[:-1])
        r2 = 1.0 + centre[None, :] ** 2 + centre[:, None] ** 2
        solid_angle = (width[None, :] * width[:, None] / (r2 * np.sqrt(r2))).astype(np.float32)  # rows b, columns a
        mean = 0.25 * (lum[:, :-1, :-1] + lum[:, :-1, 1:] + lum[:, 1:, :-1] + lum[:, 1:, 1:])
        weight = mean * solid_angle[None]
        total = weight.sum()
        if not (np.isfinite(total) and total > 0):
            lum = np.ones_like(lum)  # a black sky: sample by solid angle so that pdf > 0 everywhere
            weight = np.broadcast_to(solid_angle[None], mean.shape)
        self.m_vertex = mi.Float(np.ascontiguousarray(lum, np.float32).ravel())
        self.m_distr = mi.DiscreteDistribution(mi.Float(np.ascontiguousarray(weight, np.float32).ravel()))

    def _cell_corners(self, face, cx, cy, active):
        """Normalised luminance at the corners (v00, v10, v01, v11) of cell (cx, cy) of a face."""
        w = self.m_res + 2
        base = (face * w + cy) * w + cx
        v = [dr.gather(mi.Float, self.m_vertex, base + o, active) for o in (0, 1, w, w + 1)]
        # Mitsuba's bilinear warp expects a normalised patch (corner mean 1): its pdf is the interpolant.
        inv_mean = 4.0 / dr.maximum(v[0] + v[1] + v[2] + v[3], 1e-30)
        return [c * inv_mean for c in v]

    def _cell_of(self, x):
        """Padded coordinate x in [0.5, n + 0.5] -> (cell index, its start, its width) along one axis."""
        n = self.m_res
        c = mi.UInt32(dr.clip(dr.floor(x), 0, n))
        start = dr.select(c == 0, 0.5, mi.Float(c))
        size = dr.select((c == 0) | (c == n), 0.5, 1.0)
        return c, start, size

    # -- lookups ------------------------------------------------------------------------------

    def _radiance(self, d, active=True):
        """Bilinear lookup of direction d in the padded faces, times ``scale``."""
        n = self.m_res
        face, a, b = dr_direction_to_face(d)
        # Continuous padded-texel coordinates: real texel i has its centre at i + 1.
        x = dr.clip((a + 1.0) * (0.5 * n) + 0.5, 0.5, n + 0.5)
        y = dr.clip((b + 1.0) * (0.5 * n) + 0.5, 0.5, n + 0.5)
        x0 = mi.UInt32(dr.minimum(dr.floor(x), n))
        y0 = mi.UInt32(dr.minimum(dr.floor(y), n))
        fx, fy = x - mi.Float(x0), y - mi.Float(y0)
        w = n + 2
        base = (face * w + y0) * w + x0

        def texel(offset):
            return dr.gather(mi.Color3f, self.m_padded, base + offset, active)

        top = dr.lerp(texel(0), texel(1), fx)
        bottom = dr.lerp(texel(w), texel(w + 1), fx)
        return dr.lerp(top, bottom, fy) * self.m_scale

    def _pdf(self, d, active=True):
        """Solid-angle density of ``sample_direction`` at direction d."""
        n = self.m_res
        face, a, b = dr_direction_to_face(d)
        x = dr.clip((a + 1.0) * (0.5 * n) + 0.5, 0.5, n + 0.5)
        y = dr.clip((b + 1.0) * (0.5 * n) + 0.5, 0.5, n + 0.5)
        (cx, x0, wx), (cy, y0, wy) = self._cell_of(x), self._cell_of(y)
        pmf = self.m_distr.eval_pmf_normalized((face * (n + 1) + cy) * (n + 1) + cx, active)
        v = self._cell_corners(face, cx, cy, active)
        local = mi.Point2f(dr.clip((x - x0) / wx, 0, 1), dr.clip((y - y0) / wy, 0, 1))
        in_cell = mi.warp.square_to_bilinear_pdf(*v, local)
        # Cell density in (a, b): pmf * bilinear / area; to solid angle: x (1 + a^2 + b^2)^(3/2).
        area = wx * wy * (4.0 / (n * n))
        r2 = 1.0 + a * a + b * b
        return dr.select(active & (pmf > 0), pmf * in_cell / area * r2 * dr.sqrt(r2), 0.0)

    # -- Emitter interface --------------------------------------------------------------------

    def eval(self, si, active=True):
        # Rays that miss the scene: si.wi points back along the ray, the sky is seen along -wi.
        return dr.select(active, self._radiance(-si.wi, active), 0.0)

    def _sample_dir(self, sample, active):
        n = self.m_res
        # Pick a cell by its weight, reusing the rest of sample.x for the position inside it.
        index, u, pmf = self.m_distr.sample_reuse_pmf(sample.x, active)
        per_face = (n + 1) * (n + 1)
        face = index // per_face
        rest = index - face * per_face
        cy = rest // (n + 1)
        cx = rest - cy * (n + 1)
        # Sample the cell's bilinear luminance patch.
        v = self._cell_corners(face, cx, cy, active)
        local, in_cell = mi.warp.square_to_bilinear(*v, mi.Point2f(u, sample.y))
        wx = dr.select((cx == 0) | (cx == n), 0.5, 1.0)
        wy = dr.select((cy == 0) | (cy == n), 0.5, 1.0)
        x = dr.select(cx == 0, 0.5, mi.Float(cx)) + local.x * wx
        y = dr.select(cy == 0, 0.5, mi.Float(cy)) + local.y * wy
        a = (x - 0.5) * (2.0 / n) - 1.0
        b = (y - 0.5) * (2.0 / n) - 1.0
        d = dr.normalize(dr_face_to_direction(face, a, b))
        # Density in (a, b): pmf * bilinear / area; dω = dA / (1 + a^2 + b^2)^(3/2).
        area = wx * wy * (4.0 / (n * n))
        r2 = 1.0 + a * a + b * b
        pdf = dr.select(pmf > 0, pmf * in_cell / area * r2 * dr.sqrt(r2), 0.0)
        return d, pdf

    def sample_direction(self, it, sample, active=True):
        d, pdf = self._sample_dir(sample, active)
        active = active & (pdf > 0)
        # A point beyond any geometry, so that the shadow ray (spawn_ray_to(ds.p)) tests the whole segment.
        dist = 2.0 * dr.maximum(self.m_radius, dr.norm(it.p)) + 1e4
        ds = dr.zeros(mi.DirectionSample3f)
        ds.p = it.p + d * dist
        ds.n = -d
        ds.uv = mi.Point2f(0.0)
        ds.time = it.time
        ds.pdf = dr.select(active, pdf, 0.0)
        ds.delta = mi.Bool(False)
        ds.emitter = mi.EmitterPtr(self)
        ds.d = d
        ds.dist = dist
        weight = dr.select(active, self._radiance(d, active) / pdf, 0.0)
        return ds, mi.Spectrum(weight)

    def pdf_direction(self, it, ds, active=True):
        return dr.select(active, self._pdf(ds.d, active), 0.0)

    def eval_direction(self, it, ds, active=True):
        return dr.select(active, self._radiance(ds.d, active), 0.0)

    def sample_ray(self, time, sample1, sample2, sample3, active=True):
        # Direction toward the sky, then a ray from the bounding disc coming in along -d.
        d, pdf = self._sample_dir(sample3, active)
        offset = mi.warp.square_to_uniform_disk_concentric(sample2)
        r = self.m_radius
        frame = mi.Frame3f(d)
        origin = (frame.to_world(mi.Vector3f(offset.x, offset.y, 0.0)) + d) * r
        ray = mi.Ray3f(origin, -d)
        ray.time = time
        weight = self._radiance(d, active) * (dr.pi * r * r) / pdf
        return ray, mi.Spectrum(dr.select(active & (pdf > 0), weight, 0.0))

    def sample_wavelengths(self, si, sample, active=True):
        # RGB rendering: no wavelengths to draw; the weight is the radiance seen along -wi.
        return dr.zeros(mi.Color0f), mi.Spectrum(self._radiance(-si.wi, active))

    def pdf_wavelengths(self, wavelengths, active=True):
        return mi.Spectrum(1.0)

    def sample_position(self, time, sample, active=True):
        # An environment has no position to sample (as Mitsuba's envmap, which returns NaN here).
        return dr.zeros(mi.PositionSample3f), mi.Float(dr.nan)

    def pdf_position(self, ps, active=True):
        return mi.Float(0.0)

    def bbox(self):
        return mi.ScalarBoundingBox3f()  # invalid: occupies no region of space

    def to_string(self):
        return (f"CubeMapEmitter[res={self.m_res}, scale={dr.slice(self.m_scale, 0) if dr.width(self.m_scale) else '?'}, "
                f"faces={self._labels}]")


mi.register_emitter("cubemap", lambda props: CubeMapEmitter(props))
