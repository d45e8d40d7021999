"""Tests of the ``bump`` BSDF: sampling, consistency, energy, gradients, orientation, Mitsuba's bumpmap.

The test surfaces make the perturbation real: a height ramp of known constant slope tilts the
normal by a known angle, so sampling and the leak guards are exercised away from the trivial
unperturbed case.
"""
from __future__ import annotations

import numpy as np
import pytest

import materials  # noqa: F401  (first: libLLVM, variant, plugins)
import mitsuba as mi

from bsdf_checks import (chi2_check, direction, eval_pdf_consistency, finite_difference_check, furnace,
                         hemisphere_directions, make_si, _vec3, _np, looking_down_sensor, with_changes)
from scenes.images import bitmap_texture, write_image
from scenes.procedural import smooth_field

W = 16  # ramp resolution (texels per side)


def ramp(axis: str = "u", size: int = W) -> np.ndarray:
    """Heights rising linearly from 0 to 1 across the texel centres along +u (columns) or +v (rows)."""
    t = np.linspace(0.0, 1.0, size, dtype=np.float32)
    h = np.tile(t[None, :], (size, 1)) if axis == "u" else np.tile(t[:, None], (1, size))
    return h[..., None]


def scale_for_tilt(tilt_deg: float, size: int = W) -> float:
    """The `scale` whose central differences on ``ramp`` tilt the normal by ``tilt_deg``.

    One texel step of the ramp is 1 / (size - 1); du = scale/2 * 2 / (size - 1) = tan(tilt).
    """
    return float(np.tan(np.radians(tilt_deg)) * (size - 1))


def bump_dict(tilt_deg=30.0, axis="u", nested=None, wrap="clamp", height=None, scale=None) -> dict:
    h = ramp(axis) if height is None else height
    return {"type": "bump",
            "height": bitmap_texture(h, "linear", channels=1, wrap_mode=wrap),
            "scale": scale_for_tilt(tilt_deg) if scale is None else scale,
            "bsdf": nested or {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.8}}}


GLOSSY = {"type": "roughconductor", "alpha": 0.3, "material": "Au"}
PLASTIC = {"type": "roughplastic", "alpha": 0.2}


# ------------------------------------------------------------------------------ the frame itself

def test_ramp_tilts_normal_by_the_course_formula():
    """n = normalize(-du, -dv, 1) in (T, B, N): a +u ramp tilts towards -u, a +v ramp towards -v."""
    for axis, expected_dir in (("u", np.array([-1.0, 0, 0])), ("v", np.array([0, -1.0, 0]))):
        bsdf = mi.load_dict(bump_dict(35.0, axis))
        n, _ = bsdf.perturbed_normal(make_si(direction(0), uv=(0.5, 0.5)), True)
        n = _np(n).ravel()
        expected = np.cos(np.radians(35)) * np.array([0, 0, 1.0]) + np.sin(np.radians(35)) * expected_dir
        assert np.allclose(n, expected, atol=1e-4), f"{axis}-ramp normal {n}, expected {expected}"


def test_mirrored_uv_map_keeps_the_bump_on_the_height_side():
    """With dp_dv = -y (a mirrored uv map) a +v ramp must tilt the normal towards +y (= -v)."""
    bsdf = mi.load_dict(bump_dict(35.0, "v"))
    si = make_si(direction(0))
    si.dp_dv = mi.Vector3f(0, -1, 0)
    n = _np(bsdf.perturbed_normal(si, True)[0]).ravel()
    assert n[1] > 0.5 and abs(n[0]) < 1e-5, f"mirrored uv map: normal {n} should tilt towards +y"


@pytest.mark.parametrize("axis, tangent, sign, expected", [
    ("u", None, None, [-1, 0, 0]),        # glTF quad, uv frame: +u = +x
    ("v", None, None, [0, 1, 0]),         # +v = -y on this quad (v runs down the image)
    ("u", [0, 1, 0], 1.0, [0, -1, 0]),    # vertex tangent +y is the u axis now
    ("v", [0, 1, 0], 1.0, [-1, 0, 0]),    # glTF bitangent n x t = -x points to -v, so +v = +x
    ("v", [0, 1, 0], -1.0, [1, 0, 0]),
])
def test_frame_on_a_mesh_with_and_without_vertex_tangents(axis, tangent, sign, expected):
    from test_normal_map import quad_mesh, world_normal_on_quad

    bsdf = mi.load_dict(bump_dict(35.0, axis))
    n = world_normal_on_quad(quad_mesh(tangent, sign), bsdf)
    want = np.cos(np.radians(35)) * np.array([0, 0, 1.0]) + np.sin(np.radians(35)) * np.array(expected, float)
    assert np.allclose(n, want, atol=1e-3), f"{axis}-ramp, tangent={tangent}, sign={sign}: {n}, expected {want}"


