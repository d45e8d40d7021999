"""``normal_map``: tangent-space normal mapping (TP8 level 1, the alternative to ``bump``).

=======  ==============  ============================================================  ===============
name     type            meaning and default                                           differentiable?
=======  ==============  ============================================================  ===============
bsdf     BSDF            the material whose normal is replaced (``diffuse``)           its own params
normals  texture (RGB)   linear RGB = 0.5 * m + 0.5, m the unit normal in tangent      yes (texels)
                         space, glTF/OpenGL convention (+Y = up in the image);
                         required (a float ``bitmap``, ``colorspace="linear"``)
flip_y   bool            negate m.y, for DirectX-style maps (+Y = down) (``False``)    no
=======  ==============  ============================================================  ===============

The tangent frame (T, B, N), N the shading normal (``frames.tangent_frame``, shared with ``bump``):

- meshes carrying ``vertex_tangent`` (glTF TANGENT.xyz) use it, B = ``vertex_bitangent_sign``
  (TANGENT.w) * cross(N, T), as glTF 2.0 specifies (MikkTSpace);
- other shapes use the uv frame: T = dp_du, and B the unit vector of N x T that points towards
  *decreasing* v, i.e. up in the image (uv (0, 0) is the image's top-left in Mitsuba and glTF), so
  that a map's +Y means the same on both paths.

The perturbed normal is normalize(m.x T + m.y B + m.z N). Mitsuba's own ``normalmap`` reads m.y
along sh_frame.t = N x T, which is +v (down in the image) on a right-handed uv map: a glTF map
needs its green channel inverted (1 - g) to look the same there.

Example::

    import materials, mitsuba as mi
    from scenes.images import bitmap_texture
    from scenes.procedural import height_bumps, normals_from_height
    normals = normals_from_height(height_bumps(128))     # RGB in [0, 1]
    bsdf = mi.load_dict({"type": "normal_map",
                         "normals": bitmap_texture(normals, "linear", channels=3),
                         "bsdf": {"type": "roughplastic"}})
"""
from __future__ import annotations

import mitsuba as mi
import drjit as dr

from .fittable import Fittable
from .parameters import check_finite_texture
from .frames import PerturbedBSDF, check_keys, nested_bsdf, tangent_frame, texture_channels


class NormalMap(PerturbedBSDF):
    """Tangent-space normal mapping (see the module docstring)."""

    #: The encoded normals (RGB = 0.5 m + 0.5): data, not a colour, that moves only the shading normal
    #: (materials/fittable.py).
    FITTABLE = {"normals": Fittable(0.0, 1.0, relief=True)}

    def __init__(self, props):
        check_keys(props, "normal_map", {"bsdf", "normals", "flip_y"})
        super().__init__(props, nested_bsdf(props, "normal_map"))
        if "normals" not in props.keys():
            raise ValueError("normal_map: `normals` (an RGB texture) is required")
        self.normals = props.get_texture("normals")
        check_finite_texture("normal_map", "normals", self.normals)
        channels = texture_channels(self.normals)
        if channels is not None and channels not in (3, 4):
            raise ValueError(f"normal_map: `normals` must be an RGB texture, got {channels} channel(s)")
        flip_y = props.get("flip_y", False)
        if not isinstance(flip_y, bool):
            raise ValueError(f"normal_map: `flip_y` must be a bool, got {flip_y!r}")
        self.flip_y = flip_y

    def traverse(self, callback):
        callback.put("bsdf", self.bsdf, mi.ParamFlags.Differentiable)
        callback.put("normals", self.normals, mi.ParamFlags.Differentiable)

    def perturbed_normal(self, si, active):
        # Decode the texel: RGB = 0.5 m + 0.5.
        rgb = self.normals.eval_3(si, active)
        m = mi.Vector3f(2 * rgb.x - 1, 2 * rgb.y - 1, 2 * rgb.z - 1)
        if self.flip_y:  # DirectX maps store +Y pointing down the image
            m.y = -m.y
        # Tangent frame (shared with bump): the mesh's tangents where present, else the uv frame;
        # B is glTF's bitangent, up the image, where the map's +Y points.
        n_axis = mi.Vector3f(0, 0, 1)
        t, b = tangent_frame(si, active)
        n = m.x * t + m.y * b + m.z * n_axis
        # A black or invalid texel (m = 0) leaves the normal unperturbed instead of a NaN.
        n = dr.select(dr.squared_norm(n) > 1e-12, n, n_axis)
        return dr.normalize(n), t

    def to_string(self):
        return f"NormalMap[\n  flip_y = {self.flip_y},\n  normals = {self.normals},\n  bsdf = {self.bsdf}\n]"


mi.register_bsdf("normal_map", lambda props: NormalMap(props))
