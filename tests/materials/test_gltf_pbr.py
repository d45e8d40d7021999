"""gltf_pbr: appendix B to the letter, its sampling, energy, reciprocity and gradients."""
import numpy as np
import pytest

import materials  # noqa: F401  (first)
import mitsuba as mi
import drjit as dr

from bsdf_checks import (chi2_check, direction, eval_pdf_consistency, finite_difference_check, furnace,
                         hemisphere_directions, make_si, reciprocity, solid_angle_check, front_sensor)
from materials import terms
from scenes.images import bitmap_texture

METALLIC = (0.0, 0.5, 1.0)
INCIDENCE = (0.0, 45.0, 85.0)
TINT = [0.8, 0.5, 0.2]


def pbr(roughness=0.5, metallic=0.0, base=TINT, **extra):
    return {"type": "gltf_pbr", "roughness": roughness, "metallic": metallic,
            "base_color": {"type": "rgb", "value": list(base)}, **extra}


# ----------------------------------------------------------------------------- independent reference

def appendix_b(base, metallic, roughness, v, l):
    """glTF 2.0 appendix B, transcribed from the specification in numpy (float64), f without cos.

    base (n, 3), metallic (n,), roughness (n,), v = wi and l = wo (n, 3) in the local frame.
    """
    n = np.array([0.0, 0.0, 1.0])
    alpha = roughness ** 2
    h = v + l
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    n_dot_h, n_dot_v, n_dot_l, v_dot_h = h @ n, v @ n, l @ n, np.sum(v * h, axis=1)
    a2 = alpha ** 2
    d = a2 / (np.pi * (n_dot_h ** 2 * (a2 - 1) + 1) ** 2)
    vis = 1 / (2 * (np.abs(n_dot_l) * np.sqrt(a2 + (1 - a2) * n_dot_v ** 2)
                    + np.abs(n_dot_v) * np.sqrt(a2 + (1 - a2) * n_dot_l ** 2)))
    specular_brdf = (d * vis)[:, None]
    diffuse_brdf = base / np.pi
    # conductor_fresnel(f0 = baseColor, bsdf = specular_brdf)
    metal = specular_brdf * (base + (1 - base) * (1 - np.abs(v_dot_h))[:, None] ** 5)
    # fresnel_mix(ior = 1.5, base = diffuse_brdf, layer = specular_brdf), f0 = ((1 - ior) / (1 + ior))^2
    f0 = ((1 - 1.5) / (1 + 1.5)) ** 2
    fr = (f0 + (1 - f0) * (1 - np.abs(v_dot_h)) ** 5)[:, None]
    dielectric = (1 - fr) * diffuse_brdf + fr * specular_brdf
    return (1 - metallic)[:, None] * dielectric + metallic[:, None] * metal


def test_eval_matches_a_numpy_transcription_of_appendix_b_at_random_directions_and_parameters(rng):
    # One texel per random parameter set (nearest filtering), one direction pair per texel.
    n = 4096
    base = rng.uniform(0, 1, (n, 3))
    metallic = rng.uniform(0, 1, n)
    roughness = rng.uniform(0.05, 1, n)
    wi = hemisphere_directions(n, 11, min_cos=0.02)
    wo = hemisphere_directions(n, 12, min_cos=0.02)
    tex = dict(filter_type="nearest", wrap_mode="clamp")
    bsdf = mi.load_dict({"type": "gltf_pbr",
                         "base_color": bitmap_texture(base[None].astype(np.float32), "linear", 3, **tex),
                         "metallic": bitmap_texture(metallic[None, :, None].astype(np.float32), "linear", 1, **tex),
                         "roughness": bitmap_texture(roughness[None, :, None].astype(np.float32), "linear", 1,
                                                     **tex)})
    uv = np.stack([(np.arange(n) + 0.5) / n, np.full(n, 0.5)], axis=1)
    si = make_si(wi, uv)
    value = np.array(bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(*(mi.Float(wo[:, k].astype(np.float32))
                                                                   for k in range(3))))).T
    # The texels are float32: give the reference the same parameter values.
    ref = appendix_b(base.astype(np.float32).astype(np.float64), metallic.astype(np.float32).astype(np.float64),
                     roughness.astype(np.float32).astype(np.float64), wi, wo) * wo[:, 2:3]
    err = np.abs(value - ref) / np.abs(ref)
    worst = np.unravel_index(np.argmax(err), err.shape)[0]
    assert err.max() < 1e-4, (f"eval vs appendix B: rel. error {err.max():.3g} at base {base[worst]}, "
                              f"metallic {metallic[worst]:.4f}, roughness {roughness[worst]:.4f}, "
                              f"wi {wi[worst]}, wo {wo[worst]}: {value[worst]} vs {ref[worst]}")


