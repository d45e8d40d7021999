"""Regions the scene suggests, the per-region constant model and evidence shared within a region
(fitting/regions.py, fitting/refine.py, fitting/select.py)."""
import numpy as np

import materials  # noqa: F401

from fit_fixtures import make_config
from fitting import fit
from fitting.regions import Partition, colour_partition, fit_regions, perceptual, shared_map
from scenes.images import bitmap_texture

RED, BLUE = [0.7, 0.15, 0.1], [0.1, 0.2, 0.6]


def halves(left, right, n=16):
    """(n, n, len(left)) with ``left`` in the first half of the columns and ``right`` in the second."""
    left, right = np.atleast_1d(np.asarray(left, np.float32)), np.atleast_1d(np.asarray(right, np.float32))
    out = np.empty((n, n, left.size), np.float32)
    out[:, : n // 2], out[:, n // 2:] = left, right
    return out


def test_base_colour_clusters_follow_the_colours_in_a_perceptual_space():
    base = halves(RED, BLUE, 32)
    partition = colour_partition(base, count=4)
    assert partition is not None and partition.count == 2, "two colours: two regions, whatever count is asked"
    left, right = partition.labels[:, :16], partition.labels[:, 16:]
    assert np.ptp(left) == 0 and np.ptp(right) == 0 and left[0, 0] != right[0, 0]
    assert colour_partition(np.full((8, 8, 3), 0.4), count=4) is None, "one colour: no partition"
    # Oklab: white has lightness 1 and no chroma (the conversion is colour-science's, fed linear sRGB).
    np.testing.assert_allclose(perceptual([1.0, 1.0, 1.0]), [1.0, 0.0, 0.0], atol=1e-3)


def test_region_constants_are_the_weighted_least_squares_of_the_map():
    """A noisy map of two constants, on a grid coarser than the labels (texels on the border cover both):
    the region values come back, a texel with a huge sigma does not pull them, and an unseen region gets
    the prior's spread as its sigma."""
    rng = np.random.default_rng(0)
    labels = np.zeros((32, 32), np.int64)
    labels[:, 16:] = 1
    labels[:4, :4] = 2  # a region that no texel of the map resolves
    truth = halves(0.2, 0.7, 8)
    sigma = np.full_like(truth, 0.02)
    answer = truth + rng.normal(0.0, 0.02, truth.shape)
    answer[0, 0], sigma[0, 0] = 0.95, 1e3  # unseen texel: the region-2 corner
    model = fit_regions(Partition("test", labels), answer, sigma, 0.0, 1.0)
    np.testing.assert_allclose(model.values[:2, 0], [0.2, 0.7], atol=0.01)
    assert model.sigma[0, 0] < 0.02 and model.sigma[1, 0] < 0.02
    assert model.sigma[2, 0] > 0.25, "region 2 is seen only through a texel without information"
    region_answer, region_sigma = model.as_map()
    assert region_answer.shape == (32, 32, 1) and region_sigma.shape == (32, 32, 1)


def test_a_region_is_at_least_as_uncertain_as_the_whole_parameter_over_its_share():
    """With independent texels the whole parameter's variance over a region's share is the region's own least
    squares (the floor changes nothing); where the material's other parameters absorb a common difference (the
    whole's variance, coupled, is larger), each region's sigma grows to it."""
    labels = np.zeros((16, 16), np.int64)
    labels[:, 12:] = 1  # a quarter of the map
    answer = np.full((8, 8, 1), 0.2)
    answer[:, 6:] = 0.7
    sigma = np.full_like(answer, 0.02)
    alone = fit_regions(Partition("test", labels), answer, sigma, 0.0, 1.0)
    independent = 1.0 / (1.0 / 0.02 ** 2 * answer.size + 12.0)  # the whole's variance from independent texels
    same = fit_regions(Partition("test", labels), answer, sigma, 0.0, 1.0, whole_variance=[independent])
    np.testing.assert_allclose(same.sigma, alone.sigma, rtol=0.02)
    coupled = fit_regions(Partition("test", labels), answer, sigma, 0.0, 1.0, whole_variance=[25 * independent])
    shares = np.array([0.75, 0.25])
    np.testing.assert_allclose(coupled.sigma[:, 0], np.sqrt(25 * independent / shares), rtol=0.02)
    assert np.all(coupled.sigma[:, 0] > 4 * alone.sigma[:, 0])
    np.testing.assert_allclose(coupled.values, alone.values)


def test_a_regions_spread_counts_what_its_texels_vary_beyond_their_noise_and_not_the_noise(monkeypatch):
    """Texels of a constant truth, each off it by its own noise (sigma 0.02): the region's sigma is its least
    squares' alone, not the noise's clipped excess (each texel's excess clipped at 0 before the mean averages half
    its variance: sigma 0.014 from noise alone). A truth of two values 0.1 apart within one region: the spread is
    their half difference either way."""
    from fitting import regions
    from fitting.regions import region_sigmas

    rng = np.random.default_rng(7)
    texels = 4096
    shares = np.ones((texels, 1))
    sigma = np.full((texels, 1), 0.02)
    variance = np.full((1, 1), 1e-6)
    noise = 0.4 + 0.02 * rng.standard_normal((texels, 1))
    two = noise + np.where(np.arange(texels)[:, None] % 2 == 0, 0.05, -0.05)
    monkeypatch.setattr(regions, "UNBIASED_SPREAD", True)
    assert region_sigmas(shares, noise, sigma, variance, 0.0, 1.0)[0, 0] < 0.004
    np.testing.assert_allclose(region_sigmas(shares, two, sigma, variance, 0.0, 1.0)[0, 0], 0.05, rtol=0.05)
    monkeypatch.setattr(regions, "UNBIASED_SPREAD", False)
    np.testing.assert_allclose(region_sigmas(shares, noise, sigma, variance, 0.0, 1.0)[0, 0],
                               0.02 * np.sqrt(0.48), rtol=0.1)
    assert region_sigmas(shares, two, sigma, variance, 0.0, 1.0)[0, 0] >= 0.05


def test_sharing_gives_unresolved_texels_their_regions_value_and_keeps_resolved_ones():
    labels = np.zeros((8, 8), np.int64)
    labels[:, 4:] = 1
    answer = halves(0.2, 0.7, 8)
    sigma = np.full_like(answer, 0.01)
    answer[2, 6], sigma[2, 6] = 0.5, 10.0  # unresolved: stayed at the start
    answer[:, :2] = 0.3  # resolved detail within region 0: kept
    model = fit_regions(Partition("test", labels), answer, sigma, 0.0, 1.0)
    shared, shared_sigma = shared_map(model, answer, sigma, 0.0, 1.0)
    assert abs(shared[2, 6, 0] - 0.7) < 0.02 and shared_sigma[2, 6, 0] < 0.5
    assert abs(shared[3, 1, 0] - 0.3) < 0.02, "a resolved texel keeps its own value"


def test_a_region_model_recovers_per_region_constants_on_a_two_region_scene():
    """The issue's test: a sphere whose roughness is 0.25 where its base colour is red and 0.6 where it is
    blue. The fit picks constants per region of the base colour, each within 0.02 of the truth."""
    truth = halves(0.25, 0.6, 16)
    scene = {"ball": {"type": "sphere", "bsdf": {
        "type": "principled", "metallic": 1.0, "base_color": bitmap_texture(halves(RED, BLUE, 16), "linear", 3),
        "roughness": bitmap_texture(truth, "linear", 1)}}}
    result = fit(make_config(scene, ["roughness"], res=32, views=6, iterations=120, spp=4, start_resolution=8,
                             max_resolution=16))
    p = result.report["params"]["roughness"]
    assert p["model"] == "regions", p["evidence"]
    assert p["regions"].startswith("base colour (2)")
    answer = result.maps["roughness"][..., 0]
    h, w = answer.shape
    left, right = answer[:, : w // 2 - 1], answer[:, w // 2 + 1:]
    assert np.ptp(left) < 1e-6 and np.ptp(right) < 1e-6, "one value per region"
    assert abs(float(left.mean()) - 0.25) <= 0.02 and abs(float(right.mean()) - 0.6) <= 0.02, (left.mean(),
                                                                                              right.mean())
    assert p["calibration"] >= 0.9


def test_uv_islands_are_offered_as_regions_and_match_the_atlas():
    from fitting.problem import Problem
    from fitting.regions import label_grid, partitions
    from scenes.meshes import AtlasSphere

    sphere = AtlasSphere(patches=1, gutter=0.12, quads=2, seed=1)  # 6 islands
    bsdf = {"type": "principled", "roughness": bitmap_texture(np.full((32, 32, 1), 0.4, np.float32), "linear", 1)}
    problem = Problem.build(make_config({"ball": sphere.mesh("ball", bsdf)}, ["roughness"], res=16, views=2))
    fp = problem.fitted[0]
    found = {p.source: p for p in partitions(problem, fp, {})}
    assert "base colour" not in found, "a constant base colour offers no clusters"
    islands = found["UV islands"]
    assert islands.count == 6 and islands.labels.shape == label_grid(fp.full_shape)
    truth = sphere.island_map(islands.labels.shape[0])
    inside = truth >= 0
    assert np.array_equal(islands.labels >= 0, inside), "gutters are unlabelled"
    # One label per island of the atlas, and the other way round.
    pairs = {(int(a), int(b)) for a, b in zip(truth[inside], islands.labels[inside])}
    assert len(pairs) == 6


def test_texels_no_view_sees_take_their_regions_value_in_a_chosen_map():
    from types import SimpleNamespace

    from fitting.select import Candidate, fill_unseen

    answer = halves(0.2, 0.7, 8).astype(np.float64)
    answer[:, 6:] = 0.5  # unseen: still at the start
    sigma = np.full_like(answer, 0.01)
    sigma[:, 6:] = 0.29
    coverage = np.ones((8, 8))
    coverage[:, 6:] = 0
    labels = np.zeros((8, 8), np.int64)
    labels[:, 4:] = 1
    model = fit_regions(Partition("base colour", labels), answer, sigma, 0.0, 1.0)
    shared, shared_sigma = shared_map(model, answer, sigma, 0.0, 1.0)
    options = [Candidate("map", answer, sigma, answer.size), Candidate("shared", shared, shared_sigma, answer.size,
                                                                          "base colour (2)")]
    pick, source = fill_unseen(SimpleNamespace(coverage=coverage), options[0], options)
    assert source == "base colour (2)"
    np.testing.assert_allclose(pick.answer[:, 6:], 0.7, atol=0.01)
    np.testing.assert_array_equal(pick.answer[:, :6], answer[:, :6])  # seen texels keep the map's values
    assert fill_unseen(SimpleNamespace(coverage=coverage), options[1], options) is None, "only a chosen map"


def test_candidates_the_views_do_not_tell_apart_widen_the_chosen_answers_sigma():
    """A map kept over regions by less than one standard error of their difference: each texel's sigma grows to
    cover the regions' answer (the views do not say which is right); a candidate several standard errors worse
    leaves it alone; and a pick that displaced another by less than a standard error is widened by that one."""
    from fitting.select import Candidate, Comparison, widen_for_ambiguity

    answer = halves(0.3, 0.5, 8)
    pick = Candidate("map", answer, np.full(answer.shape, 0.01), answer.size)
    regions = Candidate("regions", halves(0.3, 0.7, 8), np.full(answer.shape, 0.02), 2, "base colour (2)")
    constant = Candidate("constant", np.full(answer.shape, 0.4), np.full(answer.shape, 0.02), 1)
    close = Comparison("k", regions, 1.001, pick, 1.000, 0.002, regions.label)
    far = Comparison("k", constant, 1.100, pick, 1.000, 0.01, constant.label)
    widened, labels = widen_for_ambiguity(pick, [close, far], prior_variance=1 / 12)
    assert labels == ["regions: base colour (2)"]
    sigma = widened.sigma[..., 0]
    np.testing.assert_allclose(sigma[:, :4], 0.01)  # where the two agree, the map's own sigma
    np.testing.assert_allclose(sigma[:, 4:], np.sqrt(0.01 ** 2 + 0.2 ** 2))  # where they differ, by their difference
    assert np.array_equal(widened.answer, pick.answer), "the answer stays the chosen one"
    assert widen_for_ambiguity(pick, [far]) is None
    # The regions displaced the map by a hair: the regions' sigma covers the map's answer.
    displaced = Comparison("k", regions, 0.9995, pick, 1.000, 0.002, regions.label)
    widened, labels = widen_for_ambiguity(regions, [displaced])
    assert labels == ["map"] and np.allclose(widened.sigma[:, 4:, 0], np.sqrt(0.02 ** 2 + 0.2 ** 2))
    # A region model on a finer grid than the map (its partition's): compared on the map's grid.
    fine = Candidate("regions", halves(0.3, 0.7, 16), np.full((16, 16, 1), 0.02), 2, "base colour (2)")
    widened, _ = widen_for_ambiguity(pick, [Comparison("k", fine, 1.001, pick, 1.000, 0.002, fine.label)])
    np.testing.assert_allclose(widened.sigma[:, 4:, 0], np.sqrt(0.01 ** 2 + 0.2 ** 2))
    # The pick changed after it was judged (a narrower sigma, a region flipped: a new candidate): still widened, from
    # its own sigma, when the candidate as judged is named.
    from dataclasses import replace

    changed = replace(pick, sigma=np.full(answer.shape, 0.005))
    assert widen_for_ambiguity(changed, [close]) is None, "not the candidate the comparison judged"
    widened, labels = widen_for_ambiguity(changed, [close], prior_variance=1 / 12, judged=pick)
    assert labels == ["regions: base colour (2)"]
    np.testing.assert_allclose(widened.sigma[:, 4:, 0], np.sqrt(0.005 ** 2 + 0.2 ** 2))
