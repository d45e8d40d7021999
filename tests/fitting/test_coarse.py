"""Coarser maps (fitting/coarse.py): the ladder's coarser levels offered, a smooth map kept and confident, detail the
coarse level cannot draw in its sigma, unseen texels from their resolved neighbours, no mixing across UV islands; the
finest map's own grid in its sigma where a border may lie inside a texel (``resolution_variance``), against the plain
mean of the seen texels within islands."""
import numpy as np

import pytest

from fitting import coarse, select
from fitting.coarse import COARSER_LEVELS, coarser_map, coarser_shapes, resolution_variance
from fitting.islands import IslandAtlas

FINE = 32
PRIOR = 1.0 / np.sqrt(12.0)  # the spread of a parameter in [0, 1]


def ramp():
    y, x = np.mgrid[0:FINE, 0:FINE] / (FINE - 1)
    return (0.2 + 0.3 * x + 0.2 * y)[..., None]


def test_the_nearest_coarser_ladder_levels_are_offered():
    levels = [(8, 8, 1), (16, 16, 1), (32, 32, 1)]
    assert coarser_shapes(levels, (32, 32, 1)) == [(16, 16), (8, 8)][:COARSER_LEVELS]
    assert coarser_shapes(levels[:1], (8, 8, 1)) == []


def test_a_smooth_map_survives_a_coarser_level_with_its_confidence():
    answer, sigma = ramp(), np.full((FINE, FINE, 1), 0.01)
    coarse, coarse_sigma, _ = coarser_map(answer, sigma, (16, 16), 0.0, 1.0)
    inner = (slice(1, -1), slice(1, -1))  # bilinear reconstruction is exact for a ramp away from the borders
    assert np.max(np.abs(coarse - answer)[inner]) < 1e-3
    # Four fine texels' information in each coarse texel, nothing the coarse map misses: about half the sigma.
    assert 0.004 < np.median(coarse_sigma) < 0.008


def test_detail_the_coarse_level_cannot_draw_goes_into_its_sigma():
    checker = 0.5 + 0.2 * ((np.indices((FINE, FINE)).sum(axis=0) % 2) * 2 - 1)[..., None]
    sigma = np.full((FINE, FINE, 1), 0.01)
    coarse, coarse_sigma, _ = coarser_map(checker, sigma, (16, 16), 0.0, 1.0)
    assert np.allclose(coarse, 0.5, atol=1e-6), "the block means of a fine checker are its middle"
    # Every resolved texel is 0.2 from what the coarse map draws there: the sigma says so.
    assert np.all(coarse_sigma > 0.18) and np.all(coarse_sigma <= PRIOR + 1e-12)


def test_texels_no_view_resolves_take_their_coarse_neighbours_value():
    answer, sigma = ramp(), np.full((FINE, FINE, 1), 0.01)
    answer[10, 10] = answer[13, 12] = 0.95  # unseen: the fit left them wherever, with the prior's spread
    sigma[10, 10] = sigma[13, 12] = PRIOR
    coarse, _, _ = coarser_map(answer, sigma, (16, 16), 0.0, 1.0)
    assert np.max(np.abs(coarse - ramp())[9:15, 9:15]) < 0.01


def test_a_coarser_map_never_mixes_two_islands():
    labels = np.full((FINE, FINE), -1)
    labels[:, :15] = 0  # two islands with a gutter between them, the border inside a coarse texel's span
    labels[:, 17:] = 1
    answer = np.where(labels[..., None] == 0, 0.2, 0.8)
    answer[labels < 0] = 0.5
    coarse, coarse_sigma, _ = coarser_map(answer, np.full((FINE, FINE, 1), 0.01), (8, 8), 0.0, 1.0,
                                          atlas=IslandAtlas(labels))
    assert np.allclose(coarse[labels == 0], 0.2, atol=1e-3) and np.allclose(coarse[labels == 1], 0.8, atol=1e-3)
    assert np.max(coarse_sigma[labels >= 0]) < 0.01, "a constant per island has no detail to miss"
    plain, _, _ = coarser_map(answer, np.full((FINE, FINE, 1), 0.01), (8, 8), 0.0, 1.0)
    assert np.max(np.abs(plain[labels == 0] - 0.2)) > 0.1, "without the atlas the border texels would blend"


