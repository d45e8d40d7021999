"""Shading-frame perturbation shared by ``bump`` and ``normal_map`` (not a plugin itself).

Both plugins do the same three things, which live here:

1. build the surface's *tangent frame* (T, B, N) from ``si.dp_du``/``si.dp_dv``, or from the
   mesh attributes ``vertex_tangent``/``vertex_bitangent_sign`` (glTF TANGENT.xyz / .w), with one
   sign convention for both plugins (``tangent_frame``: B is glTF's bitangent, up the image);
2. turn a tangent-space normal into a perturbed shading frame;
3. delegate ``sample``/``eval``/``pdf``/``eval_pdf`` to the nested BSDF inside that frame, with
   the light-leak guards that a perturbed normal needs.

Everything is computed in the *local* coordinates of ``si.sh_frame`` (where Mitsuba hands a BSDF
its ``wi`` and ``wo``): the unperturbed shading normal is (0, 0, 1) there. The perturbed frame is a
rotation of that frame, so a direction's solid-angle density is unchanged by the change of frame
(no Jacobian). Only the nested BSDF's ``si.sh_frame`` is given in world coordinates.

Light leaks. A perturbed normal n' tilts its hemisphere away from the geometric one. Two guards,
both measured against the *geometric* normal ng (the surface the rays actually hit):

- an incident direction wi that lies above the surface but below n' (possible on strong bumps at
  grazing view) would see a black back-face; n' is then mirrored about ng, which puts wi above it
  (Schuessler et al. 2017 discuss this failure; Mitsuba's ``flip_invalid_normals`` mirrors about
  the shading normal instead, the same idea);
- an outgoing direction wo is kept only where n' and ng agree on its side (both above or both
  below), otherwise light would leak through the surface; the BSDF value and pdf are 0 there.
  For reflection-only lobes wo must moreover lie on wi's side (above, or below on the back face
  of a two-sided material): some nested BSDFs (Mitsuba's roughplastic) report a non-zero pdf
  below the horizon, where they never sample.
"""
from __future__ import annotations

import mitsuba as mi
import drjit as dr

_EPS = 1e-12

#: Names of the mesh attributes that carry per-vertex tangents (scenes.gltf attaches them).
TANGENT_ATTRIBUTE = "vertex_tangent"
SIGN_ATTRIBUTE = "vertex_bitangent_sign"


def _local(si, v):
    """World vector -> coordinates of ``si.sh_frame`` (the frame of si.wi and wo)."""
    return si.sh_frame.to_local(v)


def geometric_normal_local(si) -> mi.Vector3f:
    """The geometric normal in local shading coordinates; (0, 0, 1) where the frame is degenerate.

    Test harnesses (``mitsuba.chi2.BSDFAdapter``) pass a zero-filled interaction; the shading
    normal is then the only meaningful reference.
    """
    ng = _local(si, mi.Vector3f(si.n))
    ok = dr.squared_norm(ng) > 0.25
    return dr.select(ok, dr.normalize(ng), mi.Vector3f(0, 0, 1))


def _tangent_in_plane(t_local, fallback=(1.0, 0.0, 0.0)) -> mi.Vector3f:
    """Project a local vector onto the shading tangent plane (z = 0) and normalise it.

    A tangent parallel to the normal or zero (no uv parametrisation) falls back to the
    shading frame's own s axis, which Mitsuba derives from dp_du anyway.
    """
    t = mi.Vector3f(t_local.x, t_local.y, 0.0)
    ok = dr.squared_norm(t) > _EPS
    return dr.select(ok, dr.normalize(t), mi.Vector3f(*fallback))


def uv_tangent_frame(si):
    """(T, sign_v) from the uv parametrisation, in local coordinates.

    T is dp_du projected onto the tangent plane; ``sign_v`` is +1 where dp_dv points along
    N x T (a right-handed uv map) and -1 where the map is mirrored, so that ``sign_v * N x T``
    points towards increasing v. A degenerate dp_dv counts as right-handed (Mitsuba builds
    sh_frame.t = n x s, which is +v for such surfaces).
    """
    t = _tangent_in_plane(_local(si, si.dp_du))
    dv = _local(si, si.dp_dv)
    n_cross_t = dr.cross(mi.Vector3f(0, 0, 1), t)
    sign_v = dr.select(dr.dot(n_cross_t, dv) < 0, -1.0, 1.0)
    return t, mi.Float(sign_v)


