"""Tests of the ``normal_map`` BSDF: sampling, consistency, energy, gradients, the tangent frame
(vertex tangents and the uv fallback, glTF's +Y up), orientation in a render, Mitsuba's normalmap.
"""
from __future__ import annotations

import numpy as np
import pytest

import materials  # noqa: F401  (first: libLLVM, variant, plugins)
import mitsuba as mi
import drjit as dr

from bsdf_checks import (chi2_check, direction, eval_pdf_consistency, finite_difference_check, furnace,
                         hemisphere_directions, make_si, _vec3, _np, looking_down_sensor, with_changes)
from scenes.images import bitmap_texture, write_image
from scenes.procedural import smooth_field

GLOSSY = {"type": "roughconductor", "alpha": 0.3, "material": "Au"}
DIFFUSE = {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.8}}


def tilted(tilt_deg: float, azimuth_deg: float = 0.0) -> np.ndarray:
    """The tangent-space unit normal tilted by ``tilt_deg`` towards azimuth (0 = +X, 90 = +Y up)."""
    return direction(tilt_deg, azimuth_deg)


def encode(m) -> np.ndarray:
    return (0.5 * np.asarray(m, np.float32) + 0.5).astype(np.float32)


def constant_map(m, size: int = 4) -> np.ndarray:
    return np.tile(encode(m)[None, None, :], (size, size, 1))


def nmap_dict(image, nested=None, flip_y=False, filter_type="bilinear") -> dict:
    d = {"type": "normal_map", "normals": bitmap_texture(image, "linear", channels=3, filter_type=filter_type),
         "bsdf": nested or DIFFUSE}
    if flip_y:
        d["flip_y"] = True
    return d


def smooth_normals(size=16, seed=0, strength=0.8) -> np.ndarray:
    """A smooth random field of unit tangent-space normals (encoded RGB), all with m.z > 0.3."""
    x = (smooth_field(size, seed) - 0.5)[..., 0] * 2 * strength
    y = (smooth_field(size, seed + 1) - 0.5)[..., 0] * 2 * strength
    m = np.stack([x, y, np.ones_like(x)], axis=-1)
    return encode(m / np.linalg.norm(m, axis=-1, keepdims=True))


# ------------------------------------------------------------------------------ the frame itself

def test_uv_frame_reads_plus_y_as_up_the_image():
    """make_si's uv frame: u = +x, v = +y (down the image), so the map's +Y (up) is world -y."""
    for azimuth, expected in ((0.0, [1, 0, 0]), (90.0, [0, -1, 0])):
        bsdf = mi.load_dict(nmap_dict(constant_map(tilted(30, azimuth))))
        n = _np(bsdf.perturbed_normal(make_si(direction(0)), True)[0]).ravel()
        want = np.cos(np.radians(30)) * np.array([0, 0, 1.0]) + np.sin(np.radians(30)) * np.array(expected)
        assert np.allclose(n, want, atol=1e-3), f"map tilted to azimuth {azimuth}: normal {n}, expected {want}"


def test_flip_y_equals_an_inverted_green_channel():
    image = smooth_normals(seed=4)
    inverted = image.copy()
    inverted[..., 1] = 1.0 - inverted[..., 1]
    a = mi.load_dict(nmap_dict(image, flip_y=True))
    b = mi.load_dict(nmap_dict(inverted))
    si = make_si(direction(10), uv=np.random.default_rng(0).random((256, 2)))
    na, nb = _np(a.perturbed_normal(si, True)[0]), _np(b.perturbed_normal(si, True)[0])
    assert np.abs(na - nb).max() < 1e-5, f"flip_y differs from 1 - g by {np.abs(na - nb).max()}"
    assert np.abs(na[:, 1]).max() > 0.2, "the test map has no y tilt to flip"


def test_black_texel_gives_no_nan():
    bsdf = mi.load_dict(nmap_dict(np.full((2, 2, 3), 0.5, np.float32)))  # m = (0, 0, 0)
    f = _np(bsdf.eval(mi.BSDFContext(), make_si(direction(20)), _vec3(direction(30, 40))))
    assert np.all(np.isfinite(f)) and np.allclose(f, 0.8 / np.pi * np.cos(np.radians(30)), rtol=1e-4), \
        f"a zero normal must leave the surface unperturbed, got {f}"