# ------------------------------------------------------------------------------ sampling

SHARP = {"type": "roughconductor", "alpha": 0.15}

CHI2_CASES = [  # (tilt, ramp axis, nested, wi theta, wi phi, histogram res, pdf points per cell side)
    (30.0, "u", None, 0.0, 0.0, 21, 8),
    (30.0, "u", None, 80.0, 0.0, 21, 8),       # grazing; wi is below n', so n' is mirrored
    (50.0, "v", None, 85.0, 90.0, 21, 8),      # grazing, strong tilt: the leak guard cuts the lobe
    (40.0, "u", GLOSSY, 45.0, 180.0, 31, 8),
    (40.0, "u", GLOSSY, 80.0, 180.0, 31, 8),
    (25.0, "v", GLOSSY, 70.0, 30.0, 31, 8),
    (25.0, "v", SHARP, 70.0, 30.0, 51, 12),    # a sharp lobe cut by the geometric horizon
]


@pytest.mark.parametrize("tilt, axis, nested, theta, phi, res, ires", CHI2_CASES)
def test_chi2_sampling_matches_pdf(tilt, axis, nested, theta, phi, res, ires, tmp_path):
    # Many pdf points per cell: the pdf has kinks (the tilted lobe's horizon) and a cut (the leak
    # guard at the geometric horizon) inside cells, which 4 points per side misjudge. Mitsuba's
    # roughplastic is not used here: its pdf() is non-zero below the horizon where it never samples.
    chi2_check(bump_dict(tilt, axis, nested), direction(theta, phi), tmp_path, sample_count=150_000, res=res,
               ires=ires, test_count=len(CHI2_CASES), name=f"bump_chi2_{tilt}_{axis}_{theta}_{phi}")


def test_chi2_with_mitsubas_own_bsdf_adapter(tmp_path):
    """``mitsuba.chi2.BSDFAdapter`` passes a zero-filled interaction (no frame, no dp_du): the
    plugin must fall back to the shading frame and still perturb (uv = (0.5, 0.5) on the ramp)."""
    from mitsuba.chi2 import BSDFAdapter, ChiSquareTest, SphericalDomain

    sample_func, pdf_func = BSDFAdapter("bump", bump_dict(40.0, "u"), wi=[float(x) for x in direction(75, 0)])
    test = ChiSquareTest(domain=SphericalDomain(), sample_func=sample_func, pdf_func=pdf_func, sample_dim=3,
                         sample_count=150_000, res=21, ires=8, seed=3)
    assert test.run(significance_level=0.01, quiet=True), f"chi2 with BSDFAdapter failed:\n{test.messages}"
    # The perturbation is real: the ramp tilts n' 40 degrees towards -u, and wi (75 degrees towards
    # +u) is below it, so n' is mirrored towards +u: the cosine pdf peaks there, not along +z.
    wo = _vec3(np.array([[np.sin(np.radians(40)), 0, np.cos(np.radians(40))], [0, 0, 1.0]]))
    pdf = _np(pdf_func(wo))
    assert np.isclose(pdf[0], 1 / np.pi, rtol=1e-3) and pdf[1] < 0.8 / np.pi, f"unperturbed pdf {pdf}"


@pytest.mark.parametrize("nested", [None, GLOSSY, PLASTIC])
@pytest.mark.parametrize("theta", [10.0, 60.0, 88.0])
def test_eval_pdf_and_sample_weight_agree(nested, theta):
    figures = eval_pdf_consistency(bump_dict(40.0, "u", nested), direction(theta, 20.0), n=2048)
    assert figures["sampled"] > 100, f"too few valid samples to compare ({figures['sampled']})"


def test_leak_guard_kills_directions_below_the_geometric_surface():
    """A 60 degree tilt puts part of the perturbed hemisphere below the surface: those wo give 0."""
    bsdf = mi.load_dict(bump_dict(60.0, "u"))
    ctx = mi.BSDFContext()
    # wo just below the geometric horizon on the side the normal leans to: above the perturbed one.
    wo = np.array([[-np.cos(np.radians(-5.0)), 0.0, np.sin(np.radians(-5.0))]])
    si = make_si(direction(20))
    value = _np(bsdf.eval(ctx, si, _vec3(wo)))
    pdf = _np(bsdf.pdf(ctx, si, _vec3(wo)))
    assert np.all(value == 0) and np.all(pdf == 0), f"light leaks below the surface: f={value}, pdf={pdf}"
    # Sampled directions never go below the geometric surface.
    n = 20_000
    rng = np.random.default_rng(5)
    bs, weight = bsdf.sample(ctx, make_si(direction(70, 180), n=n), mi.Float(rng.random(n).astype(np.float32)),
                             mi.Point2f(*(mi.Float(rng.random(n).astype(np.float32)) for _ in range(2))))
    wo_s, w = _np(bs.wo), _np(weight)
    alive = w.max(axis=1) > 0
    assert alive.sum() > n // 4 and not np.any(wo_s[alive, 2] < 0), "a live sample left below the surface"


