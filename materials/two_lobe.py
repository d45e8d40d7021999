"""The sampling skeleton shared by BSDFs of one glossy and one diffuse lobe (not a plugin itself).

``phong`` and ``gltf_pbr`` both reflect light by a glossy lobe (component 0) plus a Lambertian
one (component 1), and sample them the same way: pick the glossy lobe with probability p (its
share of the reflectance, from the material), draw a direction from it or from the cosine-weighted
hemisphere, and weight it by f cos / pdf, the pdf being the mixture p pdf_glossy + (1 - p) cos/pi
that ``eval_pdf`` also returns. This module holds that skeleton once; a subclass gives the parts
that differ (pbrt-v4's split of a material from its lobes):

- ``material(si, active)``: the texture lookups, a tuple the other methods receive;
- ``glossy_share(wi, material)``: p when both lobes are enabled (on detached inputs: the choice
  of a lobe carries no gradient);
- ``sample_glossy(wi, material, sample2)``: a direction from the glossy lobe;
- ``lobe_eval_pdf(ctx, wi, wo, material, active)``: f cos(theta_o) and the mixture density, in the
  local frame where wi is on the front side;
- optionally ``front_wi(si)``: wi mirrored to the front side and the sign used (double-sided).

The directions are detached: the sample's weight is differentiated through f alone, and the pdf
is detached, which keeps the gradient unbiased (Mitsuba's own BSDFs do the same).
"""
from __future__ import annotations

import mitsuba as mi
import drjit as dr

#: Component indices: the glossy lobe first, the diffuse one second (as ``m_components`` lists them).
GLOSSY, DIFFUSE = 0, 1


class TwoLobeBSDF(mi.BSDF):
    """A glossy (component 0) plus a diffuse (component 1) reflection lobe; see the module docstring."""

    def init_lobes(self, sides=mi.BSDFFlags.FrontSide) -> None:
        """Declare the two components, reflecting on ``sides`` (FrontSide, or both for double-sided)."""
        self.m_components = [mi.BSDFFlags.GlossyReflection | sides, mi.BSDFFlags.DiffuseReflection | sides]
        self.m_flags = self.m_components[GLOSSY] | self.m_components[DIFFUSE]

    @staticmethod
    def enabled_lobes(ctx) -> tuple[bool, bool]:
        """(glossy enabled, diffuse enabled) by the context's component selection."""
        return (ctx.is_enabled(mi.BSDFFlags.GlossyReflection, GLOSSY),
                ctx.is_enabled(mi.BSDFFlags.DiffuseReflection, DIFFUSE))

    @staticmethod
    def glossy_probability(share, has_glossy: bool, has_diffuse: bool):
        """The chance of sampling the glossy lobe: ``share``, or 0 / 1 when only one lobe is enabled."""
        if not has_glossy:
            return mi.Float(0.0)
        if not has_diffuse:
            return mi.Float(1.0)
        return share

    def front_wi(self, si):
        """(wi in the local frame, sign): one-sided materials keep wi as it is (sign +1)."""
        return mi.Vector3f(si.wi), mi.Float(1.0)

    # -- the parts a subclass gives ---------------------------------------------------------
    def material(self, si, active):
        raise NotImplementedError

    def glossy_share(self, wi, material):
        raise NotImplementedError

    def sample_glossy(self, wi, material, sample2):
        raise NotImplementedError

    def lobe_eval_pdf(self, ctx, wi, wo, material, active):
        raise NotImplementedError

    # -- the skeleton -----------------------------------------------------------------------
    def sample(self, ctx, si, sample1, sample2, active=True):
        has_glossy, has_diffuse = self.enabled_lobes(ctx)
        bs = dr.zeros(mi.BSDFSample3f)
        if not (has_glossy or has_diffuse):
            return bs, mi.Color3f(0.0)
        wi, sign = self.front_wi(si)
        material = self.material(si, active)
        active = mi.Bool(active) & (wi.z > 0)
        # Choose a lobe; the sampled direction carries no gradient (the weight's pdf is detached).
        p_glossy = self.glossy_probability(self.glossy_share(wi, material), has_glossy, has_diffuse)
        pick_glossy = sample1 < p_glossy
        wo_glossy = self.sample_glossy(wi, material, sample2)
        wo_diffuse = mi.warp.square_to_cosine_hemisphere(sample2)
        wo = dr.detach(dr.select(pick_glossy, wo_glossy, wo_diffuse))
        # The weight uses the mixture density, so either lobe's sample is weighted alike.
        value, pdf = self.lobe_eval_pdf(ctx, wi, wo, material, active)
        pdf = dr.detach(pdf)
        active &= (wo.z > 0) & (pdf > 0)
        bs.wo = mi.Vector3f(wo.x, wo.y, wo.z * sign)
        bs.pdf = dr.select(active, pdf, 0.0)
        bs.eta = 1.0
        bs.sampled_type = dr.select(pick_glossy, mi.UInt32(+mi.BSDFFlags.GlossyReflection),
                                    mi.UInt32(+mi.BSDFFlags.DiffuseReflection))
        bs.sampled_component = dr.select(pick_glossy, mi.UInt32(GLOSSY), mi.UInt32(DIFFUSE))
        return bs, dr.select(active, value / dr.maximum(pdf, 1e-20), 0.0)
