"""Every texel's uncertainty, and the simplest model the views support (fitting/uncertainty.py, fitting/select.py)."""
import json

import numpy as np
import pytest

import materials  # noqa: F401

from fit_fixtures import make_config, sphere_scene, stripes
from fitting import config_from_dict, fit
from fitting.uncertainty import SIGMA_TERMS
from scenes.images import bitmap_texture, read_image


def _map_config(truth, **options):
    return make_config(sphere_scene(truth), ["roughness"], res=24, views=4, iterations=40, spp=8,
                       start_resolution=8, max_resolution=8, lr=0.1, **options)


def test_the_uncertainty_of_a_constant_fit_agrees_with_its_spread_over_seeds():
    """Six seeds (targets, views' noise and steps all change): the median sigma is within a factor of two of the
    answers' RMS distance to the truth, and most answers lie within two sigma of it."""
    answers, sigmas = [], []
    for seed in range(3, 9):
        result = fit(make_config(sphere_scene(0.3), ["roughness"], res=24, views=4, iterations=60, spp=4,
                                 init={"roughness": 0.6}, seed=seed))
        answers.append(float(result.maps["roughness"].ravel()[0]))
        sigmas.append(result.report["params"]["roughness"]["sigma_median"])
    answers, sigmas = np.array(answers), np.array(sigmas)
    spread = float(np.sqrt(np.mean((answers - 0.3) ** 2)))
    ratio = float(np.median(sigmas)) / spread
    assert 0.5 <= ratio <= 2.0, (answers, sigmas, spread)
    assert np.mean(np.abs(answers - 0.3) <= 2 * sigmas) >= 0.8, (answers, sigmas)


def test_a_constant_truth_comes_out_as_a_constant_and_a_detailed_one_as_a_map():
    constant = fit(_map_config(np.full((16, 16), 0.3, np.float32)))
    p = constant.report["params"]["roughness"]
    assert p["model"] == "constant", p["evidence"]
    assert np.ptp(constant.maps["roughness"]) == 0 and p["rmse_seen"] < 0.02
    detailed = fit(_map_config(stripes()))
    p = detailed.report["params"]["roughness"]
    assert p["model"] == "map", p["evidence"]
    assert p["rmse_seen"] < 0.6 * p["rmse_initial"]


def test_a_parameter_the_lighting_cannot_reveal_is_held_at_its_start_with_a_large_sigma(tmp_path):
    """Roughness of a white, energy-conserving dielectric under a uniform white sky: every roughness renders
    alike (a furnace), so the honest answer is the start, a sigma as wide as the range, and a warning."""
    scene = {"ball": {"type": "sphere", "bsdf": {
        "type": "gltf_pbr", "base_color": {"type": "rgb", "value": [1.0, 1.0, 1.0]}, "metallic": 0.0,
        "layering": "energy_conserving", "roughness": bitmap_texture(stripes()[..., None], "linear", 1)}}}
    config = config_from_dict({
        "scene": {"scene_dict": scene, "lights": [{"type": "constant"}], "max_depth": 2},
        "target": {"views": 4, "resolution": 24, "spp": 32, "held_out": 1, "elevation": [0, 40]},
        "fit": {"params": ["roughness"], "iterations": 40, "spp": 8, "views_per_step": 2, "progress": False,
                "seed": 3, "start_resolution": 8, "max_resolution": 8}})
    out = tmp_path / "out"
    result = fit(config, out)
    p = result.report["params"]["roughness"]
    assert p["model"] == "held" and np.allclose(result.maps["roughness"], 0.5)
    assert p["rmse_seen"] <= p["rmse_initial"] + 1e-9, "no harm: not above the start"
    assert p["identifiable_fraction"] == 0.0
    assert any(w.startswith("roughness: 0 % of seen texels identifiable") for w in result.report["warnings"])
    assert p["unidentifiable_by"] == {"information": 1.0}, "held: the views left it at the prior"
    sigma = read_image(out / "uncertainty" / "roughness.exr", "linear")
    answer = read_image(out / "maps" / "roughness.exr", "linear")
    assert sigma.shape[:2] == answer.shape[:2], "sigma on the same grid as the map"
    assert np.allclose(sigma[..., 0], 1 / np.sqrt(12), rtol=1e-3), "the prior's spread: nothing was learnt"
    report = json.loads((out / "report.json").read_text())
    assert report["warnings"] == result.report["warnings"]


