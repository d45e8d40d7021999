"""Tests of the ``cubemap`` environment emitter: conventions, sampling, agreement with ``envmap``,
gradients, and load-time errors."""
import materials  # noqa: F401  (first: libLLVM and variant)

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from materials.cubemap import (FACES, cube_to_equirect, cubemap_dict, dr_direction_to_face,
                               find_folder_faces)
from scenes.errors import AssetError
from scenes.images import write_image
from scenes.procedural import sky_cube_faces, sky_radiance

# Six clearly different linear colours, one per face in GL order.
FACE_COLOURS = {
    "px": (1.0, 0.0, 0.0), "nx": (0.0, 1.0, 0.0), "py": (0.0, 0.0, 1.0),
    "ny": (1.0, 1.0, 0.0), "pz": (0.0, 1.0, 1.0), "nz": (1.0, 0.0, 1.0),
}
AXES = {"px": (1, 0, 0), "nx": (-1, 0, 0), "py": (0, 1, 0), "ny": (0, -1, 0), "pz": (0, 0, 1), "nz": (0, 0, -1)}
# The GL_TEXTURE_CUBE_MAP table written out as the world directions of image "right" (+s, columns)
# and image "down" (+t, rows from the top of the file), per face.
GL_RIGHT_DOWN = {
    "px": ((0, 0, -1), (0, -1, 0)), "nx": ((0, 0, 1), (0, -1, 0)),
    "py": ((1, 0, 0), (0, 0, 1)), "ny": ((1, 0, 0), (0, 0, -1)),
    "pz": ((1, 0, 0), (0, -1, 0)), "nz": ((-1, 0, 0), (0, -1, 0)),
}


def flat_faces(n=4, colours=FACE_COLOURS):
    return {k: np.broadcast_to(np.asarray(c, np.float32), (n, n, 3)).copy() for k, c in colours.items()}


def load(faces, **extra):
    return mi.load_dict(cubemap_dict(**faces, **extra))


def eval_dirs(emitter, d):
    """Radiance the emitter shows along unit directions d (M, 3), as the camera sees it (si.wi = -d)."""
    d = np.asarray(d, dtype=np.float64)
    si = dr.zeros(mi.SurfaceInteraction3f, len(d))
    si.wi = -mi.Vector3f(d.T.astype(np.float32))
    return np.array(emitter.eval(si)).T


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# ---------------------------------------------------------------------------------------------
# Conventions
# ---------------------------------------------------------------------------------------------

def test_eval_along_axes_gives_each_face_colour():
    emitter = load(flat_faces())
    got = eval_dirs(emitter, [AXES[k] for k in FACES])
    for row, key in zip(got, FACES):
        assert np.allclose(row, FACE_COLOURS[key], atol=1e-5), f"looking along {AXES[key]} shows {row}, " \
                                                                f"expected face {key} {FACE_COLOURS[key]}"


@pytest.mark.parametrize("key", FACES)
def test_camera_along_each_axis_sees_that_face(key, tmp_path):
    """The emitter is the scene's environment: a camera looking along an axis sees that face as sky."""
    forward = np.array(AXES[key], float)
    up = (0, 0, 1) if key in ("py", "ny") else (0, 1, 0)
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "path", "max_depth": 2},
        "sky": cubemap_dict(**flat_faces(8)),
        "sensor": {"type": "perspective", "fov": 30,
                   "to_world": mi.ScalarTransform4f().look_at([0, 0, 0], forward.tolist(), list(up)),
                   "film": {"type": "hdrfilm", "width": 8, "height": 8, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 2}},
    })
    image = np.array(mi.render(scene, seed=1))
    if not np.allclose(image, FACE_COLOURS[key], atol=1e-4):
        write_image(tmp_path / f"view_{key}.exr", image)
        pytest.fail(f"camera along {AXES[key]} sees mean {image.reshape(-1, 3).mean(0)}, expected face {key} "
                    f"{FACE_COLOURS[key]} (image in {tmp_path})")