def test_a_map_fitted_finer_than_the_views_support_comes_out_at_a_coarser_level():
    """A smooth roughness on a ladder to 32² seen by four 24² views (fewer pixels on the sphere than texels): the
    judge takes a coarser level, and it is nearer the truth than the finest level's map. Measured here: 8x8,
    0.048 against 0.058."""
    from fitting import fit

    from fit_fixtures import make_config, sphere_scene

    truth = (0.25 + 0.4 * np.mgrid[0:FINE, 0:FINE][1] / (FINE - 1)).astype(np.float32)  # a ramp around the sphere
    result = fit(make_config(sphere_scene(truth), ["roughness"], res=24, views=4,
                             iterations=120, spp=4, start_resolution=4, max_resolution=32))
    entry = result.report["params"]["roughness"]
    finest = [h["map_error"]["roughness"] for h in result.report["history"] if "map_error" in h][-1]
    assert entry["model"] == "map" and entry["map_level"][0] < 32, entry["evidence"]
    assert entry["rmse_seen"] < finest - 0.005, (entry["rmse_seen"], finest)


def _step(column: int, low=0.2, high=0.8):
    answer = np.full((16, 16, 1), low)
    answer[:, column:] = high
    return answer


@pytest.mark.parametrize("column, share", [(8, 0.25), (9, 0.375)])
def test_a_step_leaves_a_quarter_to_three_eighths_of_its_height_as_detail_beyond_the_coarser_level(column, share):
    """On a coarser texel's edge (column 8 of 16 at 8²) the detail beside the step is h/4; through its middle,
    3h/8: the resolution term, 16/27 of its square, is then exactly a border's h²/12 at the middle and below it
    on the edge; flat texels away from the step get nothing."""
    answer, h = _step(column), 0.6
    reconstruction, _, _ = coarser_map(answer, np.full(answer.shape, 0.01), (8, 8), 0.0, 1.0)
    detail = np.abs(answer - reconstruction)[4, :, 0]  # a row away from the top and bottom edges
    assert detail.max() == pytest.approx(share * h, abs=2e-3), detail
    variance = resolution_variance(answer, (8, 8))
    assert np.sqrt(variance.max()) <= h / np.sqrt(12.0) + 1e-3
    if column == 9:
        assert np.sqrt(variance.max()) == pytest.approx(h / np.sqrt(12.0), abs=2e-3)
    assert np.all(variance[:, :column - 2] < 1e-6) and np.all(variance[:, column + 2:] < 1e-6)


def test_a_confident_texel_between_two_sides_keeps_its_border_s_term_beside_unconfident_neighbours():
    """A maze's corner as the metalness sphere's fit drew it: one texel at 0.73 between a metal's 1 and a dielectric's
    0, the only confident texel of its coarser block, its neighbours at the range's ends with the prior's sigma.
    The coarser level weighted by the views' information follows that texel and leaves it little detail; the plain
    mean, which the term's derivation takes, leaves it two and a half times the term's sigma (0.146 against
    0.058 here)."""
    answer = np.ones((16, 16, 1))
    answer[8:, 8:] = 0.0  # the dielectric's corner
    answer[8, 8] = 0.73
    sigma = np.full(answer.shape, PRIOR)
    sigma[8, 8] = 0.039
    weighted, _, _ = coarser_map(answer, sigma, (8, 8), 0.0, 1.0)
    from_weighted = np.sqrt(coarse.RESOLUTION_SHARE) * abs(answer[8, 8, 0] - weighted[8, 8, 0])
    from_plain = np.sqrt(resolution_variance(answer, (8, 8)))
    assert from_plain[8, 8, 0] > 2.0 * from_weighted and from_plain[8, 8, 0] > 0.12, (from_plain[8, 8], from_weighted)
    assert np.all(from_plain[:, :6] < 1e-6) and np.all(from_plain[:6] < 1e-6), "the flat metal away from it"


