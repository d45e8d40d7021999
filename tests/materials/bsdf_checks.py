"""Reusable checks for any Mitsuba BSDF (a ``mi.load_dict`` dict or a loaded ``mi.BSDF``).

Use from a test module in this folder (pytest puts the folder on ``sys.path``)::

    from bsdf_checks import chi2_check, eval_pdf_consistency, solid_angle_check, furnace, \\
        reciprocity, finite_difference_check, direction, make_si

    def test_my_bsdf_samples_its_pdf(tmp_path):
        chi2_check({"type": "gltf_pbr", "roughness": 0.5}, direction(60), tmp_path)

Mitsuba 3.9's ``mi.load_dict`` *moves* ``mi.TensorXf`` values out of the dict it loads (the dict
is left with an empty tensor), so give each check a freshly built dict (a small factory
function), or a loaded BSDF.

Every check raises ``AssertionError`` with a message saying what disagreed, where and by how
much, and returns its figures so that a test may assert more. Directions are in the *local*
shading frame: the surface interaction built here has the identity frame (n = +z, dp_du = +x,
dp_dv = +y), so local and world coordinates coincide; that also gives BSDFs that read
``si.sh_frame``/``si.dp_du`` (bump, normal maps) a sensible frame. Seeds are fixed.

- ``make_si(wi, uv)``: a (vectorised) ``SurfaceInteraction3f`` with a given wi and uv.
- ``direction(theta_deg, phi_deg)``: a unit vector at that polar angle from the normal.
- ``chi2_check``: Pearson chi-square of ``sample`` against ``pdf`` (``mitsuba.chi2``); on failure
  the pdf, the histogram and their difference are written to ``tmp_path`` (PNG + NPZ).
- ``eval_pdf_consistency``: ``eval`` and ``pdf`` equal ``eval_pdf``; ``sample``'s pdf equals
  ``pdf`` and its weight equals ``eval / pdf`` at the sampled directions.
- ``solid_angle_check``: sample-vs-pdf for sharp lobes: E[1/pdf] over samples falling in cones
  around the lobe equals the cones' solid angles.
- ``furnace``: the directional albedo (reflected fraction of a unit white irradiance) estimate.
- ``reciprocity``: f(wi, wo) = f(wo, wi) with Mitsuba's cosine factor taken out.
- ``finite_difference_check``: the AD gradient of a scalar built from ``eval`` against central
  differences, for any parameter that ``mi.traverse`` exposes (``"roughness.value"``,
  ``"base_color.data"``, ...).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

import materials  # noqa: F401  (first: picks libLLVM and the variant, registers the plugins)
import mitsuba as mi
import drjit as dr
from mitsuba.chi2 import ChiSquareTest, SphericalDomain


# ----------------------------------------------------------------------------- helpers

def with_changes(d: dict, change: dict) -> dict:
    """``d`` with the entries of ``change`` set, and those whose value is None removed (bad-input tests)."""
    d = dict(d)
    for key, value in change.items():
        if value is None:
            d.pop(key, None)
        else:
            d[key] = value
    return d


def as_bsdf(bsdf) -> mi.BSDF:
    """A loaded BSDF: dicts go through ``mi.load_dict``, BSDF objects pass as they are."""
    return mi.load_dict(bsdf) if isinstance(bsdf, dict) else bsdf


def direction(theta_deg: float, phi_deg: float = 0.0) -> np.ndarray:
    """Unit vector at polar angle ``theta_deg`` from the normal +z, azimuth ``phi_deg`` from +x."""
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


def hemisphere_directions(n: int, seed: int, min_cos: float = 0.05) -> np.ndarray:
    """``n`` random unit directions (n, 3) in the upper hemisphere with cos(theta) >= ``min_cos``."""
    rng = np.random.default_rng(seed)
    cos_t = rng.uniform(min_cos, 1.0, n)
    phi = rng.uniform(0.0, 2 * np.pi, n)
    sin_t = np.sqrt(1 - cos_t ** 2)
    return np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], axis=1)


def _vec3(v, n: int | None = None) -> mi.Vector3f:
    """A Vector3f from a (3,) or (n, 3) array; a (3,) array is broadcast to width ``n``."""
    a = np.asarray(v, dtype=np.float64)
    if a.ndim == 1:
        a = np.broadcast_to(a, (n or 1, 3))
    return mi.Vector3f(*(mi.Float(a[:, k].astype(np.float32)) for k in range(3)))


def make_si(wi, uv=(0.5, 0.5), n: int | None = None) -> mi.SurfaceInteraction3f:
    """A surface interaction at the origin of the plane z = 0 with local = world frame.

    ``wi``: (3,) or (n, 3) incident direction(s) (pointing away from the surface, normalised
    here); ``uv``: (2,) or (n, 2). ``n``: width when both are single values.
    """
    wi = np.asarray(wi, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64)
    width = n or max(wi.shape[0] if wi.ndim == 2 else 1, uv.shape[0] if uv.ndim == 2 else 1)
    wi = wi / np.linalg.norm(wi, axis=-1, keepdims=True)
    si = dr.zeros(mi.SurfaceInteraction3f, width)
    si.t = mi.Float(1.0)
    si.n = mi.Normal3f(0, 0, 1)
    si.sh_frame = mi.Frame3f(mi.Vector3f(1, 0, 0), mi.Vector3f(0, 1, 0), mi.Vector3f(0, 0, 1))
    si.dp_du = mi.Vector3f(1, 0, 0)
    si.dp_dv = mi.Vector3f(0, 1, 0)
    si.wi = _vec3(wi, width)
    uv = np.broadcast_to(uv, (width, 2)) if uv.ndim == 1 else uv
    si.uv = mi.Point2f(mi.Float(uv[:, 0].astype(np.float32)), mi.Float(uv[:, 1].astype(np.float32)))
    return si


def _np(x) -> np.ndarray:
    """Dr.Jit array -> numpy, RGB as (n, 3), scalars as (n,)."""
    a = np.array(x, dtype=np.float64)
    return a.T if a.ndim == 2 else a


def _rel_err(a, b, floor):
    return np.abs(a - b) / np.maximum(np.maximum(np.abs(a), np.abs(b)), floor)


# ----------------------------------------------------------------------------- chi-square

def chi2_check(bsdf, wi, tmp_path, uv=(0.5, 0.5), sample_count: int = 200_000, res: int = 51,
               ires: int = 32, significance: float = 0.01, test_count: int = 1, seed: int = 0,
               name: str = "chi2") -> float:
    """Chi-square test of ``sample``'s directions against ``pdf`` over the sphere; returns p.

    The histogram has ``res`` x ``2 res`` cells (theta x phi); ``ires`` pdf evaluations per cell
    side integrate the density. Samples whose weight is zero count as absorbed (like
    ``mitsuba.chi2.BSDFAdapter``). On failure ``<tmp_path>/<name>.png`` shows pdf, histogram
    and difference, and ``<name>.npz`` holds them. ``test_count`` applies Sidak's correction
    when a test runs several of these.

    Narrow lobes need a fine pdf quadrature: at grazing incidence a GGX lobe of alpha 0.09 is
    about 1 degree wide in azimuth, hence ``ires=32`` (pdf evaluations are cheap; samples are
    not). Keep a mirror lobe off the phi = +-pi seam of the histogram (e.g. ``phi_deg=10`` in
    ``direction``). Lobes much sharper than a cell (alpha < ~0.05) cannot be tested this way.
    """
    plugin = as_bsdf(bsdf)
    ctx = mi.BSDFContext()

    def sample_func(sample):
        si = make_si(wi, uv, n=dr.width(sample))
        bs, weight = plugin.sample(ctx, si, sample[0], mi.Point2f(sample[1], sample[2]))
        alive = (weight.x != 0) | (weight.y != 0) | (weight.z != 0)
        return bs.wo, dr.select(alive, 1.0, 0.0)

    def pdf_func(wo):
        si = make_si(wi, uv, n=dr.width(wo))
        return plugin.pdf(ctx, si, wo)

    test = ChiSquareTest(domain=SphericalDomain(), sample_func=sample_func, pdf_func=pdf_func,
                         sample_dim=3, sample_count=sample_count, res=res, ires=ires, seed=seed)
    ok = test.run(significance_level=significance, test_count=test_count, quiet=True)
    if not ok:
        path = _dump_chi2(test, Path(tmp_path), name)
        raise AssertionError(f"chi-square rejected sample() vs pdf() at wi={np.round(wi, 4).tolist()} "
                             f"(p = {test.p_value}); tables in {path}\n{test.messages}")
    return float(test.p_value[0] if hasattr(test.p_value, "__len__") else test.p_value)


def _dump_chi2(test: ChiSquareTest, folder: Path, name: str) -> Path:
    """Save the pdf and histogram of a chi-square test as NPZ and as a 3-panel PNG."""
    folder.mkdir(parents=True, exist_ok=True)
    shape = (int(test.res.y), int(test.res.x))
    pdf = np.array(test.pdf).reshape(shape)
    hist = np.array(test.histogram).reshape(shape)
    np.savez(folder / f"{name}.npz", pdf=pdf, histogram=hist)
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axs = plt.subplots(1, 3, figsize=(15, 4))
        lim = np.abs(hist - pdf).max() or 1.0
        for ax, img, title, kw in ((axs[0], pdf, "pdf (expected counts)", {}),
                                   (axs[1], hist, "histogram", {}),
                                   (axs[2], hist - pdf, "histogram - pdf",
                                    {"cmap": "coolwarm", "vmin": -lim, "vmax": lim})):
            plot = ax.imshow(img, interpolation="nearest", aspect="auto", **kw)
            ax.set_title(title)
            ax.set_xlabel("phi")
            ax.set_ylabel("theta")
            fig.colorbar(plot, ax=ax)
        fig.tight_layout()
        fig.savefig(folder / f"{name}.png")
        plt.close(fig)
        return folder / f"{name}.png"
    except Exception:  # matplotlib trouble must not hide the statistical failure
        return folder / f"{name}.npz"


# ----------------------------------------------------------------------------- consistency

def eval_pdf_consistency(bsdf, wi, n: int = 4096, seed: int = 1, uv=(0.5, 0.5), rtol: float = 1e-4,
                         weight_rtol: float = 1e-3) -> dict:
    """``eval``/``pdf`` against ``eval_pdf`` (random directions), and ``sample``'s outputs.

    1. At ``n`` uniformly random directions on the sphere: eval == eval_pdf[0], pdf == eval_pdf[1].
    2. At ``n`` sampled directions: bs.pdf == pdf(wo), weight == eval(wo) / pdf(wo) (cosine
       included, Mitsuba's convention), and every weight is finite and non-negative.
    Returns the largest relative errors found.
    """
    plugin = as_bsdf(bsdf)
    ctx = mi.BSDFContext()
    rng = np.random.default_rng(seed)
    # 1. Uniform directions on the whole sphere, below-horizon ones included (they must give 0).
    wo = rng.normal(size=(n, 3))
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    si = make_si(wi, uv, n=n)
    wo_v = _vec3(wo)
    f = _np(plugin.eval(ctx, si, wo_v))
    p = _np(plugin.pdf(ctx, si, wo_v))
    f2, p2 = plugin.eval_pdf(ctx, si, wo_v)
    f2, p2 = _np(f2), _np(p2)
    for label, arr in (("eval", f), ("pdf", p), ("eval_pdf.value", f2), ("eval_pdf.pdf", p2)):
        assert np.all(np.isfinite(arr)), f"{label} is not finite at wi={wi} ({np.sum(~np.isfinite(arr))} values)"
    err_f = float(np.max(_rel_err(f, f2, 1e-6)))
    err_p = float(np.max(_rel_err(p, p2, 1e-6)))
    assert err_f <= rtol, f"eval != eval_pdf[0] at wi={wi}: max rel. error {err_f:.3g} > {rtol}"
    assert err_p <= rtol, f"pdf != eval_pdf[1] at wi={wi}: max rel. error {err_p:.3g} > {rtol}"
    below = wo[:, 2] < -1e-4
    assert np.all(f[below] == 0) and np.all(p[below] == 0), \
        f"eval/pdf non-zero below the horizon at wi={wi} (a reflection-only BSDF must give 0)"
    # 2. Sampled directions.
    s1 = mi.Float(rng.random(n).astype(np.float32))
    s2 = mi.Point2f(mi.Float(rng.random(n).astype(np.float32)), mi.Float(rng.random(n).astype(np.float32)))
    bs, weight = plugin.sample(ctx, si, s1, s2)
    w = _np(weight)
    assert np.all(np.isfinite(w)) and np.all(w >= 0), f"sample weight not finite/non-negative at wi={wi}"
    bs_pdf = _np(bs.pdf)
    f_s, p_s = plugin.eval_pdf(ctx, si, bs.wo)
    f_s, p_s = _np(f_s), _np(p_s)
    ok = (bs_pdf > 1e-3) & (w.max(axis=1) > 0)
    err_bp = float(np.max(_rel_err(bs_pdf[ok], p_s[ok], 1e-6), initial=0))
    expected = f_s[ok] / p_s[ok, None]
    err_w = float(np.max(_rel_err(w[ok], expected, 1e-4), initial=0))
    assert err_bp <= weight_rtol, f"sample().pdf != pdf(wo) at wi={wi}: max rel. error {err_bp:.3g}"
    assert err_w <= weight_rtol, f"sample weight != eval/pdf at wi={wi}: max rel. error {err_w:.3g}"
    return {"eval": err_f, "pdf": err_p, "sample_pdf": err_bp, "sample_weight": err_w,
            "sampled": int(ok.sum())}


def solid_angle_check(bsdf, wi, axis=None, half_angles_deg=(0.25, 0.5, 1, 2, 5, 10, 30), n: int = 400_000,
                      seed: int = 5, uv=(0.5, 0.5), z_max: float = 4.5) -> dict:
    """Sampling-vs-pdf test that works for lobes of any sharpness (where chi-square's grid cannot).

    If ``sample`` draws wo with density q and ``pdf`` returns p, then for any region A,
    E_q[1_A(wo) / p(wo)] = integral over A of q / p = |A| (A's solid angle) exactly when q = p
    on A. A is each cone of the given half-angles around ``axis`` (default: the mirror
    direction of wi) that lies wholly above the horizon, and the whole upper hemisphere (2 pi).
    Each estimate must lie within ``z_max`` standard errors of |A|. Returns estimate / |A| per cone.
    """
    plugin = as_bsdf(bsdf)
    ctx = mi.BSDFContext()
    rng = np.random.default_rng(seed)
    wi = np.asarray(wi, dtype=np.float64) / np.linalg.norm(wi)
    axis = np.array([-wi[0], -wi[1], wi[2]]) if axis is None else np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    si = make_si(wi, uv, n=n)
    s1 = mi.Float(rng.random(n).astype(np.float32))
    s2 = mi.Point2f(mi.Float(rng.random(n).astype(np.float32)), mi.Float(rng.random(n).astype(np.float32)))
    bs, weight = plugin.sample(ctx, si, s1, s2)
    alive = _np(weight).max(axis=1) > 0
    wo = _np(bs.wo)
    p = _np(plugin.pdf(ctx, si, bs.wo))
    assert np.all(p[alive] > 0), f"sample() produced directions where pdf() is 0 at wi={wi.tolist()}"
    inv = np.where(alive, 1.0 / np.where(alive, p, 1.0), 0.0)
    # Angle to the axis from atan2(|wo x axis|, wo . axis): accurate for tiny cones in float32 data.
    angle = np.degrees(np.arctan2(np.linalg.norm(np.cross(wo, axis), axis=1), wo @ axis))
    out = {}
    regions = [(f"cone {a:g} deg", angle <= a, 2 * np.pi * (1 - np.cos(np.radians(a))))
               for a in half_angles_deg if np.degrees(np.arccos(np.clip(axis[2], -1, 1))) + a < 90]
    regions.append(("hemisphere", wo[:, 2] > 0, 2 * np.pi))
    for label, inside, area in regions:
        x = np.where(inside, inv, 0.0)
        mean, se = x.mean(), x.std() / np.sqrt(n)
        z = (mean - area) / max(se, 1e-12 * area)
        assert abs(z) <= z_max, (f"{label} around {np.round(axis, 4).tolist()} at wi={np.round(wi, 4).tolist()}: "
                                 f"E[1/pdf] = {mean:.6g} vs solid angle {area:.6g} ({z:+.1f} standard errors; "
                                 f"{int(inside.sum())} samples inside): sample() and pdf() disagree")
        out[label] = mean / area
    return out


def furnace(bsdf, wi, n: int = 200_000, seed: int = 2, uv=(0.5, 0.5), method: str = "sample") -> np.ndarray:
    """Directional albedo rho(wi) = integral of f(wi, wo) cos(theta_o) dwo, per RGB channel.

    ``method="sample"`` averages ``sample``'s weights (the BSDF's own importance sampling);
    ``method="uniform"`` integrates ``eval`` over uniform hemisphere directions (independent of
    ``sample``, noisier for sharp lobes). Returns a (3,) array; <= 1 for an energy-conserving BSDF.
    """
    plugin = as_bsdf(bsdf)
    ctx = mi.BSDFContext()
    rng = np.random.default_rng(seed)
    si = make_si(wi, uv, n=n)
    if method == "sample":
        s1 = mi.Float(rng.random(n).astype(np.float32))
        s2 = mi.Point2f(mi.Float(rng.random(n).astype(np.float32)), mi.Float(rng.random(n).astype(np.float32)))
        _, weight = plugin.sample(ctx, si, s1, s2)
        return _np(weight).mean(axis=0)
    if method == "uniform":
        u = rng.random((n, 2))
        cos_t, phi = u[:, 0], 2 * np.pi * u[:, 1]
        sin_t = np.sqrt(1 - cos_t ** 2)
        wo = np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], axis=1)
        f = _np(plugin.eval(ctx, si, _vec3(wo)))
        return f.mean(axis=0) * 2 * np.pi  # pdf of uniform hemisphere directions is 1 / (2 pi)
    raise ValueError(f"`method` must be 'sample' or 'uniform', got {method!r}")


def reciprocity(bsdf, n: int = 2048, seed: int = 3, uv=(0.5, 0.5), rtol: float = 1e-4) -> float:
    """f(wi, wo) == f(wo, wi) at random pairs of upper-hemisphere directions; returns max rel. error.

    Mitsuba's ``eval`` returns f * cos(theta_o); the cosines are divided out before comparing.
    """
    plugin = as_bsdf(bsdf)
    ctx = mi.BSDFContext()
    a = hemisphere_directions(n, seed)
    b = hemisphere_directions(n, seed + 100)
    f_ab = _np(plugin.eval(ctx, make_si(a, uv, n=n), _vec3(b))) / b[:, 2:3]
    f_ba = _np(plugin.eval(ctx, make_si(b, uv, n=n), _vec3(a))) / a[:, 2:3]
    err = _rel_err(f_ab, f_ba, 1e-5)
    worst = int(np.argmax(err.max(axis=1)))
    assert err.max() <= rtol, (f"reciprocity broken: f(wi, wo) = {f_ab[worst]} but f(wo, wi) = {f_ba[worst]} "
                               f"at wi={a[worst]}, wo={b[worst]} (rel. error {err.max():.3g})")
    return float(err.max())


# ----------------------------------------------------------------------------- gradients

def _assign(params, key, template, flat: np.ndarray):
    """Write the flat float array ``flat`` back into ``params[key]`` with the original Dr.Jit type."""
    kind = type(template)
    shape = np.array(template).shape
    if isinstance(template, mi.TensorXf):
        params[key] = mi.TensorXf(flat.reshape(shape).astype(np.float32))
    else:
        params[key] = kind(flat.reshape(shape).astype(np.float32))
    params.update()


def finite_difference_check(bsdf, param_key: str, n_dirs: int = 64, seed: int = 4, probes: int = 3,
                            eps: float = 1e-3, rtol: float = 0.03, atol: float = 1e-4,
                            uv=None, wi=None, wo=None) -> dict:
    """The AD gradient of L = sum_k c . eval(wi_k, wo_k, uv_k) w.r.t. ``param_key`` vs central differences.

    ``param_key`` is a key of ``mi.traverse(bsdf)`` (e.g. ``"roughness.value"``,
    ``"base_color.data"``). Directions (``n_dirs`` random pairs, or ``wi``/``wo`` given as
    (n, 3)) and uvs (random, or ``uv`` (n, 2)) are fixed; ``c`` weighs the RGB channels
    differently (0.7, 1.0, 1.3) so that per-channel errors show. The ``probes`` entries of the
    parameter with the largest gradients are perturbed by +-``eps`` and must match to
    ``rtol`` (relative) + ``atol`` (absolute). Returns the AD and FD values compared.
    """
    plugin = as_bsdf(bsdf)
    ctx = mi.BSDFContext()
    rng = np.random.default_rng(seed)
    wi = hemisphere_directions(n_dirs, seed + 10, min_cos=0.15) if wi is None else np.asarray(wi)
    wo = hemisphere_directions(n_dirs, seed + 20, min_cos=0.15) if wo is None else np.asarray(wo)
    uv = rng.random((len(wi), 2)) if uv is None else np.asarray(uv)
    params = mi.traverse(plugin)
    assert param_key in params, f"{param_key!r} is not a traversed parameter: {list(params.keys())}"
    flags = params.properties[param_key][3]
    assert not flags & int(mi.ParamFlags.NonDifferentiable), f"{param_key!r} is declared NonDifferentiable"
    channel_w = mi.Color3f(0.7, 1.0, 1.3)

    def loss(ad: bool):
        si = make_si(wi, uv)
        value = plugin.eval(ctx, si, _vec3(wo))
        if ad:
            return dr.sum(dr.sum(value * channel_w))
        # Finite differences sum in float64 so that float32 round-off does not swamp them.
        return float(np.sum(_np(value) * np.array([0.7, 1.0, 1.3])))

    original = params[param_key]
    base = np.array(original, dtype=np.float64).ravel().copy()
    # AD gradient.
    value = type(original)(original) if not isinstance(original, mi.TensorXf) else mi.TensorXf(original)
    dr.enable_grad(value)
    params[param_key] = value
    params.update()
    out = loss(True)
    dr.backward(out)
    grad = np.array(dr.grad(value), dtype=np.float64).ravel()
    assert np.all(np.isfinite(grad)), f"gradient w.r.t. {param_key!r} is not finite"
    # Central differences on the entries with the largest gradients.
    order = np.argsort(-np.abs(grad))[:probes]
    ad, fd = [], []
    for i in order:
        vals = []
        for sign in (+1, -1):
            flat = base.copy()
            flat[i] += sign * eps
            _assign(params, param_key, original, flat)
            vals.append(loss(False))
        ad.append(float(grad[i]))
        fd.append((vals[0] - vals[1]) / (2 * eps))
    _assign(params, param_key, original, base)
    ad, fd = np.array(ad), np.array(fd)
    assert np.any(np.abs(fd) > atol), f"loss does not depend on {param_key!r} (FD {fd}): a vacuous check"
    bad = np.abs(ad - fd) > atol + rtol * np.abs(fd)
    assert not bad.any(), (f"d L / d {param_key}: AD {ad} vs central differences {fd} at entries {order.tolist()} "
                           f"(eps={eps}, rtol={rtol}, atol={atol})")
    return {"entries": order.tolist(), "ad": ad.tolist(), "fd": fd.tolist()}


# ----------------------------------------------------------------------------- small test renders

def _film(res: int) -> dict:
    return {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}}


def looking_down_sensor(res: int, spp: int) -> dict:
    """An orthographic camera at z = 2 looking down -z at the central half of the [-1, 1]² plane."""
    return {"type": "orthographic",
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 2], target=[0, 0, 0], up=[0, 1, 0])
            @ mi.ScalarTransform4f().scale([0.5, 0.5, 1]),
            "film": _film(res), "sampler": {"type": "independent", "sample_count": spp}}


def front_sensor(res: int = 16, spp: int = 4) -> dict:
    """A 40° perspective camera at z = 4 looking at the origin (a unit sphere fills half the frame)."""
    return {"type": "perspective", "fov": 40,
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": res, "height": res},
            "sampler": {"type": "independent", "sample_count": spp}}