@pytest.mark.parametrize("key", FACES)
def test_in_face_orientation_follows_gl_table(key):
    """A face with four coloured quadrants: each quadrant must lie where the GL table puts it."""
    n = 8
    quad = {(0, 0): (1, 0, 0), (0, 1): (0, 1, 0), (1, 0): (0, 0, 1), (1, 1): (1, 1, 1)}  # (row half, col half)
    faces = flat_faces(n, {k: (0.05, 0.05, 0.05) for k in FACES})
    for (r, c), colour in quad.items():
        faces[key][r * n // 2:(r + 1) * n // 2, c * n // 2:(c + 1) * n // 2] = colour
    emitter = load(faces)
    right, down = (np.array(v, float) for v in GL_RIGHT_DOWN[key])
    axis = np.array(AXES[key], float)
    dirs, expected = [], []
    for (r, c), colour in quad.items():
        # Quadrant centre: s, t = 0.25 or 0.75, i.e. face coordinates -0.5 or +0.5.
        dirs.append(unit(axis + (c - 0.5) * right + (r - 0.5) * down))
        expected.append(colour)
    got = eval_dirs(emitter, dirs)
    assert np.allclose(got, expected, atol=1e-5), f"face {key}: quadrants seen {got.round(3).tolist()}, " \
                                                  f"GL table puts {expected}"


def test_no_seam_across_face_edges():
    """Radiance is continuous across the cube's edges (the halo): a smooth sky stays smooth there."""
    emitter = load(sky_cube_faces(16, sun_radiance=0.0))
    rng = np.random.default_rng(3)
    # Pairs of directions straddling the +X / +Z edge (x = z) and the +Y / +X edge (x = y), 1e-4 rad apart.
    t = rng.uniform(-0.9, 0.9, 64)
    edges = [np.stack([np.ones_like(t), t, np.ones_like(t)], -1), np.stack([np.ones_like(t), np.ones_like(t), t], -1)]
    for e in edges:
        e = unit(e)
        offset = unit(np.cross(e, rng.normal(size=e.shape))) * 1e-4
        jump = np.abs(eval_dirs(emitter, unit(e + offset)) - eval_dirs(emitter, unit(e - offset))).max()
        assert jump < 2e-3, f"radiance jumps by {jump} across a cube edge (a seam)"


def test_sky_faces_agree_with_sky_function():
    """The procedural sky cube, looked up by the emitter, reproduces the sky function (sun off)."""
    faces = sky_cube_faces(64, sun_radiance=0.0)
    emitter = load(faces)
    rng = np.random.default_rng(5)
    d = unit(rng.normal(size=(4000, 3)))
    d = d[np.abs(d[:, 1]) > 0.1]  # away from the ground blend, which is sharp at 64 texels a face
    err = np.abs(eval_dirs(emitter, d) - sky_radiance(d, sun_radiance=0.0)).max()
    assert err < 0.01, f"cube lookup differs from the sky function by {err}"
    assert set(faces) == set(FACES) and all(f.shape == (64, 64, 3) and f.dtype == np.float32
                                            for f in faces.values())


# ---------------------------------------------------------------------------------------------
# Sampling
# ---------------------------------------------------------------------------------------------

class CubeDomain:
    """The cube unfolded as [0, 6) x [0, 1): x = face + s, y = t; the density carries dω/d(s, t).

    With 2n bins along a face of n texels, bin edges fall on the texel centres and edges, which are
    the edges of the sampling cells: inside a bin the density in (s, t) is bilinear, which the
    trapezoid rule of ChiSquareTest integrates exactly.
    """

    def bounds(self):
        return mi.ScalarBoundingBox2f([0.0, 0.0], [6.0, 1.0])

    def aspect(self):
        return 1.0 / 6.0  # ChiSquareTest: res.x = res / aspect, res.y = res

    def map_forward(self, p):
        face = mi.UInt32(dr.clip(dr.floor(p.x), 0, 5))
        a, b = (p.x - mi.Float(face)) * 2 - 1, p.y * 2 - 1
        from materials.cubemap import dr_face_to_direction
        return dr.normalize(dr_face_to_direction(face, a, b))

    def map_backward(self, d):
        face, a, b = dr_direction_to_face(d)
        return mi.Vector2f(mi.Float(face) + (a + 1) * 0.5, (b + 1) * 0.5)


def chi2_test(emitter, domain, res, count, tmp_path, name, jacobian=None, ires=4):
    import os

    from mitsuba.chi2 import ChiSquareTest

    def sample(u):
        ds, _ = emitter.sample_direction(dr.zeros(mi.Interaction3f), u)
        return ds.d

    def pdf(d):
        ds = dr.zeros(mi.DirectionSample3f)
        ds.d = d
        p = emitter.pdf_direction(dr.zeros(mi.Interaction3f), ds)
        return p if jacobian is None else p * jacobian(d)

    test = ChiSquareTest(domain, sample, pdf, sample_dim=2, sample_count=count, res=res, ires=ires, seed=7)
    cwd = os.getcwd()
    os.chdir(tmp_path)  # on failure Mitsuba writes chi2_data.py into the working directory
    try:
        ok = test.run()
    finally:
        os.chdir(cwd)
    if not ok:
        np.save(tmp_path / f"{name}_histogram.npy", np.array(test.histogram).reshape(test.res.y, test.res.x))
        np.save(tmp_path / f"{name}_pdf.npy", np.array(test.pdf).reshape(test.res.y, test.res.x))
    assert ok, f"{name}: chi-square rejected sample_direction against pdf_direction (arrays in {tmp_path})\n" \
               + test.messages


def cube_jacobian(d):
    """dω / d(s, t) = 4 / (1 + a^2 + b^2)^(3/2) at direction d."""
    _, a, b = dr_direction_to_face(d)
    r2 = 1 + a * a + b * b
    return 4.0 / (r2 * dr.sqrt(r2))


def chi2_envs():
    rng = np.random.default_rng(11)
    return {
        "uniform": flat_faces(8, {k: (1.0, 1.0, 1.0) for k in FACES}),
        "sun": sky_cube_faces(16, sun_radius_deg=4.0, sun_radiance=200.0, supersample=2),
        "random": {k: (rng.random((8, 8, 3)) ** 3).astype(np.float32) for k in FACES},
    }


@pytest.mark.parametrize("env", ["uniform", "sun", "random"])
def test_chi2_in_cube_domain(env, tmp_path):
    """Chi-square with histogram bins aligned with the sampling cells (exact integration of the pdf)."""
    faces = chi2_envs()[env]
    n = faces["px"].shape[0]
    chi2_test(load(faces), CubeDomain(), res=n * 2, count=400_000, tmp_path=tmp_path, name=env,
              jacobian=cube_jacobian)


def test_chi2_on_sphere_smooth_sky(tmp_path):
    """Mitsuba's spherical domain (solid angle directly) for a smooth sky with fine texels."""
    from mitsuba.chi2 import SphericalDomain

    # The density has kinks along texel centres that the spherical bins do not follow:
    # integrate each bin finely (ires=16).
    chi2_test(load(sky_cube_faces(32, sun_radiance=0.0, supersample=1)), SphericalDomain(), res=30,
              count=300_000, tmp_path=tmp_path, name="sphere", ires=16)


@pytest.mark.parametrize("env", ["sun", "random"])
def test_sample_weight_is_eval_over_pdf(env):
    emitter = load(chi2_envs()[env])
    n = 20_000
    rng = np.random.default_rng(2)
    it = dr.zeros(mi.Interaction3f, n)
    it.p = mi.Point3f(rng.normal(size=(3, n)).astype(np.float32))
    ds, weight = emitter.sample_direction(it, mi.Point2f(rng.random((2, n)).astype(np.float32)))
    value = np.array(emitter.eval_direction(it, ds))
    pdf = np.array(emitter.pdf_direction(it, ds))
    ds_pdf = np.array(ds.pdf)
    assert np.all(ds_pdf > 0) and np.all(np.isfinite(np.array(weight)))
    assert np.allclose(np.array(weight), value / ds_pdf, rtol=1e-4), "weight != eval / ds.pdf"
    # pdf_direction recomputes the texel from ds.d: equal except where rounding crosses a texel edge.
    agree = np.isclose(pdf, ds_pdf, rtol=1e-4)
    assert agree.mean() > 0.999, f"pdf_direction differs from ds.pdf on {100 * (1 - agree.mean()):.3f}% of samples"
    # eval_direction and eval (camera rays, si.wi = -d) agree.
    assert np.allclose(eval_dirs(emitter, np.array(ds.d).T), value.T, rtol=1e-5)
    # The shadow-ray end point lies along d, beyond the reference point.
    p_end = np.array(ds.p) - np.array(it.p)
    assert np.allclose(p_end / np.array(ds.dist), np.array(ds.d), atol=1e-4)


def test_pdf_integrates_to_one():
    """E[pdf / p_uniform] = 1 over uniform directions (a smooth sky, so the estimate is precise)."""
    emitter = load(sky_cube_faces(32, sun_radiance=0.0, supersample=1))
    n = 1_000_000
    u = mi.Point2f(np.random.default_rng(4).random((2, n)).astype(np.float32))
    ds = dr.zeros(mi.DirectionSample3f, n)
    ds.d = mi.warp.square_to_uniform_sphere(u)
    p = np.array(emitter.pdf_direction(dr.zeros(mi.Interaction3f, n), ds), dtype=np.float64) * 4 * np.pi
    assert abs(p.mean() - 1) < 4 * p.std() / np.sqrt(n) + 1e-3, f"pdf integrates to {p.mean()}"


def test_sun_importance_sampling_estimates_the_integral_precisely():
    """NEE weights with a small bright sun: the mean matches sum(texel radiance x solid angle), with small noise."""
    faces = sky_cube_faces(32, sun_radius_deg=3.0, sun_radiance=300.0, supersample=2)
    emitter = load(faces)
    # Reference: each texel's radiance times its exact solid angle (atan formula), independently in numpy.
    edges = np.linspace(-1, 1, 33)
    a, b = np.meshgrid(edges, edges)
    omega = np.arctan2(a * b, np.sqrt(1 + a * a + b * b))
    texel_omega = omega[1:, 1:] - omega[:-1, 1:] - omega[1:, :-1] + omega[:-1, :-1]
    assert abs(6 * texel_omega.sum() - 4 * np.pi) < 1e-9
    reference = sum((faces[k].astype(np.float64) * texel_omega[..., None]).sum((0, 1)) for k in FACES)
    n = 200_000
    _, weight = emitter.sample_direction(dr.zeros(mi.Interaction3f, n), mi.Point2f(
        np.random.default_rng(4).random((2, n)).astype(np.float32)))
    w = np.array(weight, dtype=np.float64)
    mean, stderr = w.mean(1), w.std(1) / np.sqrt(n)
    assert np.allclose(mean, reference, rtol=0.005), f"IS estimate {mean} vs reference {reference}"
    # Uniform sampling would have a relative stderr of ~sqrt(4pi/omega_sun)/sqrt(n) ~ 8%; IS must do far better.
    assert np.all(stderr < 0.002 * mean), f"importance sampling is noisy: stderr {stderr} of {mean}"


# ---------------------------------------------------------------------------------------------
# Agreement with Mitsuba's envmap
# ---------------------------------------------------------------------------------------------

def test_agrees_with_envmap_on_a_smooth_sky():
    """A smooth environment: cube (64²) and equirect (512 x 256, built from the same function) agree."""
    kwargs = dict(sun_radiance=0.0, ground=(0.3, 0.2, 0.1))
    cube = load(sky_cube_faces(64, **kwargs))
    w, h = 512, 256
    phi, theta = np.meshgrid((np.arange(w) + 0.5) / w * 2 * np.pi, (np.arange(h) + 0.5) / h * np.pi)
    # envmap's convention: (sin phi sin theta, cos theta, -cos phi sin theta).
    d_eq = np.stack([np.sin(phi) * np.sin(theta), np.cos(theta), -np.cos(phi) * np.sin(theta)], -1)
    env = mi.load_dict({"type": "envmap", "bitmap": mi.Bitmap(sky_radiance(d_eq, **kwargs).astype(np.float32))})
    rng = np.random.default_rng(8)
    d = unit(rng.normal(size=(5000, 3)))
    d = d[np.abs(d[:, 1]) > 0.1]
    a, b = eval_dirs(cube, d), eval_dirs(env, d)
    rel = np.abs(a - b) / np.maximum(b, 1e-3)
    assert rel.max() < 0.03, f"cubemap and envmap differ by up to {rel.max():.3%}"
    # Same scene-level answer: the irradiance on a diffuse floor (NEE estimate, 64k samples each).
    n = 65536
    it = dr.zeros(mi.Interaction3f, n)
    u = mi.Point2f(rng.random((2, n)).astype(np.float32))
    irradiance = []
    for emitter in (cube, env):
        ds, weight = emitter.sample_direction(it, u)
        irradiance.append((np.array(weight) * np.maximum(np.array(ds.d)[1], 0)).mean(1))
    assert np.allclose(irradiance[0], irradiance[1], rtol=0.02), f"floor irradiance {irradiance}"


def test_lit_sphere_render_matches_envmap():
    """The path tracer (NEE + BSDF sampling with MIS through pdf_direction) gives envmap's image."""
    faces = sky_cube_faces(32, sun_radius_deg=4.0, sun_radiance=100.0, supersample=2)
    eq = cube_to_equirect(np.stack([faces[k] for k in FACES]), 512)
    means = []
    for emitter in (cubemap_dict(**faces), {"type": "envmap", "bitmap": mi.Bitmap(eq)}):
        scene = mi.load_dict({
            "type": "scene", "integrator": {"type": "path", "max_depth": 3}, "sky": emitter,
            "ball": {"type": "sphere", "bsdf": {"type": "diffuse"}},
            "sensor": {"type": "perspective", "fov": 30,
                       "to_world": mi.ScalarTransform4f().look_at([0, 0, -4.5], [0, 0, 0], [0, 1, 0]),
                       "film": {"type": "hdrfilm", "width": 24, "height": 24, "rfilter": {"type": "box"}},
                       "sampler": {"type": "independent", "sample_count": 256}},
        })
        means.append(np.array(mi.render(scene, seed=2), np.float64)[6:18, 6:18].mean((0, 1)))
    assert np.allclose(means[0], means[1], rtol=0.02), f"lit sphere: cubemap {means[0]} vs envmap {means[1]}"


def test_sample_ray_carries_the_emitted_power():
    """E[weight] of sample_ray = pi r^2 x integral of radiance (rays through the bounding disc)."""
    faces = sky_cube_faces(16, sun_radius_deg=5.0, sun_radiance=50.0, supersample=1)
    emitter = load(faces, bsphere_radius=2.0)
    n = 200_000
    rng = np.random.default_rng(12)
    u = lambda: mi.Point2f(rng.random((2, n)).astype(np.float32))
    ray, weight = emitter.sample_ray(0.0, mi.Float(rng.random(n).astype(np.float32)), u(), u())
    d, o = np.array(ray.d).T, np.array(ray.o).T
    # Rays come in from the sky (the origin lies at distance r ahead of the disc, against d).
    assert np.allclose(np.einsum("ij,ij->i", o, d), -2.0, atol=1e-3)
    assert np.all(np.linalg.norm(np.cross(o, d), axis=1) <= 2.0 + 1e-4)
    _, sampled_weight = emitter.sample_direction(dr.zeros(mi.Interaction3f, n), u())
    integral = np.array(sampled_weight, np.float64).mean(1)
    power = np.array(weight, np.float64).mean(1)
    assert np.allclose(power, np.pi * 4.0 * integral, rtol=0.01), f"{power} vs {np.pi * 4.0 * integral}"


def test_cube_to_equirect_matches_the_emitter():
    faces = sky_cube_faces(16, sun_radiance=0.0)
    data = np.stack([faces[k] for k in FACES])
    eq = cube_to_equirect(data, 512)
    env = mi.load_dict({"type": "envmap", "bitmap": mi.Bitmap(eq)})
    rng = np.random.default_rng(9)
    d = unit(rng.normal(size=(2000, 3)))
    err = np.abs(eval_dirs(env, d) - eval_dirs(load(faces), d)).max()
    assert err < 0.05, f"equirect made from the cube differs from the cube by {err}"


# ---------------------------------------------------------------------------------------------
# Differentiation
# ---------------------------------------------------------------------------------------------

def _sky_render_scene(faces, sphere=False):
    scene = {
        "type": "scene",
        "integrator": {"type": "direct", "emitter_samples": 4} if sphere else {"type": "path", "max_depth": 2},
        "sky": cubemap_dict(**faces),
        "sensor": {"type": "perspective", "fov": 100,
                   "to_world": mi.ScalarTransform4f().look_at([0, 0, 3], [0.2, 0.1, 0], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 12, "height": 12, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 4}},
    }
    if sphere:
        scene["ball"] = {"type": "sphere", "radius": 1.0, "bsdf": {"type": "diffuse"}}
    return mi.load_dict(scene)


def test_texel_gradients_match_finite_differences():
    """d(weighted sum of radiance along fixed directions)/d(texel): AD vs central differences.

    Probes include texels on face edges, whose radiance also reaches the neighbouring face through
    the halo: their gradient must gather both contributions.
    """
    rng = np.random.default_rng(6)
    n = 4
    faces = {k: (0.2 + rng.random((n, n, 3))).astype(np.float32) for k in FACES}
    emitter = load(faces)
    params = mi.traverse(emitter)
    assert not params.flags("data") & int(mi.ParamFlags.NonDifferentiable)  # Differentiable is flag 0
    d = unit(rng.normal(size=(20000, 3)))
    coeff = mi.Color3f(rng.random((3, len(d))).astype(np.float32))

    def loss():
        return dr.sum(dr.sum(coeff * mi.Color3f(eval_dirs_dr(emitter, d))))

    base = np.array(params["data"])
    data = mi.TensorXf(base)
    dr.enable_grad(data)
    params["data"] = data
    params.update()
    dr.backward(loss())
    grad = np.array(dr.grad(data))
    eps = 0.05
    probes = [(0, 0, 0, 0), (2, n - 1, 1, 1), (4, 1, n - 1, 2), (5, 2, 2, 0), (3, 0, n - 1, 1)]
    for f, j, i, c in probes:
        values = []
        for sign in (1, -1):
            bumped = base.copy()
            bumped[f, j, i, c] += sign * eps
            params["data"] = mi.TensorXf(bumped)
            params.update()
            values.append(float(np.array(loss())[0]))
        fd = (values[0] - values[1]) / (2 * eps)
        assert abs(fd) > 1e-2, "probe texel should influence the loss"
        assert abs(grad[f, j, i, c] - fd) < 1e-3 * abs(fd) + 1e-3, \
            f"texel {FACES[f]}[{j},{i}] channel {c}: AD {grad[f, j, i, c]} vs FD {fd}"


def eval_dirs_dr(emitter, d):
    si = dr.zeros(mi.SurfaceInteraction3f, len(d))
    si.wi = -mi.Vector3f(np.asarray(d, np.float32).T)
    return emitter.eval(si)


def test_scale_and_lit_sphere_gradients():
    """Through next-event estimation: d(image)/d(scale) and d/d(one face) of a diffuse sphere."""
    rng = np.random.default_rng(7)
    faces = {k: (0.2 + rng.random((4, 4, 3))).astype(np.float32) for k in FACES}
    scene = _sky_render_scene(faces, sphere=True)
    params = mi.traverse(scene)
    assert not params.flags("sky.scale") & int(mi.ParamFlags.NonDifferentiable)
    scale = mi.Float(1.0)
    dr.enable_grad(scale)
    params["sky.scale"] = scale
    params.update()
    image = mi.render(scene, params, seed=5, seed_grad=6, spp=128)
    total = dr.sum(image, axis=None)
    dr.backward(total)
    # Radiance is linear in scale: d(total)/d(scale) = total / scale (other samples: a statistical match).
    g, t = float(np.array(dr.grad(scale))[0]), float(np.array(dr.detach(total)).sum())
    assert abs(g - t) < 0.02 * t, f"d(image)/d(scale) = {g}, image sum = {t}"

    base = np.array(params["sky.data"])
    data = mi.TensorXf(base)
    dr.enable_grad(data)
    params["sky.scale"] = mi.Float(1.0)
    params["sky.data"] = data
    params.update()
    dr.backward(dr.sum(mi.render(scene, params, seed=5, seed_grad=6, spp=128), axis=None))
    ad = float(np.array(dr.grad(data))[FACES.index("py")].sum())  # the whole top face, all channels
    eps = 0.1
    values = []
    for sign in (1, -1):
        bumped = base.copy()
        bumped[FACES.index("py")] += sign * eps
        params["sky.data"] = mi.TensorXf(bumped)
        params.update()
        values.append(float(np.array(mi.render(scene, params, seed=5, spp=128), np.float64).sum()))
    fd = (values[0] - values[1]) / (2 * eps)
    assert abs(ad - fd) < 0.1 * abs(fd), f"top-face gradient: AD {ad} vs FD {fd}"


def test_prb_backward_through_the_emitter():
    """Mitsuba's prb (the fitter's integrator) differentiates through the Python emitter: d/d(scale)
    of a lit sphere equals the image itself (radiance is linear in scale), up to sampling noise."""
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "prb", "max_depth": 3},
        "sky": cubemap_dict(**sky_cube_faces(8, sun_radius_deg=10.0, sun_radiance=20.0, supersample=1)),
        "ball": {"type": "sphere", "bsdf": {"type": "diffuse"}},
        "sensor": {"type": "perspective", "fov": 30,
                   "to_world": mi.ScalarTransform4f().look_at([0, 0, -4.5], [0, 0, 0], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}}},
    })
    params = mi.traverse(scene)
    dr.enable_grad(params["sky.scale"])
    params.update()
    image = mi.render(scene, params, spp=128, seed=1, seed_grad=2)
    dr.backward(dr.sum(image, axis=None))
    grad = float(np.array(dr.grad(params["sky.scale"]))[0])
    total = float(np.array(dr.detach(image), np.float64).sum())
    assert np.isfinite(grad) and abs(grad - total) < 0.03 * total, f"prb: d/d(scale) {grad} vs image sum {total}"


