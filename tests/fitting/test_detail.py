"""How much of a map's detail around its chosen simpler model the views support (fitting/detail.py)."""
import numpy as np
import pytest

import materials  # noqa: F401

from fit_fixtures import make_config
from fitting.detail import check_spreads, detail_of, supported_share, within_range
from fitting.problem import Problem
from fitting.regions import Partition, fit_regions
from fitting.select import Candidate, HeldOutJudge
from scenes.images import bitmap_texture

RED, BLUE = [0.7, 0.15, 0.1], [0.1, 0.2, 0.6]


def halves(left, right, n=16):
    left, right = np.atleast_1d(np.asarray(left, np.float64)), np.atleast_1d(np.asarray(right, np.float64))
    out = np.empty((n, n, left.size))
    out[:, : n // 2], out[:, n // 2:] = left, right
    return out


def test_the_supported_share_is_the_quadratics_agreement_over_its_curvature():
    """On L(k) = L0 - 2 k b + k² c exactly: b / c, its upper bound at two standard errors of the slope, clipped to
    [0, 1]; a detail whose curvature is within two standard errors of 0 leaves the spread whole."""
    def losses(b, c, l0=1.0):
        return l0, l0 - 2 * b + c, l0 + 2 * b + c

    estimate, share = supported_share(*losses(0.3, 1.0), slope_error=0.0, curvature_error=0.0)
    assert estimate == pytest.approx(0.3) and share == pytest.approx(0.3)
    # The slope (4 b) is known to 0.2: the share is taken at b / c + 2 * 0.2 / (2 * 2c) = 0.3 + 0.1.
    _, share = supported_share(*losses(0.3, 1.0), slope_error=0.2, curvature_error=0.0)
    assert share == pytest.approx(0.4)
    estimate, share = supported_share(*losses(-0.5, 1.0), slope_error=0.0, curvature_error=0.0)
    assert estimate == pytest.approx(-0.5) and share == 0.0, "a detail that only hurts keeps none of the spread"
    assert supported_share(*losses(2.0, 1.0), 0.0, 0.0)[1] == 1.0
    assert supported_share(*losses(0.0, 1e-4), 0.0, curvature_error=1e-4) == (None, 1.0)


def test_the_detail_is_each_resolved_texels_deviation_from_its_regions_mean_on_the_picks_grid():
    answer = halves(0.2, 0.6, 8)
    answer[1, 1, 0] += 0.1
    answer[2, 6, 0] -= 0.05
    sigma = np.full(answer.shape, 0.01)
    sigma[5, 5, 0] = 0.3  # unresolved: no detail of its own, and no say in its region's mean
    answer[5, 5, 0] = 0.9
    labels = np.zeros((8, 8), np.int64)
    labels[:, 4:] = 1
    model = fit_regions(Partition("test", labels), answer, sigma, 0.0, 1.0)
    pick = Candidate("regions", *model.as_map(), 4, "test (2)", model)
    detail, raw = detail_of(pick, answer, sigma, 0.0, 1.0)
    detail = detail[..., 0]
    assert detail[1, 1] == pytest.approx(0.1 - 0.1 / 32) and detail[0, 0] == pytest.approx(-0.1 / 32)
    assert detail[5, 5] == 0.0
    assert abs(detail[:, 4:].sum()) < 1e-9 and detail[2, 6] < -0.04
    # Each region's mean square, painted on its texels.
    np.testing.assert_allclose(raw[:, :4, 0], np.mean(detail[:, :4] ** 2), rtol=1e-9)
    np.testing.assert_allclose(raw[:, 4:, 0], np.sum(detail[:, 4:] ** 2) / 31, rtol=1e-9)  # one unresolved
    # A constant: the deviations from the one mean; on a finer pick's grid, brought to it.
    constant = Candidate("constant", np.full((16, 16, 1), 0.4), np.full((16, 16, 1), 0.2), 1)
    whole, _ = detail_of(constant, answer, sigma, 0.0, 1.0)
    assert whole.shape == (16, 16, 1) and whole[:, :8].mean() < -0.15 and whole[:, 8:].mean() > 0.15
    assert detail_of(pick, halves(0.2, 0.6, 8), sigma, 0.0, 1.0) is None, "a map at its regions' means has none"


def test_the_detail_tried_is_what_the_answer_can_take_both_ways_inside_its_range():
    base = np.array([0.0, 0.98, 0.5, 0.03])
    np.testing.assert_allclose(within_range(base, np.array([0.1, -0.05, -0.2, 0.05]), 0.0, 1.0),
                               [0.0, -0.02, -0.2, 0.03])


def _two_region_sphere(truth):
    """(problem, partition): a gold sphere of roughness ``truth`` (16, 16, 1), its base colour red and blue in the
    same two halves as the partition; rendered targets, 32² views."""
    scene = {"ball": {"type": "sphere", "bsdf": {
        "type": "principled", "metallic": 1.0,
        "base_color": bitmap_texture(halves(RED, BLUE, 16).astype(np.float32), "linear", 3),
        "roughness": bitmap_texture(truth.astype(np.float32), "linear", 1)}}}
    problem = Problem.build(make_config(scene, ["roughness"], res=32, views=6, iterations=1, start_resolution=16,
                                        max_resolution=16))
    labels = np.zeros((16, 16), np.int64)
    labels[:, 8:] = 1
    return problem, Partition("base colour", labels)


def _checked(problem, partition, answer, sigma):
    """(the pick's sigma before, the check's pick, its record): the map ``answer`` answered by its regions' means."""
    fp = problem.fitted[0]
    model = fit_regions(partition, answer, sigma, fp.mapping.lo, fp.mapping.hi)
    pick = Candidate("regions", *model.as_map(), 2, "base colour (2)", model, terms=model.terms_map())
    chosen = {fp.key: pick}
    judge = HeldOutJudge(problem, 16)
    best = judge.residuals({fp.key: pick.answer})
    checked, records = check_spreads(problem, judge, chosen, best, {fp.key: answer}, {fp.key: sigma})
    return pick.sigma, checked[fp.key], records[fp.key]


def test_a_spread_that_is_the_maps_own_error_is_discounted_by_the_views():
    """The truth is 0.25 and 0.6 on the two halves; the map holds it plus noise its sigma does not cover (0.1
    against 0.01): its regions read that noise as spread, which the views reject."""
    truth = halves(0.25, 0.6, 16)
    problem, partition = _two_region_sphere(truth)
    noisy = np.clip(truth + np.random.default_rng(7).normal(0.0, 0.1, truth.shape), 0.0, 1.0)
    before, pick, record = _checked(problem, partition, noisy, np.full(truth.shape, 0.01))
    assert record.estimate is not None and record.share < 0.5, record
    assert np.median(pick.sigma) < 0.7 * np.median(before)
    np.testing.assert_allclose(pick.sigma ** 2, pick.terms["information"] + pick.terms["model_spread"], rtol=1e-9)
    assert np.mean(np.abs(pick.answer - truth) <= 2 * pick.sigma) >= 0.9


def test_each_region_keeps_the_share_of_its_own_detail_that_its_pixels_support():
    """The left half's truth runs from 0.15 to 0.35 across its rows and the map holds it; the right half's is 0.6 and
    the map holds it plus noise its sigma does not cover. Measured on the pixels that see each region, the left keeps
    its spread (measured on all pixels together, each half would get the mixture's share, near 1 here), the right
    has its noise discounted, and the sigma covers the truth."""
    truth = halves(0.25, 0.6, 16)
    truth[:, :8, 0] = np.linspace(0.15, 0.35, 16)[:, None]
    problem, partition = _two_region_sphere(truth)
    mapped = truth.copy()
    mapped[:, 8:] = np.clip(truth[:, 8:] + np.random.default_rng(0).normal(0.0, 0.1, (16, 8, 1)), 0.0, 1.0)
    before, pick, record = _checked(problem, partition, mapped, np.full(truth.shape, 0.01))
    left, right = record.regions
    assert left["share"] >= 0.8 and right["share"] < 0.6, record.regions
    assert record.share >= 0.8, "pooled, the right half's noise would have kept its spread too"
    assert left["pixels"] > 0 and right["pixels"] > 0
    np.testing.assert_allclose(pick.sigma[:, :8], before[:, :8], rtol=0.1)
    assert np.median(pick.sigma[:, 8:]) < 0.8 * np.median(before[:, 8:])
    assert np.mean(np.abs(pick.answer - truth) <= 2 * pick.sigma) >= 0.9
    assert record.as_dict()["regions"] == record.regions


def test_each_pixels_texel_is_the_one_the_coverage_counts_it_in():
    from fitting.views import pixel_texels, shapes_for_key, splat_counts, uv_observations

    problem, _ = _two_region_sphere(halves(0.25, 0.6, 16))
    shapes = shapes_for_key(problem.scene, problem.fitted[0].key)
    counts = np.zeros(8 * 8)
    for sensor in problem.sensors:
        texel = pixel_texels(problem.scene, sensor, shapes, (8, 8))
        assert texel.shape == tuple(np.shape(problem.targets[0])[:2])
        counts += np.bincount(texel[texel >= 0], minlength=64)
    expected = splat_counts(uv_observations(problem.scene, problem.sensors, shapes), (8, 8))
    assert expected.sum() > 0
    np.testing.assert_array_equal(counts.reshape(8, 8), expected)