def vertex_tangent_frame(si, active):
    """(T, sign, has) from the mesh attributes, in local coordinates.

    ``has`` is the lane mask of shapes that carry ``vertex_tangent``; where it is false T and
    sign are meaningless and the caller uses the uv frame. glTF defines the bitangent as
    TANGENT.w * cross(normal, tangent); a missing or zero sign counts as +1.
    """
    has = mi.Mask(False)
    t = mi.Vector3f(0)
    sign = mi.Float(1.0)
    shape = si.shape
    if shape is None:
        return t, sign, has
    has = mi.Mask(shape.has_attribute(TANGENT_ATTRIBUTE, active)) & active
    tangent = shape.eval_attribute_3(TANGENT_ATTRIBUTE, si, has)
    t = _tangent_in_plane(_local(si, mi.Vector3f(tangent.x, tangent.y, tangent.z)))
    has_sign = mi.Mask(shape.has_attribute(SIGN_ATTRIBUTE, has)) & has
    w = shape.eval_attribute_1(SIGN_ATTRIBUTE, si, has_sign)
    sign = dr.select(has_sign & (w < 0), -1.0, 1.0)
    return t, mi.Float(sign), has


def tangent_frame(si, active):
    """(T, B) of the tangent frame, in local coordinates: the one convention of ``bump`` and ``normal_map``.

    T follows +u: the mesh's ``vertex_tangent`` where the shape carries one, else dp_du. B is
    the glTF 2.0 / MikkTSpace bitangent, B = w * N x T, which points *up the image* (towards
    decreasing v, as uv (0, 0) is the image's top-left in glTF and Mitsuba): w is TANGENT.w
    (``vertex_bitangent_sign``) on meshes with tangents, and on the uv frame the sign that makes
    B point to -v, so that a mirrored uv map (dp_dv along -N x T) mirrors B with it. A normal map's
    +Y is along B; a height rising towards +v tilts the normal along +B (``bump``).
    """
    t_uv, sign_v = uv_tangent_frame(si)
    t_vertex, sign_vertex, has = vertex_tangent_frame(si, active)
    t = dr.select(has, t_vertex, t_uv)
    # uv frame: sign_v * N x T points to +v, so -sign_v points up the image, as glTF's w does.
    w = dr.select(has, sign_vertex, -sign_v)
    return t, w * dr.cross(mi.Vector3f(0, 0, 1), t)


def frame_from_normal(n, t) -> mi.Frame3f:
    """Orthonormal frame with normal ``n`` whose s axis follows the tangent ``t`` (Gram-Schmidt)."""
    s = t - n * dr.dot(n, t)
    # If n lies along t (a normal map pointing into the tangent plane), any s orthogonal to n works.
    ok = dr.squared_norm(s) > 1e-8
    s = dr.select(ok, dr.normalize(s), mi.Frame3f(n).s)
    return mi.Frame3f(s, dr.cross(n, s), n)


def guard_normal(n, ng, wi) -> mi.Vector3f:
    """Keep the perturbed normal ``n`` on the side of ``ng`` and facing ``wi`` (see module notes)."""
    # A normal below the geometric tangent plane is reflected back above it.
    n = dr.select(dr.dot(n, ng) < 0, n - 2 * dr.dot(n, ng) * ng, n)
    # Mirror n about ng when wi is on one side of the surface and on the other side of n;
    # with n . ng > 0 the mirrored normal has wi on its correct side.
    flip = dr.dot(wi, ng) * dr.dot(wi, n) <= 0
    return dr.select(flip, 2 * dr.dot(n, ng) * ng - n, n)