def test_a_detailed_maps_sigma_is_calibrated_on_its_seen_texels():
    """Synthetic truth known: most seen texels lie within two sigma of it (the report's calibration).

    Measured here: 0.93 (0.81 when first written, the misses on the stripes' edge, where a 16² bilinear map cannot
    follow the truth's step; the analysis has gained terms since)."""
    result = fit(make_config(sphere_scene(stripes()), ["roughness"], res=32, views=6, iterations=150, spp=4,
                             start_resolution=8, max_resolution=16))
    p = result.report["params"]["roughness"]
    assert p["model"] == "map"
    assert p["calibration"] >= 0.75, p
    assert 0 < p["identifiable_fraction"] <= 1 and p["rmse_identifiable"] <= p["rmse_seen"] + 1e-9
    # Every seen texel that is not identifiable is put down to one term of its variance.
    assert set(p["unidentifiable_by"]) <= set(SIGMA_TERMS), p
    assert sum(p["unidentifiable_by"].values()) == pytest.approx(1.0 - p["identifiable_fraction"])
    # The pixels that see the map are noisier than the mean pixel of the views (measured: 2.5 times, weighted by
    # how much of the map each sees): the sigma takes their noise, not the mean's.
    assert p["noise_factor"] > 1.5, p


def test_a_height_map_is_judged_as_a_map_or_held_never_as_a_constant():
    """A height is seen only through its differences: its candidates are the fitted relief and the flat start,
    and the analysis runs through (no warning that it failed)."""
    scene = sphere_scene(0.4)
    scene["ball"]["bsdf"] = {"type": "bump", "height": bitmap_texture(stripes()[..., None], "linear", 1),
                             "bsdf": scene["ball"]["bsdf"]}
    result = fit(make_config(scene, ["height"], res=24, views=4, iterations=20, spp=4, start_resolution=8,
                             max_resolution=8))
    p = result.report["params"]["height"]
    assert p["model"] in ("map", "held") and "constant" not in p["evidence"], p
    assert not any("failed" in w for w in result.report["warnings"]), result.report["warnings"]
    assert "sigma_median" in p


def test_coupled_parameters_widen_each_others_sigma_by_their_block():
    """A cell's block couples a material's maps: two parameters that trade against each other (a metal and a
    dielectric whose colour absorbs the difference render alike) each have a marginal variance above their
    variance given the other, by 1 / (1 - rho²); independent ones keep their own."""
    from fitting.uncertainty import JOINT_INFLATION, inflation_from_blocks

    rho = 0.9
    coupled = np.array([[1.0, rho], [rho, 1.0]]) * 1e6
    independent = np.diag([1e6, 4e6])
    factors = inflation_from_blocks(np.stack([coupled, independent]), np.array([1e-3, 1e-3]))
    np.testing.assert_allclose(factors[0], 1.0 / (1.0 - rho ** 2), rtol=1e-6)
    np.testing.assert_allclose(factors[1], 1.0, rtol=1e-6)
    # A direction the views cannot see at all is capped (a noisy block must not blow a sigma past its range:
    # the sigma is capped at the prior's spread anyway), and an indefinite estimate is floored, not inverted.
    flat = np.array([[1.0, 1.0], [1.0, 1.0]]) * 1e6
    indefinite = np.array([[1.0, 2.0], [2.0, 1.0]]) * 1e6
    factors = inflation_from_blocks(np.stack([flat, indefinite]), np.array([1e-3, 1e-3]))
    assert np.all(factors == JOINT_INFLATION) and np.all(np.isfinite(factors))


def _probe_blocks(correlation: float, noise: float, grid=(24, 24), samples: int = 32, seed: int = 0):
    """Coupling blocks as the analysis sums them: per cell, ``samples`` products of two estimates of a probe's
    gradient (the same signal ``u`` with independent noise ``noise`` times its scale each), and their squares."""
    rng = np.random.default_rng(seed)
    scale = np.array([1.0, 0.3, 3.0])
    truth = np.eye(3)
    truth[0, 2] = truth[2, 0] = correlation
    root = np.linalg.cholesky(truth * np.outer(scale, scale))
    cells = grid[0] * grid[1]
    blocks, squares = np.zeros((cells, 3, 3)), np.zeros((cells, 3, 3))
    for _ in range(samples):
        u = rng.normal(size=(cells, 3)) @ root.T
        a, b = (u + noise * scale * rng.normal(size=(cells, 3)) for _ in range(2))
        product = 0.5 * (a[:, :, None] * b[:, None, :] + b[:, :, None] * a[:, None, :]) / samples
        blocks += product
        squares += product * product
    return blocks, squares, truth


