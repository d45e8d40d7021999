"""``phong``: the course's level-0 Phong family (albedo, roughness map, metalness, AO) as one BSDF.

================  ==================  ==============================================================  ===============
Parameter         Type                Meaning and default                                             Differentiable?
================  ==================  ==============================================================  ===============
``diffuse``       RGB or texture      diffuse albedo k_d, linear RGB in [0, 1] (the course's          yes
                                      "albedo" material). Default 0.5.
``specular``      float/RGB/texture   specular fraction k_s in [0, 1]; a texture is the course's      yes
                                      "roughness map" material (the map multiplied the specular
                                      term). Default 0.2.
``shininess``     float or texture    Phong exponent n >= 0 (1 = broad, 300 = tight). Default 32.     yes
``metalness``     float or texture    metal fraction m in [0, 1] (the course's metalness map).        yes
                                      Default 0.
``metal_color``   RGB or texture      the metal's Fresnel colour F0 in [0, 1], tinting its lobe.      yes
                                      Default zinc (0.664, 0.824, 0.850).
``occlusion``     float or texture    ambient-occlusion map a in [0, 1] multiplying the whole BSDF    yes
                                      (the course's AO map). Default 1.
================  ==================  ==============================================================  ===============

The BRDF, with r = (-wi.x, -wi.y, wi.z) the mirror direction of wi and the energy-normalised
Phong lobe P_n(wo) = (n + 2) / (2 pi) max(0, r.wo)^n (Lafortune & Willems 1994;
``terms.phong_lobe``)::

    dielectric = (1 - k_s) k_d / pi + k_s P_n          (white highlight, as the course's Phong)
    metal      = metal_color P_n                        (a metal has no diffuse part)
    f = a [(1 - m) dielectric + m metal]               (the course's blend R metal + (1 - R) dielectric)

Energy: P_n reflects exactly all it receives at normal incidence (int P_n cos = 1) and less at
any other incidence. The diffuse part is weighted by (1 - k_s), so diffuse + specular <= 1 *by
construction* for any k_d, k_s in [0, 1], and so is the blend with the metal; the BSDF never
reflects more than it receives. (This differs from the course's shader, where k_d + k_s could
exceed 1; a course material with k_d, k_s maps to k_d' = k_d / (1 - k_s) where that is <= 1.)

The course's *ambient* term is not a property of a surface but of the lighting: it has no
place in a BSDF. The presets give it as a constant environment light (``constant`` emitter),
which a path tracer turns into the ambient look, occlusion included.

Sampling: with probability p = S / (S + Dd), S = (1 - m) mean(k_s) + m mean(metal_color),
Dd = (1 - m) mean((1 - k_s) k_d), a direction around r from cos^n (exactly, by inverting its
CDF); otherwise a cosine-weighted one. ``pdf`` is that mixture; ``sample``'s weight is eval/pdf.
Only reflection on the front side is modelled.

Example::

    import materials, mitsuba as mi
    bsdf = mi.load_dict({"type": "phong", "diffuse": {"type": "rgb", "value": [0.7, 0.2, 0.2]},
                         "specular": 0.3, "shininess": 64.0, "metalness": 0.0})
"""
from __future__ import annotations

import mitsuba as mi
import drjit as dr

from . import terms
from .fittable import Fittable
from .parameters import read_texture
from .terms import mean3
from .two_lobe import TwoLobeBSDF

#: The course's zinc F0 (linear RGB).
ZINC = (0.664, 0.824, 0.850)
#: Largest accepted Phong exponent: beyond it the lobe is a mirror at float32 precision.
SHININESS_MAX = 1e5