class PerturbedBSDF(mi.BSDF):
    """Base of ``bump`` and ``normal_map``: a nested BSDF evaluated in a perturbed frame.

    Subclasses implement ``perturbed_normal(si, active) -> (n_local, t_local)``: the perturbed
    normal and a tangent to align the frame's s axis with, both in local shading coordinates.
    """

    def __init__(self, props, nested):
        mi.BSDF.__init__(self, props)
        self.bsdf = nested
        # The wrapper has exactly the nested BSDF's lobes.
        self.m_components = [nested.flags(i) for i in range(nested.component_count())]
        self.m_flags = nested.flags()
        # Reflection-only lobes get wo checked against wi's hemisphere (see the module notes).
        self.reflection_only = not (nested.flags() & int(mi.BSDFFlags.Transmission))

    def _valid(self, active, pwo, wo, ng, wi):
        """Leak guard: the perturbed and the geometric normal agree on wo's side.

        Reflection-only lobes also need wo on wi's side of both; on a back-face hit (a two-sided
        nested BSDF) that side is below.
        """
        cos_p, cos_g = mi.Frame3f.cos_theta(pwo), dr.dot(wo, ng)
        if self.reflection_only:
            side = dr.select(dr.dot(wi, ng) < 0, -1.0, 1.0)
            return active & (cos_p * side > 0) & (cos_g * side > 0)
        return active & (cos_p * cos_g > 0)

    # -- frame ------------------------------------------------------------------------------
    def local_frame(self, si, active):
        """(perturbed frame in local coordinates, geometric normal in local coordinates)."""
        n, t = self.perturbed_normal(si, active)
        ng = geometric_normal_local(si)
        n = guard_normal(dr.normalize(n), ng, si.wi)
        return frame_from_normal(n, t), ng

    def _perturbed_si(self, si, frame):
        """A copy of si whose shading frame is the perturbed one (world) and wi is in it."""
        psi = mi.SurfaceInteraction3f(si)
        psi.sh_frame = mi.Frame3f(si.sh_frame.to_world(frame.s), si.sh_frame.to_world(frame.t),
                                  si.sh_frame.to_world(frame.n))
        psi.wi = frame.to_local(si.wi)
        return psi

    # -- BSDF interface ---------------------------------------------------------------------
    def sample(self, ctx, si, sample1, sample2, active=True):
        active = mi.Mask(active)
        frame, ng = self.local_frame(si, active)
        psi = self._perturbed_si(si, frame)
        # Sample the nested lobe in the perturbed frame, then rotate wo back to the shading frame.
        bs, weight = self.bsdf.sample(ctx, psi, sample1, sample2, active)
        wo = frame.to_world(bs.wo)
        # Leak guard: the perturbed and the geometric normal must agree on wo's side.
        ok = self._valid(active, bs.wo, wo, ng, si.wi)
        bs.wo = wo
        bs.pdf = dr.select(ok, bs.pdf, 0.0)
        return bs, dr.select(ok, weight, 0.0)

    def _perturbed_query(self, si, wo, active):
        """(perturbed si, wo in the perturbed frame, mask of directions that pass the leak guard)."""
        active = mi.Mask(active)
        frame, ng = self.local_frame(si, active)
        pwo = frame.to_local(wo)
        return self._perturbed_si(si, frame), pwo, self._valid(active, pwo, wo, ng, si.wi)

    def eval(self, ctx, si, wo, active=True):
        psi, pwo, ok = self._perturbed_query(si, wo, active)
        # The nested eval includes the cosine with the *perturbed* normal, as bump mapping means.
        return dr.select(ok, self.bsdf.eval(ctx, psi, pwo, ok), 0.0)

    def pdf(self, ctx, si, wo, active=True):
        psi, pwo, ok = self._perturbed_query(si, wo, active)
        return dr.select(ok, self.bsdf.pdf(ctx, psi, pwo, ok), 0.0)

    def eval_pdf(self, ctx, si, wo, active=True):
        psi, pwo, ok = self._perturbed_query(si, wo, active)
        value, pdf = self.bsdf.eval_pdf(ctx, psi, pwo, ok)
        return dr.select(ok, value, 0.0), dr.select(ok, pdf, 0.0)

    def eval_diffuse_reflectance(self, si, active=True):
        return self.bsdf.eval_diffuse_reflectance(si, active)


def nested_bsdf(props, plugin: str):
    """The nested BSDF given as ``bsdf`` (default: Mitsuba's ``diffuse``, reflectance 0.5)."""
    children = [k for k in props.keys() if isinstance(props[k], mi.BSDF)]
    extra = [k for k in children if k != "bsdf"]
    if extra:
        raise ValueError(f"{plugin}: the nested BSDF must be given as `bsdf`, got {extra}")
    if "bsdf" in props.keys():
        value = props["bsdf"]
        if not isinstance(value, mi.BSDF):
            raise ValueError(f"{plugin}: `bsdf` must be a BSDF, got {type(value).__name__}")
        return value
    return mi.load_dict({"type": "diffuse"})


def texture_channels(texture) -> int | None:
    """The channel count of a bitmap-like texture (its ``data`` tensor), or None when unknown."""
    try:
        params = mi.traverse(texture)
    except Exception:  # a texture without traversal: nothing to check
        return None
    if "data" in params.keys():
        shape = params["data"].shape
        return int(shape[2]) if len(shape) == 3 else 1
    return None


def check_keys(props, plugin: str, allowed) -> None:
    """Fail at load time on a misspelt parameter (Mitsuba would otherwise only warn, or ignore it)."""
    unknown = [k for k in props.keys() if k not in allowed and not k.startswith("_")]
    if unknown:
        raise ValueError(f"{plugin}: unknown parameter(s) {unknown}; expected some of {sorted(allowed)}")