def test_a_blocks_noise_does_not_read_as_coupling_once_pooled_and_kept_by_its_significance():
    """The product of two noisy gradient estimates is unbiased, but ``[H⁻¹]_aa · H_aa`` of a noisy block is not:
    noise in its off-diagonal terms reads as coupling. Uncoupled parameters whose probes' noise is 3x their signal
    get the cap from the raw blocks; pooled and kept by significance, about 1. A true coupling survives."""
    from fitting.uncertainty import JOINT_INFLATION, inflation_from_blocks, significant_block

    grid, prior = (24, 24), np.full(3, 1e-3)
    blocks, squares, _ = _probe_blocks(0.0, 3.0, grid)
    raw = np.median(inflation_from_blocks(blocks, prior), axis=0)
    kept = np.median(inflation_from_blocks(significant_block(blocks, squares, 32, grid), prior), axis=0)
    assert np.all(raw > 0.5 * JOINT_INFLATION)
    assert np.all(kept < 1.3)
    blocks, squares, truth = _probe_blocks(0.9, 1.0, grid, seed=1)
    expected = np.diag(np.linalg.inv(truth)) * np.diag(truth)  # 5.26, 1, 5.26
    kept = np.median(inflation_from_blocks(significant_block(blocks, squares, 32, grid), prior), axis=0)
    np.testing.assert_allclose(kept, expected, rtol=0.15)
    # Uncoupled and noiseless: nothing to take out, and nothing invented.
    blocks, squares, _ = _probe_blocks(0.0, 0.0, grid, seed=2)
    kept = inflation_from_blocks(significant_block(blocks, squares, 32, grid), prior)
    assert np.median(kept) < 1.05


def test_a_parameter_that_trades_against_another_gets_a_warning_line():
    from types import SimpleNamespace

    from fitting.uncertainty import COUPLING_WARNING, warning_for

    fp = SimpleNamespace(name="metallic")
    assert warning_for(fp, {"identifiable_fraction": 0.9, "coupling_inflation_median": 1.2}) is None
    line = warning_for(fp, {"identifiable_fraction": 0.9, "coupling_inflation_median": COUPLING_WARNING + 1.9})
    assert line.startswith("metallic: trades against") and "5.9" in line
    assert "identifiable" in warning_for(fp, {"identifiable_fraction": 0.2, "coupling_inflation_median": 9.0})


def test_a_tiles_marginal_variance_is_its_equicorrelated_blocks_inverse():
    """The 2 x 2 tile's closed form against the inverse of its 4 x 4 block, ``h ((1 - rho) I + rho 11ᵀ) + p I``:
    at rho = 0 a texel's own ``1 / (h + p)``; as rho -> 1, three quarters of ``1 / (h (1 - rho) + p)``."""
    from fitting.uncertainty import tile_marginal_variance

    for h, rho, p in ((1e4, 0.0, 12.0), (1e4, 0.5, 12.0), (3e2, 0.95, 12.0), (50.0, 0.999, 3.0)):
        block = h * ((1.0 - rho) * np.eye(4) + rho * np.ones((4, 4))) + p * np.eye(4)
        np.testing.assert_allclose(tile_marginal_variance(np.array(h), np.array(rho), p),
                                   np.linalg.inv(block)[0, 0], rtol=1e-9)
    assert tile_marginal_variance(np.array(1e4), np.array(0.0), 12.0) == pytest.approx(1.0 / (1e4 + 12.0))
    # Texels pinned only through their sum: three quarters of the prior's variance once h (1 - rho) << p.
    assert tile_marginal_variance(np.array(1e4), np.array(0.999), 12.0) > 0.7 * 0.75 / (10.0 + 12.0)
    assert tile_marginal_variance(np.array(1e4), np.array(0.999), 12.0) > 300 / (1e4 + 12.0)


def test_the_neighbour_correlation_reads_the_tiles_curvature_against_its_texels():
    """A tile whose summed move has (1 + 3 rho) times its texels' own curvature reads rho, pooled over its
    neighbours; a map of independent texels reads 0; an odd edge and a zero curvature stay finite."""
    from fitting.uncertainty import neighbour_correlation, tile_sums

    texel = np.full((6, 7, 1), 2.0)
    for rho in (0.0, 0.3, 0.9):
        tiles = (1.0 + 3.0 * rho) * tile_sums(texel)
        got = neighbour_correlation(tiles, texel)
        assert got.shape == texel.shape
        np.testing.assert_allclose(got[:6, :6], rho, atol=1e-9)
    # Half the map coupled, half not: pooling blends only the tiles beside the border.
    tiles = tile_sums(texel)
    tiles[:, :2] *= 1.0 + 3.0 * 0.8
    got = neighbour_correlation(tiles, texel)
    assert got[0, 0, 0] == pytest.approx(0.8) and got[0, 6, 0] == pytest.approx(0.0)
    assert np.all(np.isfinite(neighbour_correlation(np.zeros((3, 4, 1)), np.zeros((6, 7, 1)))))
    np.testing.assert_allclose(tile_sums(np.arange(6.0).reshape(2, 3, 1))[..., 0], [[0 + 1 + 3 + 4, 2 + 5]])


