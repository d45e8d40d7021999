"""``gltf_pbr``: the glTF 2.0 metallic-roughness BRDF (specification appendix B), importance-sampled.

=====================  ==================  =============================================================  =================
Parameter              Type                Meaning and default                                            Differentiable?
=====================  ==================  =============================================================  =================
``base_color``         RGB or texture      glTF baseColor (factor x texture), *linear* RGB in [0, 1].     yes
                                           Default (1, 1, 1). Decode sRGB images first, e.g.
                                           ``scenes.images.bitmap_texture(path, "srgb", channels=3)``.
``metallic``           float or texture    glTF metallicFactor (x texture B when ``metallic_roughness``   yes
                                           is given), linear, [0, 1]. Default 1 (glTF's default).
``roughness``          float or texture    glTF roughnessFactor (x texture G), perceptual roughness,      yes
                                           [0, 1]; alpha = roughness^2. Default 1 (glTF's default).
``metallic_roughness`` texture (RGB)       optional glTF metallicRoughnessTexture, linear: roughness in   yes
                                           G, metallic in B (R unused), multiplied by the two factors.
``occlusion``          float or texture    glTF occlusionTexture (R), linear, [0, 1]. Default 1.          only if used
``occlusion_strength`` float               glTF occlusionTexture.strength: 1 + s (occlusion - 1).         only if used
                                           Default 1.
``occlusion_mode``     string              ``"off"`` (default) or ``"all"``: see *Occlusion* below.       no
``double_sided``       bool                glTF doubleSided: shade the back face like the front (the      no
                                           BSDF mirrors wi and wo to the front). Default False.
``layering``           string              How the dielectric's diffuse base sits under its specular      no
                                           layer: ``"spec"`` (default, appendix B's fresnel_mix) or
                                           ``"energy_conserving"`` (Kelemen coupling, see below).
=====================  ==================  =============================================================  =================

The BRDF, exactly as the current specification's appendix B writes it (alpha = roughness^2,
h = normalize(wi + wo), all dot products with the shading normal)::

    D   = alpha^2 / (pi ((n.h)^2 (alpha^2 - 1) + 1)^2)                                   (GGX)
    V   = 1 / (2 (|n.l| sqrt(alpha^2 + (1 - alpha^2)(n.v)^2) + |n.v| sqrt(alpha^2 + (1 - alpha^2)(n.l)^2)))
    F(F0) = F0 + (1 - F0)(1 - |v.h|)^5                                                  (Schlick)
    dielectric = fresnel_mix:       (1 - F(0.04)) base / pi + F(0.04) D V
    metal      = conductor_fresnel: F(base) D V
    f = (1 - metallic) dielectric + metallic metal

Mitsuba's ``eval`` returns f |n.l|. Only reflection is modelled; light arriving from below the
(shading) horizon, or leaving below it, gives 0.

Roughness near 0: alpha is clamped to ``terms.ALPHA_MIN`` = 1e-3 (roughness ~0.032), D is
evaluated as alpha^2 / (pi ((n.h)^2 alpha^2 + sin^2 theta_h)^2) so that float32 keeps its
precision near the peak, and the sampler draws visible normals, whose weights F G2 / G1 stay
<= 1: no NaN, no energy blow-up, and the lobe tends to a mirror. Single-scattering GGX loses
energy at high roughness (no multiple-scattering term in appendix B); docs/pbr.md gives the
measured white-furnace albedo.

Layering ``"energy_conserving"``: appendix B's fresnel_mix weighs the diffuse by 1 - F(v.h)
per direction, which is not what the specular layer leaves over: a white dielectric reflects up
to 1.59 times what it receives at grazing incidence (docs/pbr.md). This option keeps the
specular term and the metal unchanged and replaces the dielectric's diffuse by the coupled
matte term of Kelemen & Szirmay-Kalos (2001; Kulla & Conty 2017 use the same normalisation)::

    diffuse = base / pi (1 - E_s(n.v)) (1 - E_s(n.l)) / (1 - E_s_avg)

E_s(mu, alpha) is the directional albedo of the dielectric specular lobe F(0.04) D V (tabulated
once per process by ``terms.specular_albedo_table``: 64 x 64 nodes, about 0.23 s of numpy at
the first such BSDF, looked up bilinearly) and E_s_avg = 2 int E_s(mu) mu dmu. The diffuse then
reflects exactly base (1 - E_s(n.v)) (the average is that of the table's interpolant), so
specular + diffuse <= 1 at every angle (= 1 for a white base, up to the table's error of
1e-3), and the term is symmetric in v and l (reciprocal). It stays an approximation of the
layer's physics (the diffuse lobe is not Lambertian any more; internal reflections are
ignored), and it is not the glTF specification: use it where energy conservation matters
more than matching other glTF viewers. The metal's single-scattering loss at high roughness is
not compensated (a multiple-scattering term is out of scope).

Sampling: with probability p_spec, a visible normal of GGX (Heitz 2018) reflected about wi;
otherwise a cosine-weighted direction. p_spec = S / (S + Dd) with S = (1 - m) F(0.04, n.v) +
m mean(F(base, n.v)) (the expected specular reflectance) and Dd = (1 - m)(1 - F(0.04, n.v))
mean(base); with ``"energy_conserving"``, F(0.04, n.v) is replaced by E_s(n.v) in both (the
dielectric lobes' actual albedos). ``pdf`` is the mixture density; ``sample``'s weight is
eval / pdf. Gradients flow through ``eval`` (and ``sample``'s weight) only: sampled directions
and densities are detached (an MIS weight needs no derivative for an unbiased gradient), which
keeps the adjoint pass cheap.

Occlusion: the specification applies ambient occlusion to *indirect* (ambient/image-based)
lighting only. Inside a BSDF a path tracer cannot tell direct from indirect light, and it
computes occlusion itself by tracing rays, so by default (``occlusion_mode="off"``) the map is
kept (and reported) but does not change the BSDF. ``occlusion_mode="all"`` multiplies the whole
BSDF by 1 + strength (occlusion - 1) (a baked-AO look, double-counting the occlusion the path
tracer already finds); only then are ``occlusion`` and ``occlusion_strength`` differentiable.

Emission is not part of this BSDF: give the shape an ``area`` emitter whose ``radiance`` is the
(textured) emissive colour times KHR_materials_emissive_strength. KHR_texture_transform is the
textures' ``to_uv``. Normal maps: wrap this BSDF in ``normal_map``.

Example::

    import materials, mitsuba as mi
    bsdf = mi.load_dict({"type": "gltf_pbr",
                         "base_color": {"type": "rgb", "value": [0.8, 0.3, 0.1]},
                         "metallic": 0.0, "roughness": 0.4})

Traversed parameters: ``base_color.value``/``base_color.data`` etc. (the textures' own keys,
e.g. ``roughness.data`` for a bitmap), ``occlusion_strength``.
"""
from __future__ import annotations

