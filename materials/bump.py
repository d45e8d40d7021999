"""``bump``: the course's bump mapping (TP8 level 1), a height map perturbing a nested BSDF's normal.

========  ===================  =====================================================  ================
name      type                 meaning and default                                    differentiable?
========  ===================  =====================================================  ================
bsdf      BSDF                 the material whose normal is perturbed (``diffuse``)   its own params
height    texture (1 channel)  linear height per texel, required (use a float         yes (texels)
                               ``bitmap`` from ``scenes.images.bitmap_texture``)
scale     float                displacement of a unit height step, *in texel widths*  yes
                               (default 1); negative values invert the relief
========  ===================  =====================================================  ================

The perturbation is the course's, done right (slides of TP8)::

    du = scale/2 * [h(i+1, j) - h(i-1, j)]      (i: texel column, +u; j: texel row, +v)
    dv = scale/2 * [h(i, j+1) - h(i, j-1)]
    n_tangent = normalize(cross((1, 0, du), (0, 1, dv))) = normalize((-du, -dv, 1))

with h read from the ``height`` texture one texel either side of the shading point (texel size
from ``height.resolution()``, bilinear between texel centres). ``n_tangent`` is mapped to world
space through the tangent frame T = dp_du (made orthogonal to the normal, unit length),
B = the unit vector of N x T that points towards +v, N = the shading normal; on meshes that
carry ``vertex_tangent``/``vertex_bitangent_sign`` (glTF), T is the vertex tangent and B the
opposite of the glTF bitangent (which points to -v), smooth across triangles. This is the normal
of the displaced surface p + scale * h * N when one texel measures one unit of length along T
and B: **``scale`` is the height, in texel widths, of a unit step of h**. A smooth height field
H(u, v) therefore gives the slope ``scale * dH/du / width``: the same ``scale`` gives half the
slope on a map of twice the resolution (see docs/bump.md for the conversion to Mitsuba's
``bumpmap``, whose ``scale`` multiplies dH/du per unit u).

Example::

    import materials, mitsuba as mi
    from scenes.images import bitmap_texture
    from scenes.procedural import height_bumps
    bsdf = mi.load_dict({"type": "bump", "scale": 4.0,
                         "height": bitmap_texture(height_bumps(128), "linear", channels=1),
                         "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.6}}})
"""
from __future__ import annotations

import math

import mitsuba as mi
import drjit as dr

from .fittable import Fittable
from .frames import (PerturbedBSDF, check_keys, nested_bsdf, texture_channels, uv_tangent_frame,
                     vertex_tangent_frame)


class Bump(PerturbedBSDF):
    """Height-map bump mapping by central differences (see the module docstring)."""

    #: What a fitter may change (materials/fittable.py): the height is seen only through its differences,
    #: and ``scale`` is per texel, so it follows the fitted map's resolution.
    FITTABLE = {"height": Fittable(0.0, 1.0, offset_invariant=True, companion="scale"),
                "scale": Fittable(0.0, 10.0)}

    def __init__(self, props):
        check_keys(props, "bump", {"bsdf", "height", "scale"})
        super().__init__(props, nested_bsdf(props, "bump"))
        if "height" not in props.keys():
            raise ValueError("bump: `height` (a 1-channel texture) is required")
        self.height = props.get_texture("height")
        channels = texture_channels(self.height)
        if channels is not None and channels != 1:
            raise ValueError(f"bump: `height` must be a 1-channel texture, got {channels} channels")
        try:
            scale = float(props.get("scale", 1.0))
        except (TypeError, ValueError):
            raise ValueError(f"bump: `scale` must be a float, got {props.get('scale')!r}") from None
        if not math.isfinite(scale):
            raise ValueError(f"bump: `scale` must be a finite float, got {scale}")
        # Opaque: a new value (a fit step) must not recompile the kernels.
        self.scale = dr.opaque(mi.Float, scale)
        self._texel_size()

    def _texel_size(self):
        """One texel in uv units, from the texture's resolution (width, height)."""
        res = self.height.resolution()
        self.texel = (1.0 / max(int(res[0]), 1), 1.0 / max(int(res[1]), 1))

    def traverse(self, callback):
        callback.put("bsdf", self.bsdf, mi.ParamFlags.Differentiable)
        callback.put("height", self.height, mi.ParamFlags.Differentiable)
        callback.put("scale", self.scale, mi.ParamFlags.Differentiable)

    def parameters_changed(self, keys=()):
        # A height map of another resolution changes the texel size of the differences.
        self._texel_size()
        if "scale" in keys:  # a value assigned from Python would be a literal: keep it opaque
            dr.make_opaque(self.scale)

    def _height_at(self, si, du, dv, active):
        """h at si.uv shifted by (du, dv) uv units."""
        shifted = mi.SurfaceInteraction3f(si)
        shifted.uv = si.uv + mi.Point2f(du, dv)
        return self.height.eval_1(shifted, active)

    def perturbed_normal(self, si, active):
        tu, tv = self.texel
        # Central differences, one texel either side (the course's formula, halved by the 2 texels).
        du = 0.5 * self.scale * (self._height_at(si, tu, 0.0, active) - self._height_at(si, -tu, 0.0, active))
        dv = 0.5 * self.scale * (self._height_at(si, 0.0, tv, active) - self._height_at(si, 0.0, -tv, active))
        # Tangent frame: T along +u, B = sign * N x T along +v, N = (0, 0, 1) locally. Meshes with
        # glTF tangents give a frame that is smooth across triangles; their bitangent points to -v.
        t_uv, sign_uv = uv_tangent_frame(si)
        t_vx, sign_vx, has = vertex_tangent_frame(si, active)
        t = dr.select(has, t_vx, t_uv)
        sign_v = dr.select(has, -sign_vx, sign_uv)
        b = sign_v * dr.cross(mi.Vector3f(0, 0, 1), t)
        # cross((1, 0, du), (0, 1, dv)) = (-du, -dv, 1), mapped through (T, B, N).
        n = -du * t - dv * b + mi.Vector3f(0, 0, 1)
        return dr.normalize(n), t

    def to_string(self):
        return (f"Bump[\n  scale = {self.scale},\n  texel = {self.texel},\n"
                f"  height = {self.height},\n  bsdf = {self.bsdf}\n]")


mi.register_bsdf("bump", lambda props: Bump(props))