# ----------------------------------------------------------------------------- sampling

@pytest.mark.parametrize("theta", INCIDENCE)
@pytest.mark.parametrize("metallic", METALLIC)
@pytest.mark.parametrize("roughness", [0.3, 0.6, 1.0])
def test_chi2_sample_matches_pdf(tmp_path, roughness, metallic, theta):
    chi2_check(pbr(roughness, metallic), direction(theta, 10.0), tmp_path,
               name=f"chi2_r{roughness}_m{metallic}_t{theta}")


@pytest.mark.parametrize("theta", INCIDENCE)
@pytest.mark.parametrize("metallic", METALLIC)
@pytest.mark.parametrize("roughness", [0.05, 0.1, 0.2])
def test_sharp_lobes_sample_their_pdf(roughness, metallic, theta):
    # Lobes narrower than a chi-square cell: E[1/pdf] over cones around the mirror direction.
    solid_angle_check(pbr(roughness, metallic), direction(theta, 10.0))


@pytest.mark.parametrize("theta", INCIDENCE)
@pytest.mark.parametrize("metallic", METALLIC)
@pytest.mark.parametrize("roughness", [0.0, 0.05, 0.3, 1.0])
def test_eval_pdf_and_sample_are_consistent(roughness, metallic, theta):
    eval_pdf_consistency(pbr(roughness, metallic), direction(theta, 10.0))


# ----------------------------------------------------------------------------- energy

@pytest.mark.parametrize("roughness", [0.0, 0.05, 0.3, 0.6, 1.0])
def test_white_metal_furnace_never_exceeds_one(roughness):
    for theta in INCIDENCE:
        albedo = furnace(pbr(roughness, 1.0, base=[1, 1, 1]), direction(theta), n=100_000)
        assert np.all(albedo <= 1.0 + 2e-3), f"albedo {albedo} > 1 at roughness {roughness}, theta {theta}"
        if roughness <= 0.3 and theta <= 45:
            # Low roughness must not lose energy wildly (single scattering loses little there).
            assert np.all(albedo >= 0.95), f"albedo {albedo} at roughness {roughness}, theta {theta}"


def test_roughness_one_white_metal_albedo_is_one_minus_ln2_at_normal_incidence():
    # At alpha = 1, D = 1/pi and V = 1 / (2 (n.l + n.v)): rho(n) = int_0^1 mu / (1 + mu) dmu = 1 - ln 2.
    albedo = furnace(pbr(1.0, 1.0, base=[1, 1, 1]), direction(0.0), n=400_000, method="uniform")
    assert albedo[0] == pytest.approx(1 - np.log(2), abs=3e-3), f"albedo {albedo[0]}"


@pytest.mark.parametrize("roughness", [0.05, 0.3, 1.0])
def test_white_dielectric_furnace_at_most_one_up_to_45_degrees(roughness):
    # Appendix B's fresnel_mix weighs the diffuse by 1 - F(v.h), not by the specular layer's
    # albedo, so at grazing incidence a white dielectric reflects more than 1 (docs/pbr.md).
    for theta in (0.0, 30.0, 45.0):
        albedo = furnace(pbr(roughness, 0.0, base=[1, 1, 1]), direction(theta), n=100_000)
        assert np.all(albedo <= 1.0 + 3e-3), f"albedo {albedo} at roughness {roughness}, theta {theta}"


def test_sampled_and_uniform_furnace_estimates_agree():
    d = pbr(0.5, 0.5)
    a = furnace(d, direction(60.0), n=200_000)
    b = furnace(d, direction(60.0), n=400_000, method="uniform")
    np.testing.assert_allclose(a, b, rtol=0.02, err_msg="importance-sampled vs uniform albedo")


# ----------------------------------------------------------------------------- symmetry, sides, limits