def test_back_face_of_a_two_sided_material_reflects():
    """Seen from below (wi.z < 0) a two-sided nested BSDF reflects below, about the flipped n'."""
    nested = {"type": "twosided", "bsdf": DIFFUSE}
    bsdf = mi.load_dict(nmap_dict(constant_map(tilted(30, 0)), nested))
    ctx = mi.BSDFContext()
    si = make_si([0.0, 0.0, -1.0])
    wo = np.array([np.sin(np.radians(40)), 0.0, -np.cos(np.radians(40))])
    f = _np(bsdf.eval(ctx, si, _vec3(wo))).ravel()
    n_prime = np.array([np.sin(np.radians(30)), 0.0, np.cos(np.radians(30))])
    expected = 0.8 / np.pi * max(0.0, float(-n_prime @ wo))
    assert np.allclose(f, expected, rtol=1e-4), f"back-face reflection {f}, expected {expected:.5f}"
    fig = eval_pdf_consistency_below(bsdf)
    assert fig > 100, "too few back-face samples"


def eval_pdf_consistency_below(bsdf, n=4096):
    """Sampled back-face directions stay below and weigh eval/pdf; returns the count checked."""
    ctx = mi.BSDFContext()
    rng = np.random.default_rng(9)
    si = make_si(direction(130, 60), n=n)
    bs, weight = bsdf.sample(ctx, si, mi.Float(rng.random(n).astype(np.float32)),
                             mi.Point2f(*(mi.Float(rng.random(n).astype(np.float32)) for _ in range(2))))
    w, wo = _np(weight), _np(bs.wo)
    f, p = bsdf.eval_pdf(ctx, si, bs.wo)
    f, p = _np(f), _np(p)
    alive = w.max(axis=1) > 0
    assert np.all(wo[alive, 2] < 0), "a back-face sample went through to the front"
    assert np.allclose(w[alive], f[alive] / p[alive, None], rtol=1e-3), "back-face weight != eval/pdf"
    return int(alive.sum())


# ------------------------------------------------------------------------------ vertex tangents

def quad_mesh(tangent=None, sign=None, bsdf=None):
    """The glTF-style quad z = 0 facing +z: uv (0, 0) at the top-left (-1, +1), v down (-y)."""
    positions = np.array([[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]], np.float32)
    uvs = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    faces = np.array([[0, 3, 2], [0, 2, 1]], np.uint32)  # counter-clockwise seen from +z
    props = mi.Properties()
    if bsdf is not None:
        props["bsdf"] = mi.load_dict(bsdf)
    mesh = mi.Mesh("quad", 4, 2, props, has_vertex_normals=True, has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(positions.ravel())
    params["vertex_normals"] = mi.Float(np.tile([0, 0, 1.0], 4).astype(np.float32))
    params["vertex_texcoords"] = mi.Float(uvs.ravel())
    params["faces"] = mi.UInt32(faces.ravel())
    params.update()
    if tangent is not None:
        mesh.add_attribute("vertex_tangent", 3, mi.Float(np.tile(np.asarray(tangent, np.float32), 4)))
        mesh.add_attribute("vertex_bitangent_sign", 1, mi.Float(np.full(4, sign, np.float32)))
    return mesh


def world_normal_on_quad(mesh, bsdf) -> np.ndarray:
    scene = mi.load_dict({"type": "scene", "quad": mesh})
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(0.2, 0.3, 1.0), mi.Vector3f(0, 0, -1)))
    assert bool(dr.all(si.is_valid())), "the probe ray missed the quad"
    n, _ = bsdf.perturbed_normal(si, True)
    return _np(si.sh_frame.to_world(n)).ravel()


@pytest.mark.parametrize("azimuth, tangent, sign, expected", [
    (0.0, None, None, [1, 0, 0]),           # uv frame: +X = +u = +x
    (90.0, None, None, [0, 1, 0]),          # uv frame: +Y = up the image = -v = +y on this quad
    (0.0, [0, 1, 0], 1.0, [0, 1, 0]),       # vertex tangent along +y: +X follows it, not dp_du
    (90.0, [0, 1, 0], 1.0, [-1, 0, 0]),     # B = +1 * n x t = z x y = -x
    (90.0, [0, 1, 0], -1.0, [1, 0, 0]),     # TANGENT.w = -1 mirrors B
])
def test_tangent_frame_on_a_mesh(azimuth, tangent, sign, expected):
    bsdf = mi.load_dict(nmap_dict(constant_map(tilted(40, azimuth))))
    n = world_normal_on_quad(quad_mesh(tangent, sign), bsdf)
    want = np.cos(np.radians(40)) * np.array([0, 0, 1.0]) + np.sin(np.radians(40)) * np.array(expected, float)
    assert np.allclose(n, want, atol=1e-3), \
        f"tangent={tangent}, sign={sign}, map azimuth {azimuth}: world normal {n}, expected {want}"