def test_parameters_changed_rebuilds_sampling():
    emitter = load(flat_faces(4, {k: (0.1, 0.1, 0.1) for k in FACES}))
    params = mi.traverse(emitter)
    data = np.array(params["data"])
    data[FACES.index("ny"), 1, 2] = 1000.0  # a bright texel on the bottom face
    params["data"] = mi.TensorXf(data)
    params.update()
    ds, _ = emitter.sample_direction(dr.zeros(mi.Interaction3f, 1000), mi.Point2f(
        np.random.default_rng(0).random((2, 1000)).astype(np.float32)))
    down = (np.array(ds.d)[1] < -0.5).mean()
    assert down > 0.9, f"after the update only {down:.0%} of samples go to the bright bottom texel"
    assert eval_dirs(emitter, [[0, -1, 0]])[0, 0] > 10


# ---------------------------------------------------------------------------------------------
# Inputs and errors
# ---------------------------------------------------------------------------------------------

def test_sorbin_has_no_back_face(shared_asset):
    folder = shared_asset("tp", "skybox_sorbin")
    with pytest.raises(AssetError) as err:
        cubemap_dict(folder=str(folder))
    message = str(err.value)
    assert str(folder) in message and "nz" in message and "back" in message, message
    # Inside mi.load_dict Mitsuba re-raises as RuntimeError, with our message in it.
    with pytest.raises(RuntimeError, match="missing face nz"):
        mi.load_dict({"type": "cubemap", "folder": str(folder)})
    # Named explicitly, the absent file is named.
    files = {k: str(folder / f"sorbin_{s}.png") for k, s in zip(FACES, ("rt", "lf", "up", "dn_no_flip", "ft", "bk"))}
    with pytest.raises(AssetError, match="sorbin_bk.png"):
        cubemap_dict(**files)