# ------------------------------------------------------------------------------ energy

@pytest.mark.parametrize("theta", [0.0, 60.0, 85.0])
def test_white_furnace_no_energy_gain(theta):
    white = {"type": "diffuse", "reflectance": {"type": "rgb", "value": 1.0}}
    bsdf = bump_dict(45.0, "u", white)
    by_sampling = furnace(bsdf, direction(theta, 180.0), n=100_000)
    by_uniform = furnace(bsdf, direction(theta, 180.0), n=200_000, method="uniform")
    assert np.all(by_sampling <= 1.0 + 1e-3), f"energy gain at theta={theta}: albedo {by_sampling}"
    # Two independent estimators of the same integral must agree (the uniform one has ~0.5 % noise).
    assert np.allclose(by_sampling, by_uniform, rtol=0.03), f"sample {by_sampling} vs uniform {by_uniform}"
    # The leak guard removes the part of the tilted cosine lobe below the surface: what is left is
    # the sky view factor of a plane tilted by 45 degrees, (1 + cos 45 deg) / 2, whatever wi.
    expected = 0.5 * (1 + np.cos(np.radians(45)))
    assert np.allclose(by_sampling, expected, rtol=0.01), f"albedo {by_sampling}, expected {expected:.4f}"


# ------------------------------------------------------------------------------ gradients

def smooth_height_dict(scale=3.0, size=16, nested=None):
    return bump_dict(height=smooth_field(size, seed=3), scale=scale, wrap="repeat", nested=nested)


def test_gradient_wrt_height_texels_matches_finite_differences():
    fig = finite_difference_check(smooth_height_dict(), "height.data", n_dirs=128, eps=2e-3, probes=4, rtol=0.05)
    assert len(fig["entries"]) == 4


def test_gradient_wrt_scale_matches_finite_differences():
    finite_difference_check(smooth_height_dict(nested=GLOSSY), "scale", n_dirs=128, eps=1e-2, probes=1, rtol=0.03)


def test_traverse_declares_fittable_parameters():
    params = mi.traverse(mi.load_dict(smooth_height_dict()))
    for key in ("height.data", "scale", "bsdf.reflectance.value"):
        assert key in params, f"{key} not traversed: {list(params.keys())}"
        # (ParamFlags.Differentiable is 0: a parameter is differentiable unless flagged otherwise.)
        assert not params.flags(key) & int(mi.ParamFlags.NonDifferentiable), f"{key} is NonDifferentiable"


def test_scale_update_changes_the_normal():
    bsdf = mi.load_dict(bump_dict(30.0, "u"))
    params = mi.traverse(bsdf)
    params["scale"] = scale_for_tilt(60.0)
    params.update()
    n = _np(bsdf.perturbed_normal(make_si(direction(0)), True)[0]).ravel()
    assert np.isclose(np.degrees(np.arccos(n[2])), 60.0, atol=0.01), f"after update the tilt is {n}"


# ------------------------------------------------------------------------------ orientation (render)

def render_plane(bsdf: dict, light_to: np.ndarray, res: int = 16) -> np.ndarray:
    """A unit-irradiance directional light shining towards ``light_to`` on the rectangle z = 0.

    The rectangle spans [-1, 1]^2 with u along +x and v along +y; an orthographic camera looks
    straight down at its central half (uv in [0.25, 0.75], away from the height map's borders).
    """
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
        "sensor": looking_down_sensor(res, spp=4),
        "plane": {"type": "rectangle", "bsdf": bsdf},
        "light": {"type": "directional", "direction": [float(x) for x in light_to],
                  "irradiance": {"type": "rgb", "value": 1.0}},
    })
    return np.array(mi.render(scene, seed=1))[..., :3]