# ------------------------------------------------------------------------------ sampling

CHI2_CASES = [  # (tilt, azimuth, nested, wi theta, wi phi, res, ires)
    (35.0, 0.0, None, 0.0, 0.0, 21, 8),
    (35.0, 90.0, None, 80.0, 90.0, 21, 8),    # grazing; n' leans away from wi: mirrored
    (55.0, 200.0, None, 85.0, 300.0, 21, 8),  # strong tilt: the leak guard cuts the lobe
    (30.0, 45.0, GLOSSY, 60.0, 225.0, 31, 8),
    (30.0, 45.0, GLOSSY, 82.0, 45.0, 51, 8),   # a sharp grazing lobe: finer cells
]


@pytest.mark.parametrize("tilt, azimuth, nested, theta, phi, res, ires", CHI2_CASES)
def test_chi2_sampling_matches_pdf(tilt, azimuth, nested, theta, phi, res, ires, tmp_path):
    # ires=8: kinks and the leak-guard cut inside cells need a finer pdf integration.
    chi2_check(nmap_dict(constant_map(tilted(tilt, azimuth)), nested), direction(theta, phi), tmp_path,
               sample_count=150_000, res=res, ires=ires, test_count=len(CHI2_CASES),
               name=f"nmap_chi2_{tilt}_{azimuth}_{theta}_{phi}")


@pytest.mark.parametrize("nested", [None, GLOSSY, {"type": "roughplastic", "alpha": 0.2}])
@pytest.mark.parametrize("theta", [5.0, 65.0, 89.0])
def test_eval_pdf_and_sample_weight_agree(nested, theta):
    fig = eval_pdf_consistency(nmap_dict(smooth_normals(seed=1), nested), direction(theta, 130.0), n=2048)
    assert fig["sampled"] > 100, f"too few valid samples to compare ({fig['sampled']})"


# ------------------------------------------------------------------------------ energy

@pytest.mark.parametrize("theta", [0.0, 50.0, 86.0])
def test_white_furnace_no_energy_gain(theta):
    white = {"type": "diffuse", "reflectance": {"type": "rgb", "value": 1.0}}
    tilt = 40.0
    bsdf = nmap_dict(constant_map(tilted(tilt, 120.0)), white)
    by_sampling = furnace(bsdf, direction(theta, 10.0), n=100_000)
    by_uniform = furnace(bsdf, direction(theta, 10.0), n=200_000, method="uniform")
    assert np.all(by_sampling <= 1.0 + 1e-3), f"energy gain at theta={theta}: albedo {by_sampling}"
    assert np.allclose(by_sampling, by_uniform, rtol=0.03), f"sample {by_sampling} vs uniform {by_uniform}"
    expected = 0.5 * (1 + np.cos(np.radians(tilt)))  # sky view factor of the tilted lobe
    assert np.allclose(by_sampling, expected, rtol=0.01), f"albedo {by_sampling}, expected {expected:.4f}"


# ------------------------------------------------------------------------------ gradients

def test_gradient_wrt_normal_texels_matches_finite_differences():
    fig = finite_difference_check(nmap_dict(smooth_normals(size=8, seed=2), GLOSSY), "normals.data",
                                  n_dirs=128, eps=2e-3, probes=4, rtol=0.05)
    assert len(fig["entries"]) == 4


def test_traverse_declares_the_map_differentiable():
    params = mi.traverse(mi.load_dict(nmap_dict(smooth_normals())))
    for key in ("normals.data", "bsdf.reflectance.value"):
        assert key in params, f"{key} not traversed: {list(params.keys())}"
        assert not params.flags(key) & int(mi.ParamFlags.NonDifferentiable), f"{key} is NonDifferentiable"


# ------------------------------------------------------------------------------ orientation (render)

def render_quad(mesh, light_to, res: int = 8) -> np.ndarray:
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
        "sensor": looking_down_sensor(res, spp=2),
        "quad": mesh,
        "light": {"type": "directional", "direction": [float(x) for x in light_to],
                  "irradiance": {"type": "rgb", "value": 1.0}},
    })
    return np.array(mi.render(scene, seed=1))[..., :3]