def test_missing_face_in_memory():
    faces = flat_faces(4)
    del faces["py"]
    with pytest.raises(AssetError, match=r"missing face py \(\+Y, top\)"):
        cubemap_dict(**faces)


def test_size_mismatch_and_non_square(tmp_path):
    faces = {k: str(tmp_path / f"{k}.png") for k in FACES}
    for k in FACES:
        write_image(faces[k], np.full((8, 8, 3), 0.5, np.float32))
    write_image(faces["nz"], np.full((16, 16, 3), 0.5, np.float32))
    with pytest.raises(AssetError) as err:
        cubemap_dict(**faces)
    assert "nz.png" in str(err.value) and "16x16" in str(err.value) and "8x8" in str(err.value), str(err.value)
    write_image(faces["nz"], np.full((8, 6, 3), 0.5, np.float32))
    with pytest.raises(AssetError, match="6x8 pixels; faces must be square"):
        cubemap_dict(**faces)
    with pytest.raises(AssetError, match="no such image file"):
        cubemap_dict(**{**faces, "px": str(tmp_path / "nothere.png")})


@pytest.mark.parametrize("names,suffix", [
    (("px", "nx", "py", "ny", "pz", "nz"), ".png"),
    (("right", "left", "top", "bottom", "front", "back"), ".exr"),
    (("sky_rt", "sky_lf", "sky_up", "sky_dn", "sky_ft", "sky_bk"), ".jpg"),
])
def test_folder_name_conventions(tmp_path, names, suffix):
    for key, name in zip(FACES, names):
        # Mid-grey levels survive sRGB 8-bit/JPEG round trips well enough to tell faces apart.
        write_image(tmp_path / f"{name}{suffix}", np.full((8, 8, 3), FACE_COLOURS[key], np.float32) * 0.8 + 0.1)
    emitter = load({"folder": str(tmp_path)})
    got = eval_dirs(emitter, [AXES[k] for k in FACES])
    expected = np.array([FACE_COLOURS[k] for k in FACES]) * 0.8 + 0.1
    assert np.allclose(got, expected, atol=0.03), f"{names}: faces seen {got.round(2).tolist()}"