def test_a_pooled_curvature_keeps_a_texel_the_probes_understate_from_reading_as_far_off():
    """The Gauss-Newton step's square divides by the curvature's square: over one texel's estimate (a mean of 24
    noisy probe products) it overstates a true step, over the mean of its 3 x 3 neighbours much less. Pooling keeps a
    constant curvature, reads only the texels that exist at the map's edges, and takes a negative estimate as none."""
    from fitting.uncertainty import pooled_curvature

    rng = np.random.default_rng(11)
    true_h, true_step = 4.0, 0.05
    # Each texel's curvature: the mean of 24 products of two noisy estimates of the same derivative sum.
    signal = rng.normal(0.0, np.sqrt(true_h), (24, 32, 32, 1))
    noisy = np.mean((signal + rng.normal(0.0, 1.0, signal.shape)) * (signal + rng.normal(0.0, 1.0, signal.shape)),
                    axis=0)
    step2 = (true_step * true_h) ** 2  # the squared gradient (its pairwise product's mean)
    own = np.median(step2 / np.maximum(pooled_curvature(noisy, 0), 1e-30) ** 2)
    pooled = np.median(step2 / np.maximum(pooled_curvature(noisy, 1), 1e-30) ** 2)
    over = np.mean(step2 / np.maximum(pooled_curvature(noisy, 0), 1e-30) ** 2 > (2 * true_step) ** 2)
    over_pooled = np.mean(step2 / np.maximum(pooled_curvature(noisy, 1), 1e-30) ** 2 > (2 * true_step) ** 2)
    assert abs(np.sqrt(pooled) / true_step - 1) < 0.1 and over_pooled < 0.01, (pooled, over_pooled)
    assert over > 5 * max(over_pooled, 1e-3), (over, over_pooled)  # the per-texel ones often read twice the step
    assert own > 0 and np.isfinite(own)
    np.testing.assert_allclose(pooled_curvature(np.full((5, 6, 1), 3.0), 1), 3.0)
    edge = np.zeros((4, 4, 1))
    edge[0, 0] = 9.0
    assert pooled_curvature(edge, 1)[0, 0, 0] == pytest.approx(9.0 / 4) and pooled_curvature(edge, 1)[2, 2, 0] == 0.0
    assert pooled_curvature(np.full((3, 3, 1), -1.0), 1).max() == 0.0


def test_texels_finer_than_the_views_read_their_tiles_correlation_and_a_wide_sigma():
    """A 64² map on a sphere a dozen pixels wide: a pixel's footprint spans several texels, so the views pin
    more of a tile's sum than of its texels (rho well above 0, sigma most of the prior's). A 4² map seen at
    48²: each texel covers many pixels, and its tiles' texels are pinned one by one (rho near 0)."""
    from fitting.problem import Problem
    from fitting.uncertainty import texel_uncertainty

    rho, sigma = {}, {}
    for n, res in ((64, 12), (4, 48)):
        problem = Problem.build(make_config(sphere_scene(stripes(n)), ["roughness"], res=res, views=4, spp=4,
                                            start_resolution=n, max_resolution=n))
        fp = problem.fitted[0]
        found = texel_uncertainty(problem, {fp.key: problem.start_value(fp)}, probes=4, spp=4, seed=1)
        seen = np.isfinite(found.sigma[fp.key]) & (found.sigma[fp.key] < 0.28)
        rho[n] = float(np.median(found.correlation[fp.key][seen]))
        sigma[n] = float(np.median(found.sigma[fp.key][seen]))
    # Measured (seeds fixed): rho 0.47 against 0.00, sigma 0.25 (of the prior's 0.29) against 0.16 (0.11 with one
    # noise for every pixel: the residuals at this start lie on the sphere, not on the background).
    assert rho[64] > 0.3 and rho[4] < 0.1, rho
    prior = 1.0 / np.sqrt(12.0)
    assert sigma[64] > 0.8 * prior and sigma[4] < 0.6 * prior, sigma


def test_a_constant_that_trades_against_its_materials_map_is_widened_by_their_whole_block():
    """Metallic as one value, the base colour a map, on one material: they form one group, their block's factor
    (>= 1; how large depends on how alike a greyer metal and a dielectric whose colour absorbs the difference
    render: 1.09 here, at metallic 0.5 and roughness 0.4, where the highlight tells them apart) multiplies the
    constant's variance from the information alone."""
    from fit_fixtures import colour_sphere_scene
    from fitting.problem import Problem
    from fitting.uncertainty import material_groups, texel_uncertainty

    scene = colour_sphere_scene()
    scene["ball"]["bsdf"]["metallic"] = 0.3
    problem = Problem.build(make_config(scene, ["base_color", "metallic"], res=16, views=4, spp=4,
                                        start_resolution=8, max_resolution=8))
    assert [[fp.name for fp in group] for group in material_groups(problem)] == [["base_color", "metallic"]]
    answers = {fp.key: problem.start_value(fp) for fp in problem.fitted}
    found = texel_uncertainty(problem, answers, probes=4, spp=4, seed=2)
    metallic = next(fp for fp in problem.fitted if fp.name == "metallic")
    factor = float(found.whole_inflation[metallic.key][0])
    assert 1.0 <= factor <= 25.0 and set(found.whole_inflation) == {fp.key for fp in problem.fitted}, factor
    # The base colour scaled is a way to trade too (``WholeTrades``): the larger factor widens the metallic's sigma.
    relative = float(found.relative_inflation[metallic.key][0])
    assert relative >= 1.0 and set(found.relative_inflation) == {fp.key for fp in problem.fitted}
    # And with each texel of the base colour, one at a time (``texel_coupling``): the largest of the three widens it.
    texel = float(found.texel_inflation[metallic.key][0])
    assert texel >= 1.0 and set(found.texel_inflation) == {metallic.key}, "only a constant beside a map"
    assert found.constant_sigma[metallic.key][0] >= 0.99 * min(np.sqrt(max(factor, relative, texel)) *
                                                               found.constant_information[metallic.key][0],
                                                               1.0 / np.sqrt(12.0))