@pytest.mark.parametrize("roughness,metallic", [(0.1, 0.0), (0.5, 0.5), (1.0, 1.0)])
def test_reciprocity(roughness, metallic):
    reciprocity(pbr(roughness, metallic))


def test_one_sided_by_default_and_double_sided_mirrors_the_back_face():
    wi, wo = direction(30.0, 20.0), direction(50.0, 200.0)
    flip = np.array([1.0, 1.0, -1.0])
    ctx = mi.BSDFContext()
    wo_v = mi.Vector3f(*map(float, wo))
    wo_back = mi.Vector3f(*map(float, wo * flip))
    single, double = mi.load_dict(pbr(0.4, 0.3)), mi.load_dict(pbr(0.4, 0.3, double_sided=True))
    front = np.array(single.eval(ctx, make_si(wi), wo_v))
    assert np.all(front > 0)
    assert np.all(np.array(single.eval(ctx, make_si(wi * flip), wo_back)) == 0), "back face must be black"
    np.testing.assert_allclose(np.array(double.eval(ctx, make_si(wi * flip), wo_back)), front, rtol=1e-6)
    bs, w = double.sample(ctx, make_si(wi * flip), mi.Float(0.3), mi.Point2f(0.4, 0.6))
    assert bs.wo.z[0] < 0 and np.all(np.array(w) > 0), "a back-face sample must leave on the back side"


def test_roughness_zero_gives_finite_values_and_keeps_energy():
    d = pbr(0.0, 1.0, base=[1, 1, 1])
    eval_pdf_consistency(d, direction(30.0))
    albedo = furnace(d, direction(30.0), n=50_000)
    assert np.all(np.isfinite(albedo)) and np.all(albedo > 0.97) and np.all(albedo <= 1.0 + 1e-3), albedo


def test_packed_metallic_roughness_texture_equals_separate_maps(rng):
    rough = rng.uniform(0, 1, (8, 8, 1)).astype(np.float32)
    metal = rng.uniform(0, 1, (8, 8, 1)).astype(np.float32)
    packed = np.concatenate([np.zeros_like(rough), rough, metal], axis=2)  # glTF: G = roughness, B = metallic
    base = {"type": "rgb", "value": TINT}
    a = mi.load_dict({"type": "gltf_pbr", "base_color": base, "metallic_roughness": bitmap_texture(packed, "linear"),
                      "metallic": 1.0, "roughness": 1.0})
    b = mi.load_dict({"type": "gltf_pbr", "base_color": base, "metallic": bitmap_texture(metal, "linear", 1),
                      "roughness": bitmap_texture(rough, "linear", 1)})
    wi, wo = hemisphere_directions(512, 1), hemisphere_directions(512, 2)
    si = make_si(wi, rng.random((512, 2)))
    wo_v = mi.Vector3f(*(mi.Float(wo[:, k].astype(np.float32)) for k in range(3)))
    np.testing.assert_allclose(np.array(a.eval(mi.BSDFContext(), si, wo_v)),
                               np.array(b.eval(mi.BSDFContext(), si, wo_v)), rtol=1e-5, atol=1e-7)


def test_occlusion_is_off_by_default_and_multiplies_in_mode_all():
    wi, wo = direction(20.0), direction(40.0, 180.0)
    ctx, wo_v = mi.BSDFContext(), mi.Vector3f(*map(float, wo))
    plain = np.array(mi.load_dict(pbr()).eval(ctx, make_si(wi), wo_v))
    off = np.array(mi.load_dict(pbr(occlusion=0.25)).eval(ctx, make_si(wi), wo_v))
    on = np.array(mi.load_dict(pbr(occlusion=0.25, occlusion_mode="all", occlusion_strength=0.5))
                  .eval(ctx, make_si(wi), wo_v))
    np.testing.assert_allclose(off, plain, rtol=1e-6)
    np.testing.assert_allclose(on, plain * (1 + 0.5 * (0.25 - 1)), rtol=1e-5)