def test_sides_stands_for_lateral_faces(tmp_path):
    sides = np.full((4, 4, 3), 0.3, np.float32)
    emitter = load({"sides": mi.TensorXf(sides), "py": mi.TensorXf(np.full((4, 4, 3), 0.9, np.float32)),
                    "ny": mi.TensorXf(np.full((4, 4, 3), 0.1, np.float32)),
                    "pz": mi.TensorXf(np.full((4, 4, 3), 0.6, np.float32))})  # explicit faces win over sides
    got = eval_dirs(emitter, [AXES[k] for k in FACES])[:, 0]
    assert np.allclose(got, [0.3, 0.3, 0.9, 0.1, 0.6, 0.3], atol=1e-5), got


def test_real_folders_are_recognised(shared_asset):
    woods = shared_asset("tp", "skybox_woods")
    found = find_folder_faces(woods)
    assert found["py"].name == "roof_skybox.png" and found["ny"].name == "ground_skybox.png"
    assert found["sides"].name == "sides_skybox.png"
    entry = cubemap_dict(folder=str(woods))
    assert np.array_equal(np.array(entry["px"]), np.array(entry["nz"]))  # one sides image, four faces
    lake = find_folder_faces(shared_asset("skybox_lake"))
    assert {k: lake[k].stem for k in FACES} == dict(zip(FACES, ("right", "left", "top", "bottom", "front", "back")))