def test_texels_no_view_sees_give_no_border_to_their_seen_neighbours():
    """The unseen half of a map kept its start (0.5) beside a seen half fitted flat at 0.2: with ``seen`` the coarser
    level is the seen texels' own mean and the seen texels get no term; counted, they would read as a border."""
    answer = np.full((16, 16, 1), 0.2)
    answer[:, 7:] = 0.5
    seen = np.zeros((16, 16), bool)
    seen[:, :7] = True
    with_seen = resolution_variance(answer, (8, 8), seen=seen)
    assert np.max(with_seen) < 1e-12, "and the unseen texels, which draw no compromise, none either"
    assert np.max(resolution_variance(answer, (8, 8), seen=np.zeros_like(seen))) == 0.0, "a map unseen"
    assert np.max(resolution_variance(answer, (8, 8))[seen]) > 0.005


def test_the_grid_s_term_sees_no_border_between_two_islands():
    """Two islands of different constants meeting inside a coarse texel's span (and a gutter): the coarser level is
    taken within islands, so no texel holds a border's term; without the atlas the seam does."""
    labels = np.zeros((FINE, FINE), int)
    labels[:, 13:] = 1
    labels[:, 20:22] = -1
    answer = np.where(labels[..., None] == 1, 0.8, 0.2)
    atlas = IslandAtlas(labels)
    on_islands = resolution_variance(answer, (16, 16), atlas=atlas)
    assert np.max(on_islands[labels >= 0]) < 1e-12, np.max(on_islands[labels >= 0])
    assert np.max(resolution_variance(answer, (16, 16))[labels >= 0]) > 0.01


def test_the_finest_map_candidate_carries_its_grid_in_its_sigma_and_the_simpler_ones_do_not(monkeypatch):
    """The map candidate of ``select.candidates_for``: its variance is the views' plus the resolution term, named in
    its terms; the coarser and region candidates are built from the views' sigma alone; with the share at 0, the
    map's sigma is the views'."""
    from fit_fixtures import make_config, sphere_scene, stripes
    from fitting.problem import Problem

    problem = Problem.build(make_config(sphere_scene(stripes(16)), ["roughness"], res=16, views=2, spp=2,
                                        start_resolution=8, max_resolution=16))
    fp = problem.fitted[0]
    answer = stripes(16)[..., None].astype(np.float64)
    sigma = np.full(answer.shape, 0.01)
    terms = {"information": sigma ** 2}
    options = select.candidates_for(problem, fp, answer, sigma, {fp.key: answer}, None, terms=terms)
    fine, nearest = options[0], next(c for c in options if c.detail.endswith("coarser"))
    expected = resolution_variance(answer, nearest.resolution, fp.islands, np.asarray(fp.coverage) > 0)
    # The seen band's interior, beside the step on a coarser texel's edge: h/4 of detail; nothing away from it.
    assert np.allclose(expected[5:15, 7:9], 16 / 27 * (0.35 / 4) ** 2, rtol=0.02), "the stripes' edge: a border"
    assert expected[:, :6].max() < 1e-9 and expected[:, 10:].max() < 1e-9
    assert np.allclose(fine.sigma ** 2, sigma ** 2 + expected) and np.allclose(fine.terms["resolution"], expected)
    assert all("resolution" not in (c.terms or {}) for c in options[1:])
    monkeypatch.setattr(coarse, "RESOLUTION_SHARE", 0.0)
    plain = select.candidates_for(problem, fp, answer, sigma, {fp.key: answer}, None, terms=terms)[0]
    assert np.array_equal(plain.sigma, sigma) and "resolution" not in plain.terms