class PhongBSDF(TwoLobeBSDF):
    """The course's Phong family; see the module docstring."""

    #: What a fitter may change (materials/fittable.py). The exponent, like a roughness, only reshapes
    #: highlights: a weak signal per texel.
    FITTABLE = {"diffuse": Fittable(0.0, 1.0, color=True), "specular": Fittable(0.0, 1.0),
                "shininess": Fittable(1.0, 256.0, signal_weight=0.25), "metalness": Fittable(0.0, 1.0),
                "metal_color": Fittable(0.0, 1.0, color=True), "occlusion": Fittable(0.0, 1.0)}

    def __init__(self, props: mi.Properties):
        mi.BSDF.__init__(self, props)
        name = "phong"
        self.diffuse = read_texture(props, name, "diffuse", 0.5, 0.0, 1.0, channels=3)
        self.specular = read_texture(props, name, "specular", 0.2, 0.0, 1.0, channels=3)
        self.shininess = read_texture(props, name, "shininess", 32.0, 0.0, SHININESS_MAX, channels=1)
        self.metalness = read_texture(props, name, "metalness", 0.0, 0.0, 1.0, channels=1)
        self.metal_color = read_texture(props, name, "metal_color", ZINC, 0.0, 1.0, channels=3)
        self.occlusion = read_texture(props, name, "occlusion", 1.0, 0.0, 1.0, channels=1)
        # Component 0: the Phong lobe; component 1: the Lambertian (diffuse) lobe.
        self.init_lobes(mi.BSDFFlags.FrontSide)

    # -- material: texture lookups, clamped to the ranges the constructor checks --------------
    def material(self, si, active):
        kd = dr.clip(self.diffuse.eval(si, active), 0.0, 1.0)
        ks = dr.clip(self.specular.eval(si, active), 0.0, 1.0)
        n = dr.clip(self.shininess.eval_1(si, active), 0.0, SHININESS_MAX)
        m = dr.clip(self.metalness.eval_1(si, active), 0.0, 1.0)
        mc = dr.clip(self.metal_color.eval(si, active), 0.0, 1.0)
        ao = dr.clip(self.occlusion.eval_1(si, active), 0.0, 1.0)
        return kd, ks, n, m, mc, ao

    # -- the two lobes (materials/two_lobe.py holds the sampling skeleton) --------------------
    def glossy_share(self, wi, material):
        """The Phong lobe's share of the reflectance S / (S + Dd) (see the module docstring)."""
        kd, ks, _, m, mc, _ = (dr.detach(x) for x in material)
        spec = (1.0 - m) * mean3(ks) + m * mean3(mc)
        diff = (1.0 - m) * mean3((1.0 - ks) * kd)
        return dr.select(spec + diff > 0, spec / dr.maximum(spec + diff, 1e-12), 1.0)

    def sample_glossy(self, wi, material, sample2):
        """cos^n around the mirror direction of wi, by inverting its CDF."""
        mirror = mi.Vector3f(-wi.x, -wi.y, wi.z)
        return terms.sample_phong_lobe(mirror, dr.detach(material[2]), sample2)

    def lobe_eval_pdf(self, ctx, wi, wo, material, active):
        kd, ks, n, m, mc, ao = material
        has_spec, has_diff = self.enabled_lobes(ctx)
        cos_i, cos_o = wi.z, wo.z
        active = active & (cos_i > 0) & (cos_o > 0)
        # Angle between wo and the mirror direction r = (-wi.x, -wi.y, wi.z): symmetric in wi, wo.
        cos_alpha = wi.z * wo.z - wi.x * wo.x - wi.y * wo.y
        lobe = terms.phong_lobe(cos_alpha, n)
        value = mi.Color3f(0.0)
        if has_diff:
            value += (1.0 - m) * (1.0 - ks) * kd * terms.INV_PI
        if has_spec:
            value += ((1.0 - m) * ks + m * mc) * lobe
        value *= ao * cos_o
        p_spec = self.glossy_probability(self.glossy_share(wi, material), has_spec, has_diff)
        pdf = p_spec * terms.phong_lobe_pdf(cos_alpha, dr.detach(n)) + (1.0 - p_spec) * cos_o * terms.INV_PI
        return dr.select(active, value, 0.0), dr.select(active, pdf, 0.0)

    # -- the BSDF interface (``sample`` is TwoLobeBSDF's) -------------------------------------
    def eval_pdf(self, ctx, si, wo, active=True):
        return self.lobe_eval_pdf(ctx, si.wi, wo, self.material(si, active), active)

    def eval(self, ctx, si, wo, active=True):
        return self.eval_pdf(ctx, si, wo, active)[0]

    def pdf(self, ctx, si, wo, active=True):
        return self.eval_pdf(ctx, si, wo, active)[1]

    def eval_diffuse_reflectance(self, si, active=True):
        kd, ks, _, m, _, ao = self.material(si, active)
        return (1.0 - m) * (1.0 - ks) * kd * ao

    def traverse(self, callback):
        diff = mi.ParamFlags.Differentiable
        for key in ("diffuse", "specular", "shininess", "metalness", "metal_color", "occlusion"):
            callback.put(key, getattr(self, key), diff)

    def parameters_changed(self, keys):
        pass  # nothing is precomputed from the parameters

    def to_string(self):
        return (f"PhongBSDF[\n  diffuse = {self.diffuse},\n  specular = {self.specular},\n"
                f"  shininess = {self.shininess},\n  metalness = {self.metalness},\n"
                f"  metal_color = {self.metal_color},\n  occlusion = {self.occlusion}\n]")


mi.register_bsdf("phong", lambda props: PhongBSDF(props))