def test_bitmap_faces_and_bad_values():
    face = np.full((4, 4, 3), 0.25, np.float32)
    emitter = load({k: mi.Bitmap(face) for k in FACES}, scale=2.0)
    assert np.allclose(eval_dirs(emitter, [[0, 0, 1]]), 0.5)
    bad = flat_faces(4)
    bad["pz"][0, 0, 0] = np.nan
    with pytest.raises(AssetError, match="face pz .* NaN"):
        cubemap_dict(**bad)
    with pytest.raises(RuntimeError, match="`scale` must be a finite number >= 0, got -1"):
        mi.load_dict({**cubemap_dict(**flat_faces(4)), "scale": -1.0})


@pytest.mark.parametrize("names", [("top.jpg", "py.jpg"), ("top.png", "top.jpg"), ("sky_up.png", "sky_roof.png")])
def test_two_names_for_one_face_are_refused(tmp_path, names):
    """Either file could be the face the folder's author meant: refuse, naming both."""
    for name in ("px", "nx", "ny", "pz", "nz"):
        write_image(tmp_path / f"{name}.png", np.full((2, 2, 3), 0.5, np.float32))
    for name in names:
        write_image(tmp_path / name, np.full((2, 2, 3), 0.5, np.float32))
    with pytest.raises(AssetError, match=r"two files name cube-map face py \(\+Y, top\)") as error:
        find_folder_faces(tmp_path)
    assert all(name in str(error.value) for name in names) and str(tmp_path) in str(error.value)


def test_variants_of_one_name_pick_the_shortest(tmp_path):
    """``sorbin_up`` and ``sorbin_up_no_flip`` are one name and its variant, not two names."""
    for name in ("sorbin_up.png", "sorbin_up_no_flip.png"):
        write_image(tmp_path / name, np.full((2, 2, 3), 0.5, np.float32))
    assert find_folder_faces(tmp_path)["py"].name == "sorbin_up.png"
