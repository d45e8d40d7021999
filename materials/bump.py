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
from ``height.resolution()``, bilinear between texel centres). ``n_tangent`` is in the frame
(T, +v, N) and is mapped to world space through ``frames.tangent_frame``, the frame
``normal_map`` uses too: T = dp_du (made orthogonal to the normal, unit length) or, on meshes
that carry ``vertex_tangent``/``vertex_bitangent_sign`` (glTF), the vertex tangent, smooth across
triangles; B = the glTF bitangent, which points to -v, so n = -du T + dv B + N. This is the normal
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
from .parameters import check_finite_texture
from .frames import PerturbedBSDF, check_keys, nested_bsdf, tangent_frame, texture_channels


class Bump(PerturbedBSDF):
    """Height-map bump mapping by central differences (see the module docstring)."""

    #: What a fitter may change (materials/fittable.py): the height is seen only through its differences and
    #: moves only the shading normal, and ``scale`` is per texel, so it follows the fitted map's resolution.
    FITTABLE = {"height": Fittable(0.0, 1.0, offset_invariant=True, companion="scale", relief=True),
                "scale": Fittable(0.0, 10.0)}

    def __init__(self, props):
        check_keys(props, "bump", {"bsdf", "height", "scale"})
        super().__init__(props, nested_bsdf(props, "bump"))
        if "height" not in props.keys():
            raise ValueError("bump: `height` (a 1-channel texture) is required")
        self.height = props.get_texture("height")
        check_finite_texture("bump", "height", self.height)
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
        # Tangent frame (shared with normal_map): T along +u, B up the image (-v), N = (0, 0, 1).
        t, b = tangent_frame(si, active)
        # cross((1, 0, du), (0, 1, dv)) = (-du, -dv, 1) in (T, +v, N); +v is -B.
        n = -du * t + dv * b + mi.Vector3f(0, 0, 1)
        return dr.normalize(n), t

    def to_string(self):
        return (f"Bump[\n  scale = {self.scale},\n  texel = {self.texel},\n"
                f"  height = {self.height},\n  bsdf = {self.bsdf}\n]")


mi.register_bsdf("bump", lambda props: Bump(props))