@pytest.mark.parametrize("azimuth, faces", [(0.0, [1, 0, 0]), (90.0, [0, 1, 0])])
def test_tilted_map_brightens_under_the_light_it_faces(azimuth, faces, tmp_path):
    """On the glTF quad (v down the image = -y) a map tilted to +X faces +x, one tilted to +Y faces +y.

    Radiance must be albedo/pi * cos(n', l) exactly (a directional light, no noise).
    """
    tilt, elevation = 30.0, 45.0
    faces = np.array(faces, float)
    n_world = np.cos(np.radians(tilt)) * np.array([0, 0, 1.0]) + np.sin(np.radians(tilt)) * faces
    bsdf = nmap_dict(constant_map(tilted(tilt, azimuth)))
    values = {}
    for side in (+1.0, -1.0):
        to_light = np.cos(np.radians(elevation)) * side * faces + np.sin(np.radians(elevation)) * np.array([0, 0, 1.0])
        img = render_quad(quad_mesh(bsdf=bsdf), -to_light)
        write_image(tmp_path / f"nmap_{azimuth}_{side:+.0f}.png", img)
        expected = 0.8 / np.pi * max(0.0, float(n_world @ to_light))
        values[side] = img.mean()
        assert np.isclose(img.mean(), expected, rtol=0.01, atol=1e-4), \
            f"map azimuth {azimuth}, light on the {side:+.0f} side: {img.mean():.4f}, expected {expected:.4f}"
    assert values[+1.0] > 1.2 * values[-1.0], f"the facing side must be brighter: {values}"


# ------------------------------------------------------------------------------ Mitsuba's normalmap

def test_agrees_with_mitsuba_normalmap_with_green_inverted():
    """Mitsuba's normalmap reads +Y along n x dp_du (+v, down the image here): glTF's map with 1 - g."""
    image = smooth_normals(size=16, seed=5)
    theirs_image = image.copy()
    theirs_image[..., 1] = 1.0 - theirs_image[..., 1]
    nested = {"type": "roughplastic", "alpha": 0.3}
    ours = mi.load_dict(nmap_dict(image, nested))
    theirs = mi.load_dict({"type": "normalmap", "use_shadowing_function": False, "bsdf": nested,
                           "normalmap": bitmap_texture(theirs_image, "linear", channels=3)})
    same_green = mi.load_dict({"type": "normalmap", "use_shadowing_function": False, "bsdf": nested,
                               "normalmap": bitmap_texture(image, "linear", channels=3)})
    n = 4096
    rng = np.random.default_rng(21)
    si = make_si(hemisphere_directions(n, 22, min_cos=0.1), uv=rng.random((n, 2)))
    wo = _vec3(hemisphere_directions(n, 23, min_cos=0.1))
    ctx = mi.BSDFContext()
    f_ours, f_theirs, f_same = (_np(b.eval(ctx, si, wo)) for b in (ours, theirs, same_green))
    p_ours, p_theirs = _np(ours.pdf(ctx, si, wo)), _np(theirs.pdf(ctx, si, wo))
    scale = np.abs(f_theirs).mean()
    assert np.abs(f_ours - f_theirs).max() < 1e-3 * max(1.0, np.abs(f_theirs).max()), \
        f"normal_map vs Mitsuba normalmap (1 - g): max difference {np.abs(f_ours - f_theirs).max():.3g}"
    assert np.abs(p_ours - p_theirs).max() < 1e-3 * max(1.0, p_theirs.max()), "pdfs differ from Mitsuba's"
    # Non-vacuous: without the green inversion the conventions visibly disagree.
    assert np.abs(f_ours - f_same).mean() > 0.05 * scale, "the map's y tilt is too weak to tell the conventions"


# ------------------------------------------------------------------------------ bad input

@pytest.mark.parametrize("change, message", [
    ({"normals": None}, "`normals`"),
    ({"normals": bitmap_texture(np.zeros((4, 4, 1), np.float32), "linear")}, "RGB"),
    ({"flip_y": 1.0}, "bool"),
    ({"normal": 1.0}, "unknown parameter"),
])
def test_bad_input_fails_at_load_time(change, message):
    with pytest.raises(Exception, match=message):
        mi.load_dict(with_changes(nmap_dict(constant_map(tilted(10))), change))