@pytest.mark.parametrize("bad,message", [
    ({"roughness": 1.7}, "`roughness` must lie in [0, 1], got 1.7"),
    ({"metallic": -0.1}, "`metallic` must lie in [0, 1], got -0.1"),
    ({"occlusion_mode": "indirect"}, "`occlusion_mode` must be one of"),
    ({"layering": "kelemen"}, "`layering` must be one of ('spec', 'energy_conserving'), got 'kelemen'"),
    ({"roughness": {"type": "bitmap", "data": mi.TensorXf(np.full((2, 2, 3), 0.5, np.float32)), "raw": True}},
     "`roughness` needs a 1-channel texture"),
    ({"metallic": {"type": "bitmap", "data": mi.TensorXf(np.full((2, 2, 1), 2.0, np.float32)), "raw": True}},
     "`metallic` texture values must lie in [0, 1], got 2"),
])
def test_bad_parameters_fail_at_load_time_with_a_precise_message(bad, message):
    d = {"type": "gltf_pbr", **bad}
    with pytest.raises(Exception) as info:
        mi.load_dict(d)
    assert message in str(info.value), str(info.value)


# ----------------------------------------------------------------------------- gradients

def _textured(rng):
    tex = lambda a, c: bitmap_texture(a.astype(np.float32), "linear", c)  # noqa: E731
    return {"type": "gltf_pbr", "base_color": tex(rng.uniform(0.2, 0.9, (4, 4, 3)), 3),
            "metallic": tex(rng.uniform(0.2, 0.8, (4, 4, 1)), 1),
            "roughness": tex(rng.uniform(0.3, 0.9, (4, 4, 1)), 1)}


@pytest.mark.parametrize("key", ["base_color.value", "metallic.value", "roughness.value"])
def test_gradient_of_constant_parameters_matches_finite_differences(key):
    finite_difference_check(pbr(0.45, 0.4), key)


@pytest.mark.parametrize("key", ["base_color.data", "metallic.data", "roughness.data"])
def test_gradient_of_texture_maps_matches_finite_differences(key, rng):
    finite_difference_check(_textured(rng), key)


def test_gradient_of_packed_map_and_occlusion_match_finite_differences(rng):
    packed = rng.uniform(0.3, 0.9, (4, 4, 3)).astype(np.float32)
    d = pbr(1.0, 1.0, metallic_roughness=bitmap_texture(packed, "linear"))
    finite_difference_check(d, "metallic_roughness.data")
    occ = bitmap_texture(rng.uniform(0.2, 0.9, (4, 4, 1)).astype(np.float32), "linear", 1)
    finite_difference_check(pbr(occlusion=occ, occlusion_mode="all"), "occlusion.data")
    finite_difference_check(pbr(occlusion=0.5, occlusion_mode="all"), "occlusion_strength")


def test_traverse_declares_the_fittable_parameters():
    params = mi.traverse(mi.load_dict(pbr()))
    for key in ("base_color.value", "metallic.value", "roughness.value"):
        assert not params.properties[key][3] & int(mi.ParamFlags.NonDifferentiable), key
    # Occlusion does nothing in the default mode, so a fitter must not see it as fittable.
    assert params.properties["occlusion.value"][3] & int(mi.ParamFlags.NonDifferentiable)


# ----------------------------------------------------------------------------- in a renderer

def render_ball_under_white_sky(bsdf):
    """A ball under a uniform white sky through `prb`: (image as numpy, d mean / d roughness)."""
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "prb", "max_depth": 3},
        "sensor": front_sensor(),
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}},
        "ball": {"type": "sphere", "bsdf": bsdf},
    })
    params = mi.traverse(scene)
    key = "ball.bsdf.roughness.value"
    dr.enable_grad(params[key])
    params.update()
    image = mi.render(scene, params, spp=4, seed=1)
    arr = np.array(image)
    dr.backward(dr.mean(image, axis=None))
    return arr, dr.grad(params[key])


def test_renders_and_differentiates_in_a_path_tracer():
    arr, grad = render_ball_under_white_sky(pbr(0.5, 0.5))
    assert np.all(np.isfinite(arr)) and arr.mean() > 0.1, f"image mean {arr.mean()}"
    assert np.isfinite(grad[0]) and grad[0] != 0, f"d mean / d roughness = {grad}"


# ----------------------------------------------------------------------------- layering="energy_conserving"

EC = {"layering": "energy_conserving"}