import mitsuba as mi
import drjit as dr

from . import terms
from .fittable import Fittable
from .parameters import check_range, read_texture
from .terms import mean3
from .two_lobe import TwoLobeBSDF

_OCCLUSION_MODES = ("off", "all")
_LAYERINGS = ("spec", "energy_conserving")


# ----------------------------------------------------------------------------- the BSDF

class GltfPbrBSDF(TwoLobeBSDF):
    """glTF 2.0 metallic-roughness BRDF; see the module docstring."""

    #: What a fitter may change (materials/fittable.py). Roughness only reshapes reflections, a
    #: second-order effect: measured on WaterBottle, its error rose from 0.095 (32²) to 0.16 (64²)
    #: where metallic's fell, so a texel of it needs 4x the pixel observations.
    FITTABLE = {"base_color": Fittable(0.0, 1.0, color=True), "metallic": Fittable(0.0, 1.0),
                "roughness": Fittable(0.0, 1.0, signal_weight=0.25), "occlusion": Fittable(0.0, 1.0),
                "metallic_roughness": Fittable(0.0, 1.0)}

    def __init__(self, props: mi.Properties):
        mi.BSDF.__init__(self, props)
        name = "gltf_pbr"
        self.base_color = read_texture(props, name, "base_color", 1.0, 0.0, 1.0, channels=3)
        self.metallic = read_texture(props, name, "metallic", 1.0, 0.0, 1.0, channels=1)
        self.roughness = read_texture(props, name, "roughness", 1.0, 0.0, 1.0, channels=1)
        self.metallic_roughness = (read_texture(props, name, "metallic_roughness", 1.0, 0.0, 1.0, channels=3)
                                   if "metallic_roughness" in props else None)
        self.occlusion = read_texture(props, name, "occlusion", 1.0, 0.0, 1.0, channels=1)
        strength = props.get("occlusion_strength", 1.0)
        check_range(name, "occlusion_strength", strength, 0.0, 1.0)
        self.occlusion_strength = mi.Float(strength)
        self.occlusion_mode = props.get("occlusion_mode", "off")
        if self.occlusion_mode not in _OCCLUSION_MODES:
            raise ValueError(f"{name}: `occlusion_mode` must be one of {_OCCLUSION_MODES}, got {self.occlusion_mode!r}")
        self.double_sided = bool(props.get("double_sided", False))
        self.layering = props.get("layering", "spec")
        if self.layering not in _LAYERINGS:
            raise ValueError(f"{name}: `layering` must be one of {_LAYERINGS}, got {self.layering!r}")
        # E_s(mu, alpha) of the dielectric specular lobe, tabulated once per process.
        self._albedo = terms.dielectric_specular_albedo() if self.layering == "energy_conserving" else None
        sides = mi.BSDFFlags.FrontSide | (mi.BSDFFlags.BackSide if self.double_sided else 0)
        # Component 0: the GGX specular lobe; component 1: the Lambertian (diffuse) lobe.
        self.init_lobes(sides)

    # -- material: texture lookups and remapping (kept apart from the lobe maths) -------------
    def material(self, si, active):
        base = dr.clip(self.base_color.eval(si, active), 0.0, 1.0)
        metallic = self.metallic.eval_1(si, active)
        rough = self.roughness.eval_1(si, active)
        if self.metallic_roughness is not None:
            # glTF: roughness = factor x texture G, metallic = factor x texture B.
            mr = self.metallic_roughness.eval(si, active)
            rough = rough * mr.y
            metallic = metallic * mr.z
        metallic = dr.clip(metallic, 0.0, 1.0)
        rough = dr.clip(rough, 0.0, 1.0)
        # alpha = roughness^2 (appendix B), floored so that roughness -> 0 stays finite.
        alpha = dr.maximum(rough * rough, terms.ALPHA_MIN)
        if self.occlusion_mode == "all":
            ao = 1.0 + self.occlusion_strength * (self.occlusion.eval_1(si, active) - 1.0)
        else:
            ao = None
        return base, metallic, alpha, ao

    def front_wi(self, si):
        """Local wi mirrored to the front side for a double-sided material, and the sign used."""
        wi = mi.Vector3f(si.wi)
        if not self.double_sided:
            return wi, mi.Float(1.0)
        sign = dr.select(wi.z < 0, -1.0, 1.0)
        return mi.Vector3f(wi.x, wi.y, wi.z * sign), sign

    def _to_front(self, si, wo):
        """Local wi and wo mirrored to the front side (``front_wi``'s sign applied to both)."""
        wi, sign = self.front_wi(si)
        return wi, mi.Vector3f(wo.x, wo.y, wo.z * sign)

    def _albedo_in(self, cos_i, alpha):
        """E_s(n.v) of the dielectric specular lobe (energy-conserving layering), else None."""
        return None if self._albedo is None else self._albedo(cos_i, alpha)

    @staticmethod
    def _glossy_share(cos_i, base, metallic, e_spec=None):
        """The GGX lobe's expected reflectance over the total (see the module docstring).

        ``e_spec``: the dielectric specular albedo E_s(n.v) (energy-conserving layering), which
        then stands for F(0.04, n.v) in both lobes' weights.
        """
        f_dielectric = terms.schlick_f(terms.DIELECTRIC_F0, cos_i) if e_spec is None else e_spec
        spec = (1.0 - metallic) * f_dielectric + metallic * mean3(terms.schlick_f(base, cos_i))
        diff = (1.0 - metallic) * (1.0 - f_dielectric) * mean3(base)
        return dr.select(spec + diff > 0, spec / dr.maximum(spec + diff, 1e-12), 1.0)

    # -- the two lobes (materials/two_lobe.py holds the sampling skeleton) --------------------
    def glossy_share(self, wi, material):
        base, metallic, alpha, _ = material
        return self._glossy_share(wi.z, dr.detach(base), dr.detach(metallic),
                                  self._albedo_in(wi.z, dr.detach(alpha)))

    def sample_glossy(self, wi, material, sample2):
        """Reflect wi about a visible GGX normal (Heitz 2018)."""
        wm = terms.sample_ggx_vndf(wi, dr.detach(material[2]), sample2)
        return terms.reflect(wi, wm)

    def lobe_eval_pdf(self, ctx, wi, wo, material, active):
        base, metallic, alpha, ao = material
        return self._eval_pdf(ctx, wi, wo, base, metallic, alpha, ao, active)

    def _eval_pdf(self, ctx, wi, wo, base, metallic, alpha, ao, active, want_pdf=True):
        """f cos(theta_o) and the sampling density at (wi, wo), both in the local front frame.

        ``want_pdf=False`` skips the density (``eval`` alone: less to trace and differentiate).
        """
        has_spec, has_diff = self.enabled_lobes(ctx)
        cos_i, cos_o = wi.z, wo.z
        active = active & (cos_i > 0) & (cos_o > 0)
        # Half vector and the angles appendix B uses.
        h = dr.normalize(wi + wo)
        v_dot_h = dr.dot(wi, h)
        d = terms.ggx_d(h.z, alpha, h.x * h.x + h.y * h.y)
        v = terms.smith_v_height_correlated(cos_i, cos_o, alpha)
        f_dielectric = terms.schlick_f(terms.DIELECTRIC_F0, v_dot_h)
        f_metal = terms.schlick_f(base, v_dot_h)
        # fresnel_mix (dielectric) and conductor_fresnel (metal), blended by metallic.
        value = mi.Color3f(0.0)
        e_i = self._albedo_in(cos_i, alpha)
        if has_diff and e_i is None:
            value += (1.0 - metallic) * (1.0 - f_dielectric) * base * terms.INV_PI
        elif has_diff:
            # Kelemen coupling: (1 - E_s(v))(1 - E_s(l)) / (1 - E_s_avg) in place of 1 - F(v.h).
            e_o = self._albedo(cos_o, alpha)
            coupling = (1.0 - e_i) * (1.0 - e_o) / (1.0 - self._albedo.average(alpha))
            value += (1.0 - metallic) * coupling * base * terms.INV_PI
        if has_spec:
            value += ((1.0 - metallic) * f_dielectric + metallic * f_metal) * (d * v)
        value *= cos_o
        if ao is not None:
            value *= ao
        value = dr.select(active, value, 0.0)
        if not want_pdf:
            return value, None
        # Mixture density: visible-normal GGX reflected (Jacobian 1 / (4 wi.h)) and cosine. It
        # carries no gradient: sampling is detached, and an MIS weight's derivative is not needed
        # for an unbiased gradient (the weights sum to one whatever the parameters).
        alpha_d = dr.detach(alpha)
        p_spec = self.glossy_probability(self._glossy_share(cos_i, dr.detach(base), dr.detach(metallic),
                                                            None if e_i is None else dr.detach(e_i)),
                                         has_spec, has_diff)
        d_d = terms.ggx_d(h.z, alpha_d, h.x * h.x + h.y * h.y)
        pdf_spec = terms.smith_g1(cos_i, alpha_d) * d_d / (4.0 * dr.maximum(cos_i, 1e-12))
        pdf_spec = dr.select(v_dot_h > 0, pdf_spec, 0.0)
        pdf = p_spec * pdf_spec + (1.0 - p_spec) * cos_o * terms.INV_PI
        return value, dr.select(active, pdf, 0.0)

    # -- the BSDF interface (``sample`` is TwoLobeBSDF's) -------------------------------------
    def eval_pdf(self, ctx, si, wo, active=True):
        wi, wo = self._to_front(si, wo)
        base, metallic, alpha, ao = self.material(si, active)
        return self._eval_pdf(ctx, wi, wo, base, metallic, alpha, ao, active)

    def eval(self, ctx, si, wo, active=True):
        wi, wo = self._to_front(si, wo)
        base, metallic, alpha, ao = self.material(si, active)
        return self._eval_pdf(ctx, wi, wo, base, metallic, alpha, ao, active, want_pdf=False)[0]

    def pdf(self, ctx, si, wo, active=True):
        return self.eval_pdf(ctx, si, wo, active)[1]

    def eval_diffuse_reflectance(self, si, active=True):
        base, metallic, _, _ = self.material(si, active)
        return base * (1.0 - metallic)

    def traverse(self, callback):
        diff = mi.ParamFlags.Differentiable
        callback.put("base_color", self.base_color, diff)
        callback.put("metallic", self.metallic, diff)
        callback.put("roughness", self.roughness, diff)
        if self.metallic_roughness is not None:
            callback.put("metallic_roughness", self.metallic_roughness, diff)
        # Occlusion only changes the BSDF in mode "all"; otherwise a fitter must leave it alone.
        occ = diff if self.occlusion_mode == "all" else mi.ParamFlags.NonDifferentiable
        callback.put("occlusion", self.occlusion, occ)
        callback.put("occlusion_strength", self.occlusion_strength, occ)

    def parameters_changed(self, keys):
        pass  # nothing is precomputed from the parameters

    def to_string(self):
        return (f"GltfPbrBSDF[\n  base_color = {self.base_color},\n  metallic = {self.metallic},\n"
                f"  roughness = {self.roughness},\n  metallic_roughness = {self.metallic_roughness},\n"
                f"  occlusion_mode = {self.occlusion_mode!r}, double_sided = {self.double_sided},\n"
                f"  layering = {self.layering!r}\n]")


mi.register_bsdf("gltf_pbr", lambda props: GltfPbrBSDF(props))