@pytest.mark.parametrize("axis, side", [("u", np.array([1.0, 0, 0])), ("v", np.array([0, 1.0, 0]))])
def test_ramp_brightens_under_the_light_it_faces(axis, side, tmp_path):
    """A ramp rising along +axis faces -axis: lit from -axis it is brighter than flat, from +axis darker.

    The radiance must also equal albedo/pi * cos(n', l) with n' from the course's formula, so that
    neither a sign error nor the component-wise product (the course's first attempt) can pass.
    """
    albedo, tilt, elevation = 0.8, 30.0, 50.0
    bump = bump_dict(tilt, axis)
    flat = bump["bsdf"]
    n_bump = np.cos(np.radians(tilt)) * np.array([0, 0, 1.0]) - np.sin(np.radians(tilt)) * side
    results = {}
    for name, sign in (("minus", -1.0), ("plus", +1.0)):
        to_light = np.cos(np.radians(elevation)) * sign * side + np.sin(np.radians(elevation)) * np.array([0, 0, 1.0])
        img_bump = render_plane(bump, -to_light)
        img_flat = render_plane(flat, -to_light)
        write_image(tmp_path / f"bump_{axis}_{name}.png", img_bump)
        expected = albedo / np.pi * max(0.0, float(n_bump @ to_light))
        results[name] = (img_bump.mean(), img_flat.mean(), expected)
        assert np.isclose(img_bump.mean(), expected, rtol=0.01, atol=1e-4), \
            (f"{axis}-ramp lit from the {name} side: radiance {img_bump.mean():.4f}, expected {expected:.4f} "
             f"(images in {tmp_path})")
    (b_minus, f_minus, _), (b_plus, f_plus, _) = results["minus"], results["plus"]
    assert b_minus > f_minus * 1.05 and b_plus < f_plus * 0.95, \
        f"the {axis}-ramp must brighten towards -{axis} and darken towards +{axis}: {results}"


# ------------------------------------------------------------------------------ Mitsuba's bumpmap

def test_agrees_with_mitsuba_bumpmap_on_a_smooth_height():
    """Central differences ~ the analytic gradient on a smooth, finely sampled height.

    Conversion (docs/bump.md): our slope along u is scale * dH/du / width, Mitsuba's is
    scale_mi * dH/du / |dp_du|, so scale_mi = scale * |dp_du| / width (|dp_du| = 1 here).
    """
    size, scale = 64, 12.0
    height = smooth_field(size, seed=1, frequency=2)
    nested = {"type": "roughplastic", "alpha": 0.3}
    ours = mi.load_dict(bump_dict(height=height, scale=scale, wrap="repeat", nested=nested))
    theirs = mi.load_dict({"type": "bumpmap", "scale": scale / size, "use_shadowing_function": False,
                           "arbitrary": bitmap_texture(height, "linear", channels=1), "bsdf": nested})
    flat = mi.load_dict(nested)
    n = 4096
    rng = np.random.default_rng(11)
    wi = hemisphere_directions(n, 12, min_cos=0.2)
    wo = hemisphere_directions(n, 13, min_cos=0.2)
    si = make_si(wi, uv=rng.random((n, 2)))
    ctx = mi.BSDFContext()
    f_ours = _np(ours.eval(ctx, si, _vec3(wo)))
    f_theirs = _np(theirs.eval(ctx, si, _vec3(wo)))
    f_flat = _np(flat.eval(ctx, si, _vec3(wo)))
    scale_f = np.abs(f_theirs).mean()
    err = np.abs(f_ours - f_theirs).mean() / scale_f
    effect = np.abs(f_flat - f_theirs).mean() / scale_f
    assert effect > 0.1, f"the test height barely perturbs the BSDF (effect {effect:.3f}): vacuous comparison"
    assert err < 0.1 * effect, f"bump vs bumpmap differ by {err:.4f} (the bump itself changes f by {effect:.3f})"


def test_bump_and_normal_map_from_the_same_height_agree():
    """``scenes.procedural.normals_from_height`` (glTF +Y up) fed to ``normal_map`` == ``bump``."""
    from scenes.procedural import normals_from_height

    size, scale = 32, 6.0
    height = smooth_field(size, seed=2)
    bump = mi.load_dict(bump_dict(height=height, scale=scale, wrap="clamp"))
    nmap = mi.load_dict({"type": "normal_map",
                         "normals": bitmap_texture(normals_from_height(height, scale), "linear", channels=3,
                                                   filter_type="nearest")})
    # Texel centres in the interior, where both use the same differences.
    i, j = np.meshgrid(np.arange(2, size - 2), np.arange(2, size - 2))
    uv = np.stack([(i.ravel() + 0.5) / size, (j.ravel() + 0.5) / size], axis=1)
    si = make_si(direction(0), uv=uv)
    n_b = _np(bump.perturbed_normal(si, True)[0])
    n_n = _np(nmap.perturbed_normal(si, True)[0])
    assert np.abs(n_b - n_n).max() < 1e-4, f"bump and normal_map normals differ by {np.abs(n_b - n_n).max()}"
    assert np.abs(n_b[:, :2]).max() > 0.3, "the height is too flat for a meaningful comparison"


# ------------------------------------------------------------------------------ bad input

@pytest.mark.parametrize("change, message", [
    ({"height": None}, "`height`"),
    ({"height": bitmap_texture(np.zeros((4, 4, 3), np.float32), "linear")}, "1-channel"),
    ({"scale": float("nan")}, "finite"),
    ({"hieght": 1.0}, "unknown parameter"),
])
def test_bad_input_fails_at_load_time(change, message):
    with pytest.raises(Exception, match=message):
        mi.load_dict(with_changes(bump_dict(), change))