def test_a_constants_trades_with_each_texel_give_the_exact_marginal_where_the_texels_see_pixels_of_their_own():
    """A linear model: one value ``d`` seen by every pixel, and a map whose texels each see pixels of their own
    (so the map's curvature is diagonal and the Schur complement with each texel's variance is exact). The factor of
    ``texel_coupling`` is the exact marginal variance of ``d`` over its variance given the texels; cross-curvature
    estimates of independent noise about zero leave it at 1 (their squares from products), and a trade the views
    cannot break is capped."""
    from fitting.uncertainty import JOINT_INFLATION, texel_coupling

    rng = np.random.default_rng(4)
    texels, per = 24, 6
    a = rng.uniform(0.5, 1.5, texels * per)  # d's derivative in each pixel
    b = rng.uniform(0.2, 1.0, texels * per)  # each pixel's texel's derivative
    J = np.zeros((texels * per, 1 + texels))
    J[:, 0] = a
    for i in range(texels):
        J[i * per:(i + 1) * per, 1 + i] = b[i * per:(i + 1) * per]
    prior = np.full(1 + texels, 12.0)
    H = J.T @ J
    exact = np.linalg.inv(H + np.diag(prior))[0, 0] * (H[0, 0] + prior[0])
    cross = H[0, 1:].reshape(4, 6, 1)
    variance = (1.0 / (np.diag(H)[1:] + prior[1:])).reshape(4, 6, 1)
    found = texel_coupling(H[0, 0], prior[0], [{"m": cross}, {"m": cross}], {"m": variance})
    assert exact > 1.1 and found == pytest.approx(exact, rel=1e-9), (found, exact)
    noise = [{"m": rng.normal(0.0, 1.0, (4, 6, 1))} for _ in range(2)]
    assert texel_coupling(H[0, 0], prior[0], noise, {"m": variance}) < 1.05
    assert texel_coupling(1.0, 0.0, [{"m": cross}, {"m": cross}], {"m": np.ones((4, 6, 1))}) == JOINT_INFLATION


def test_a_constant_whose_darkening_the_base_colour_scaled_gives_back_is_widened_by_that_trade():
    """A metallic value darkens each texel's diffuse by a share of its own base colour: the base colour scaled up by
    the same share gives it back, and only the highlight tells them apart. Where the base colour varies, moving its
    texels all alike does not give it back, so the wholes' block alone misses the trade; the scaled direction
    (``WholeTrades``, from tangent images) catches it, as much as the exact marginal variance says."""
    from types import SimpleNamespace

    from fitting.uncertainty import WholeTrades

    rng = np.random.default_rng(0)
    unit = SimpleNamespace(lo=0.0, hi=1.0)
    metallic = SimpleNamespace(key="metallic", channels=1, kind="constant", mapping=unit)
    colour = SimpleNamespace(key="colour", channels=1, kind="map", mapping=unit)
    texels = np.where(np.arange(64) < 32, 0.2, 0.8).reshape(8, 8, 1)  # two colours side by side
    pixel_texel = rng.integers(0, 64, size=4000)
    highlight = 0.3 * rng.gamma(0.3, 1.0, size=4000)  # a view-dependent specular share, sparse
    m, c = 0.3, texels.ravel()[pixel_texel]
    # Image derivatives of I = (1 - m) c + m h along each direction (one view; both renders alike: no noise).
    d_metallic = -c + highlight
    d_colour_value = np.full(4000, 1.0 - m)
    d_colour_scale = (1.0 - m) * c
    values = {("metallic", 0): [d_metallic] * 2, ("colour", 0): [d_colour_value] * 2}
    scales = {("colour", 0): [d_colour_scale] * 2}
    trade = WholeTrades([metallic, colour], {"metallic": np.array([m]), "colour": texels})
    trade.add(values, scales)
    noise = 1e-3
    factor = trade.factors(noise)["metallic"][0]
    # The exact marginal against the value and the scale of the colour, with the same priors.
    directions = np.stack([d_metallic, d_colour_value, d_colour_scale])
    h = directions @ directions.T / noise + np.diag([12.0, 12.0, 12.0 * float(np.sum(texels ** 2))])
    exact = np.linalg.inv(h)[0, 0] * h[0, 0]
    np.testing.assert_allclose(factor, min(exact, 25.0), rtol=1e-6)
    # Against the value alone, the trade is much smaller: the scaled direction is what carries it.
    alone = directions[:2] @ directions[:2].T / noise + np.diag([12.0, 12.0])
    assert np.linalg.inv(alone)[0, 0] * alone[0, 0] < 0.5 * exact and exact > 5.0  # 2.5 against 11.1
    # The colour map's own scaled direction is not a freedom of its own one value.
    assert trade.factors(noise)["colour"][0] == pytest.approx(
        np.linalg.inv(alone)[1, 1] * alone[1, 1], rel=1e-6)