def _albedo_lookup(theta, roughness):
    """E_s(cos theta, alpha) from the plugin's table (the BSDF clamps alpha the same way)."""
    alpha = max(roughness ** 2, terms.ALPHA_MIN)
    table = terms.dielectric_specular_albedo()
    return float(np.array(table(mi.Float(np.cos(np.radians(theta))), mi.Float(alpha)))[0])


def test_default_layering_is_the_specification_and_the_option_changes_only_the_dielectric_diffuse():
    wi = hemisphere_directions(1024, 21, min_cos=0.02)
    wo = hemisphere_directions(1024, 22, min_cos=0.02)
    ctx, si = mi.BSDFContext(), make_si(wi)
    wo_v = mi.Vector3f(*(mi.Float(wo[:, k].astype(np.float32)) for k in range(3)))
    ev = lambda d: np.array(mi.load_dict(d).eval(ctx, si, wo_v))  # noqa: E731
    np.testing.assert_array_equal(ev(pbr(0.4, 0.3)), ev(pbr(0.4, 0.3, layering="spec")))
    # A black base has no diffuse, a metal none either: the two layerings must then agree.
    np.testing.assert_allclose(ev(pbr(0.4, 0.0, base=[0, 0, 0], **EC)), ev(pbr(0.4, 0.0, base=[0, 0, 0])), rtol=1e-6)
    np.testing.assert_allclose(ev(pbr(0.4, 1.0, **EC)), ev(pbr(0.4, 1.0)), rtol=1e-6)
    assert np.abs(ev(pbr(0.4, 0.3, **EC)) - ev(pbr(0.4, 0.3))).max() > 1e-3, "the option changed nothing"


@pytest.mark.parametrize("roughness,theta", [(0.05, 0.0), (0.05, 80.0), (0.07, 88.0), (0.25, 60.0), (0.45, 85.0),
                                             (0.8, 30.0), (1.0, 89.0)])
def test_specular_albedo_table_matches_the_furnace_of_the_specular_lobe_alone(roughness, theta):
    # With a black base appendix B is F(0.04) D V alone: its furnace (the BSDF's own VNDF
    # sampling in Dr.Jit) is E_s, which the table computes by a separate numpy quadrature.
    measured = furnace(pbr(roughness, 0.0, base=[0, 0, 0]), direction(theta), n=200_000)[0]
    table = _albedo_lookup(theta, roughness)
    assert table == pytest.approx(measured, abs=1.5e-3), f"E_s table {table:.5f} vs furnace {measured:.5f}"


def test_specular_albedo_tends_to_schlick_fresnel_for_a_smooth_surface():
    # alpha -> 0: the lobe becomes a mirror that reflects F(0.04, mu) (masking only matters for mu ~ alpha).
    mu = np.linspace(0.05, 1.0, 40)
    table = terms.dielectric_specular_albedo()
    e = np.array(table(mi.Float(mu.astype(np.float32)), mi.Float(terms.ALPHA_MIN)))
    err = np.abs(e - terms.schlick_f(terms.DIELECTRIC_F0, mu))
    assert err.max() < 2e-3, (f"E_s(mu, alpha_min) vs Schlick F: max error {err.max():.3g} "
                              f"at mu {mu[np.argmax(err)]:.3f}")
    _, average, _, _ = terms.specular_albedo_table()
    assert np.all(np.diff(average) < 0) and 0 < average[-1] and average[0] < 0.1, f"E_s_avg {average[[0, -1]]}"


@pytest.mark.parametrize("roughness", [0.05, 0.3, 0.6, 1.0])
def test_energy_conserving_furnace_is_specular_plus_base_times_the_rest_up_to_89_degrees(roughness):
    # Kelemen coupling: albedo = E_s(mu_i) + base (1 - E_s(mu_i)) per channel; 1 for a white base.
    for theta in (0.0, 30.0, 60.0, 75.0, 85.0, 89.0):
        e = _albedo_lookup(theta, roughness)
        for base in ([1.0, 1.0, 1.0], TINT):
            albedo = furnace(pbr(roughness, 0.0, base=base, **EC), direction(theta), n=60_000)
            expected = e + np.array(base) * (1 - e)
            assert np.all(albedo <= 1.0 + 3e-3), f"albedo {albedo} > 1 at roughness {roughness}, theta {theta}"
            np.testing.assert_allclose(albedo, expected, atol=3e-3,
                                       err_msg=f"base {base}, roughness {roughness}, theta {theta} (E_s {e:.4f})")


def test_specification_layering_exceeds_one_where_the_energy_conserving_one_does_not():
    # The reason for the option (docs/pbr.md): appendix B reflects ~1.59 at 85 degrees, roughness 0.05.
    spec = furnace(pbr(0.05, 0.0, base=[1, 1, 1]), direction(85.0), n=60_000)
    ec = furnace(pbr(0.05, 0.0, base=[1, 1, 1], **EC), direction(85.0), n=60_000)
    assert spec[0] > 1.5 and ec[0] <= 1.0 + 2e-3, f"spec {spec}, energy_conserving {ec}"


@pytest.mark.parametrize("metallic", [0.3, 0.7])
def test_energy_conserving_blend_with_metal_never_exceeds_one(metallic):
    for roughness in (0.05, 0.5, 1.0):
        for theta in (0.0, 75.0, 89.0):
            albedo = furnace(pbr(roughness, metallic, base=[1, 1, 1], **EC), direction(theta), n=50_000)
            assert np.all(albedo <= 1.0 + 3e-3), f"albedo {albedo} at roughness {roughness}, theta {theta}"


def test_energy_conserving_sampled_and_uniform_furnace_estimates_agree():
    d = pbr(0.5, 0.3, **EC)
    a = furnace(d, direction(75.0), n=200_000)
    b = furnace(d, direction(75.0), n=400_000, method="uniform")
    np.testing.assert_allclose(a, b, rtol=0.02, err_msg="importance-sampled vs uniform albedo")


@pytest.mark.parametrize("roughness,metallic", [(0.05, 0.0), (0.3, 0.0), (0.5, 0.5), (1.0, 0.2)])
def test_energy_conserving_reciprocity(roughness, metallic):
    reciprocity(pbr(roughness, metallic, **EC))


@pytest.mark.parametrize("theta", INCIDENCE)
@pytest.mark.parametrize("roughness,metallic", [(0.0, 0.0), (0.05, 0.0), (0.3, 0.0), (1.0, 0.0), (0.5, 0.5)])
def test_energy_conserving_eval_pdf_and_sample_are_consistent(roughness, metallic, theta):
    eval_pdf_consistency(pbr(roughness, metallic, **EC), direction(theta, 10.0))


@pytest.mark.parametrize("roughness,metallic,theta", [(0.3, 0.0, 45.0), (0.3, 0.0, 85.0), (1.0, 0.0, 85.0),
                                                      (0.6, 0.5, 45.0)])
def test_energy_conserving_chi2_sample_matches_pdf(tmp_path, roughness, metallic, theta):
    chi2_check(pbr(roughness, metallic, **EC), direction(theta, 10.0), tmp_path,
               name=f"chi2_ec_r{roughness}_m{metallic}_t{theta}")


@pytest.mark.parametrize("theta", [0.0, 85.0])
def test_energy_conserving_sharp_lobe_samples_its_pdf(theta):
    solid_angle_check(pbr(0.05, 0.0, **EC), direction(theta, 10.0))


@pytest.mark.parametrize("key", ["base_color.value", "metallic.value", "roughness.value"])
def test_energy_conserving_gradients_match_finite_differences(key):
    # roughness reaches the diffuse through the table look-up (the lerp weights carry alpha's gradient).
    finite_difference_check(pbr(0.45, 0.4, **EC), key)


def test_energy_conserving_gradient_of_a_roughness_map_matches_finite_differences(rng):
    d = _textured(rng)
    d["layering"] = "energy_conserving"
    finite_difference_check(d, "roughness.data")


def test_energy_conserving_renders_and_differentiates_in_a_path_tracer():
    arr, grad = render_ball_under_white_sky(pbr(0.5, 0.0, **EC))
    # A white-ish furnace: a non-emitting ball under a uniform sky cannot be brighter than the sky.
    assert np.all(np.isfinite(arr)) and 0.1 < arr.mean() and arr.max() < 1.5, \
        f"image mean {arr.mean()}, max {arr.max()}"
    assert np.isfinite(grad[0]) and grad[0] != 0, f"d mean / d roughness = {grad}"