def test_pixel_noise_recovers_a_variance_that_changes_across_the_image():
    """Three renders' residuals about a fixed difference ``d``: the estimate is ``d²`` plus the target's
    variance, without the renders' own noise, tile by tile (a bright half four times as noisy as a dark one)."""
    from fitting.uncertainty import pixel_noise

    rng = np.random.default_rng(3)
    h, w = 32, 48
    target_sd = np.where(np.arange(w)[None, :, None] < w // 2, 0.1, 0.2) * np.ones((h, w, 3))
    target_noise = rng.normal(0.0, 1.0, (h, w, 3)) * target_sd
    difference = 0.05
    residuals = [difference - target_noise + rng.normal(0.0, 0.3, (h, w, 3)) for _ in range(3)]
    got = pixel_noise(residuals, tile=8)
    assert got.shape == (h, w, 3) and np.all(got >= 0)
    dark, bright = got[:, : w // 2].mean(), got[:, w // 2:].mean()
    # Expected d² + sd²: 0.0125 and 0.0425; the renders' variance (0.09) taken out.
    assert dark == pytest.approx(0.0125, rel=0.3) and bright == pytest.approx(0.0425, rel=0.2), (dark, bright)


def test_heteroscedastic_factor_is_the_noise_a_texel_sees_against_the_mean_pixels():
    """A texel seen only through pixels of twice the mean noise variance gets a factor of 2; one seen through
    quiet pixels keeps 1 (the floor: the factor only widens); a texel nothing sees keeps 1; never above the cap."""
    from fitting.uncertainty import NOISE_FACTOR_RANGE, heteroscedastic_factor

    curvature = np.ones((6, 6, 1))
    noise = 0.01
    factor = heteroscedastic_factor(curvature * 2 * noise, curvature, noise)
    np.testing.assert_allclose(factor, 2.0)
    lo, hi = NOISE_FACTOR_RANGE
    factor = heteroscedastic_factor(curvature * 0.5 * noise, curvature, noise)
    np.testing.assert_allclose(factor, max(0.5, lo))
    # A border between noisy and quiet pixels: pooled over 3 x 3, the factor steps within one texel of it.
    weighted = curvature * noise * np.where(np.arange(6)[None, :, None] < 3, 4.0, 1.0)
    factor = heteroscedastic_factor(weighted, curvature, noise)
    np.testing.assert_allclose(factor[:, 0], 4.0)
    np.testing.assert_allclose(factor[1:-1, 2], 3.0)  # two of its three columns noisy
    np.testing.assert_allclose(factor[:, 5], 1.0)
    assert np.all(heteroscedastic_factor(np.zeros((6, 6, 1)), np.zeros((6, 6, 1)), noise) == 1.0)
    np.testing.assert_allclose(heteroscedastic_factor(curvature * 1e3 * noise, curvature, noise), hi)
    np.testing.assert_allclose(heteroscedastic_factor(-curvature * noise, curvature, noise), lo)


def test_the_reported_noise_factor_is_the_whole_ratio_unclipped_and_none_where_its_sums_come_out_negative():
    """``report.json``'s ``noise_factor``: the ratio over the whole parameter as measured (3 here, past no clip),
    not the texels' clipped factors; a negative estimate is no ratio at all (None, and the report says why)."""
    from fitting.optimize import NOISE_FACTOR_UNMEASURED
    from fitting.uncertainty import whole_noise_factor

    curvature = np.ones((4, 4, 1))
    assert whole_noise_factor(curvature * 0.03, curvature, 0.01) == pytest.approx(3.0)
    assert whole_noise_factor(curvature * 0.002, curvature, 0.01) == pytest.approx(0.2)
    weighted = np.full((4, 4, 1), 0.01)
    weighted[0, 0] = -1.0  # one noisy product outweighs the rest
    assert whole_noise_factor(weighted, curvature, 0.01) is None
    assert "negative" in NOISE_FACTOR_UNMEASURED


def test_the_report_says_which_term_keeps_texels_unidentifiable():
    """Each seen texel that is not identifiable is put down to the largest term of its variance: here the views'
    information leaves a quarter wide, the candidates not told apart another quarter; unseen texels count for
    nothing, and the shares add up to one less the identifiable fraction."""
    from types import SimpleNamespace

    from fitting.uncertainty import summarise

    coverage = np.ones((8, 8))
    coverage[:, 6:] = 0  # unseen: wide, but not counted
    fp = SimpleNamespace(mapping=SimpleNamespace(lo=0.0, hi=1.0), metric_shape=(8, 8), kind="map", channels=1,
                         metric_coverage=coverage, truth=None, offset_invariant=False)
    information = np.full((8, 8, 1), 0.01 ** 2)
    information[:2] = 0.2 ** 2
    ambiguity = np.zeros((8, 8, 1))
    ambiguity[2:4] = 0.15 ** 2
    ambiguity[:, 6:] = 0.25 ** 2
    sigma = np.sqrt(information + ambiguity)
    out = summarise(None, fp, np.full((8, 8, 1), 0.5), sigma, {"information": information, "ambiguity": ambiguity})
    seen = 8 * 6
    assert out["identifiable_fraction"] == pytest.approx(4 * 6 / seen)
    assert out["unidentifiable_by"] == {"information": pytest.approx(2 * 6 / seen),
                                        "ambiguity": pytest.approx(2 * 6 / seen)}


def test_the_warning_names_what_to_do_about_its_largest_term():
    from types import SimpleNamespace

    from fitting.uncertainty import UNIDENTIFIABLE_HINTS, warning_for

    fp = SimpleNamespace(name="metallic")
    line = warning_for(fp, {"identifiable_fraction": 0.2, "unidentifiable_by": {"ambiguity": 0.7, "information": 0.1}})
    hint = UNIDENTIFIABLE_HINTS["ambiguity"]
    assert line == f"metallic: 20 % of seen texels identifiable under this lighting; {hint}"
    line = warning_for(fp, {"identifiable_fraction": 0.3, "unidentifiable_by": {"distance": 0.5, "information": 0.2}})
    assert line.endswith(UNIDENTIFIABLE_HINTS["distance"]) and "fit.seconds" in line
    assert warning_for(fp, {"identifiable_fraction": 0.1}).endswith("add views or a sharper environment")


def test_a_candidates_terms_add_up_to_its_variance_and_widening_reads_as_ambiguity():
    """A region model's and a coarser map's terms add up to their variance (below the prior's cap); what the
    widening for candidates not told apart adds is the "ambiguity" term."""
    from fitting.coarse import coarser_map
    from fitting.regions import Partition, fit_regions
    from fitting.select import Candidate, with_ambiguity

    rng = np.random.default_rng(4)
    labels = np.zeros((16, 16), np.int64)
    labels[:, 8:] = 1
    answer = np.where(labels[..., None] == 0, 0.3, 0.6) + rng.normal(0.0, 0.03, (16, 16, 1))
    sigma = np.full((16, 16, 1), 0.02)
    model = fit_regions(Partition("test", labels), answer, sigma, 0.0, 1.0)
    _, region_sigma = model.as_map()
    terms = model.terms_map()
    np.testing.assert_allclose(terms["information"] + terms["model_spread"], region_sigma ** 2, rtol=1e-9)
    assert np.all(terms["model_spread"] > terms["information"]), "a spread beyond the texels' noise dominates"
    _, coarse_sigma, coarse_terms = coarser_map(answer, sigma, (8, 8), 0.0, 1.0)
    np.testing.assert_allclose(coarse_terms["information"] + coarse_terms["model_spread"], coarse_sigma ** 2,
                               rtol=1e-6, atol=1e-12)
    pick = Candidate("map", answer, np.full_like(answer, 0.1), answer.size, terms={"information": sigma ** 2})
    widened = with_ambiguity(pick)
    np.testing.assert_allclose(widened["ambiguity"], 0.1 ** 2 - 0.02 ** 2)
    assert "ambiguity" not in with_ambiguity(Candidate("map", answer, sigma, answer.size,
                                                       terms={"information": sigma ** 2}))
    # The distance from the optimum is the larger of the Gauss-Newton step and the average's wander: put down to it.
    from fitting.uncertainty import distance_terms

    split = distance_terms(np.array([0.1, 0.3]), np.array([0.2, 0.2]), (2,))
    assert split["distance"].tolist() == [0.0, 0.3] and split["wander"].tolist() == [0.2, 0.0]


def test_a_regions_distance_from_the_optimum_covers_a_lag_it_shares_and_vanishes_at_the_truth():
    """Two stripes of roughness (0.25 | 0.6) answered by their two constants: at the truth both regions' distances
    from the views' optimum (``region_distances``: each region's own Gauss-Newton step at the answer, over the
    curvature of moving its texels together) are small; with the left constant 0.1 too rough it reads about that
    there, and far less on the right (which shares only the border's pixels with it)."""
    from fitting.problem import Problem
    from fitting.regions import Partition
    from fitting.uncertainty import region_distances, texel_uncertainty

    problem = Problem.build(make_config(sphere_scene(stripes(8)), ["roughness"], res=32, views=4, spp=8,
                                        start_resolution=8, max_resolution=8))
    fp = problem.fitted[0]
    labels = np.zeros((8, 8), np.int64)
    labels[:, 4:] = 1
    truth = stripes(8)[..., None].astype(np.float64)
    found = texel_uncertainty(problem, {fp.key: truth}, probes=4, spp=8, seed=1,
                              partitions={fp.key: [Partition("halves", labels)]})
    curvature = found.region_curvature[fp.key]["halves (2)"]
    assert curvature.shape == (2, 1) and np.all(curvature > 0)
    distance = {}
    for offset in (0.0, 0.1):
        answer = truth.copy()
        answer[:, :4] += offset
        variance = region_distances(problem, {fp.key: answer}, {fp.key: (labels, curvature)}, spp=8, seed=1)[fp.key]
        assert variance.shape == answer.shape
        distance[offset] = np.sqrt([variance[0, 0, 0], variance[0, -1, 0]])
    # Measured (seeds fixed): at the truth 0.003 / 0.000; lagging by 0.1 on the left, 0.119 / 0.053 (a step is a
    # local estimate: 0.1 too smooth instead reads 0.053 on the left).
    assert np.all(distance[0.0] < 0.03), distance[0.0]
    left, right = distance[0.1]
    assert 0.07 < left < 0.17 and right < 0.6 * left, distance[0.1]


def test_a_regions_curvature_keeps_its_neighbours_products_and_never_falls_below_its_texels_own():
    """``_neighbour_products`` sums the probe products of texel pairs within reach of one pixel: for probes that
    are exact derivatives of a blur (each pixel averaging a 2 x 2 block), it is the blur's ``1ᵀ H 1`` per region,
    four times its texels' own on a region's interior. ``_region_curvature`` keeps it, floored at the diagonal."""
    from fitting.uncertainty import _neighbour_products, _region_curvature

    rng = np.random.default_rng(0)
    n, samples = 12, 4000
    labels = np.zeros((n, n), np.int64)
    labels[:, n // 2:] = 1
    shares = np.eye(2)[labels.ravel()]
    estimate, diagonal = np.zeros((2, 1)), np.zeros((2, 1))
    for _ in range(samples):
        z = rng.choice([-1.0, 1.0], size=(n - 1, n - 1))  # one probe value per pixel of the 2 x 2 blur
        g = np.zeros((n, n))
        for dy in (0, 1):
            for dx in (0, 1):
                g[dy:dy + n - 1, dx:dx + n - 1] += 0.25 * z
        estimate += _neighbour_products(shares, g[..., None], g[..., None]) / samples
        diagonal += (shares.T @ (g * g).reshape(-1, 1)) / samples
    # Exact: each region of 12 x 6 texels moved together moves the pixels wholly inside it by one and those over
    # the border by a half: 11 x 5 pixels + 11 halves = 55 + 11 / 4.
    np.testing.assert_allclose(estimate, [[57.75], [57.75]], rtol=0.05)
    assert np.all(estimate > 3.0 * diagonal)
    np.testing.assert_allclose(_region_curvature(np.array([[1745.0], [-2.2]]), np.array([[527.0], [9.6]])),
                               [[1745.0], [9.6]])


def test_the_square_of_independent_estimates_does_not_read_their_noise_as_signal():
    """``square_of_independent``: of three estimates of 0 with noise 0.05, one estimate's square reads 0.05² on
    average; the mean of their pairwise products, floored at zero, a fifth of that (measured 0.19); of estimates of
    0.03 with a tenth of that noise, 0.03² within 5 %."""
    from fitting.uncertainty import square_of_independent

    rng = np.random.default_rng(2)
    noise = rng.normal(0.0, 0.05, (3, 5000))
    assert float(np.mean(square_of_independent(noise))) < 0.25 * float(np.mean(noise[0] ** 2))
    signal = 0.03 + rng.normal(0.0, 0.003, (3, 5000))
    assert abs(float(np.mean(square_of_independent(signal))) / 0.03 ** 2 - 1.0) < 0.05
    assert square_of_independent(np.array([[0.1], [-0.2]])).tolist() == [0.0]
