"""Metrics over seen texels, offset-invariant heights, the error and calibration by group of texels, PSNR."""
import numpy as np

import materials  # noqa: F401
from fitting.metrics import error_by_group, map_rmse, psnr


def test_map_rmse_counts_only_seen_texels(rng):
    truth = rng.uniform(size=(8, 8, 1))
    fitted = truth.copy()
    fitted[:, 4:] += 0.5  # wrong only in the right half
    coverage = np.zeros((8, 8))
    coverage[:, :4] = 3
    r = map_rmse(fitted, truth, coverage)
    assert r["rmse"] < 1e-12 and r["seen_fraction"] == 0.5 and r["texels"] == 32
    coverage[:, 4:] = 1
    assert abs(map_rmse(fitted, truth, coverage)["rmse"] - np.sqrt(0.5 * 0.25)) < 1e-9


def test_map_rmse_resamples_to_the_metric_resolution(rng):
    truth = np.kron(rng.uniform(size=(4, 4)), np.ones((8, 8)))[..., None]  # 32x32, blocky
    assert map_rmse(truth, truth[::8, ::8], np.ones((4, 4)), resolution=(4, 4))["rmse"] < 1e-12, \
        "box-averaging the full map to 4x4 gives the blocks"
    # A coarse map is judged as the renderer interpolates it (bilinear), not by its raw texels.
    coarse = truth[::8, ::8]
    r = map_rmse(coarse, truth, np.ones((4, 4)), resolution=(4, 4))
    assert r["rmse"] > 0.01, "bilinear interpolation of 4x4 blocks is not the blocks"
    assert map_rmse(np.full((4, 4, 1), 0.3), np.full((32, 32, 1), 0.3), np.ones((4, 4)))["rmse"] < 1e-12


def test_offset_invariant_removes_the_mean(rng):
    truth = rng.uniform(size=(6, 6, 1))
    r = map_rmse(truth + 0.3, truth, np.ones((6, 6)), offset_invariant=True)
    assert r["rmse"] < 1e-12
    assert map_rmse(truth + 0.3, truth, np.ones((6, 6)))["rmse"] > 0.29


def test_psnr():
    target = np.full((4, 4, 3), 0.5)
    assert psnr(target, target) == float("inf")
    assert abs(psnr(target + 0.05, target, peak=1.0) - 26.0206) < 1e-3


def test_resolved_texels_exclude_sparse_single_hits():
    from fitting.metrics import resolved_mask

    coverage = np.zeros((12, 12))
    coverage[:, :6] = 4.0  # densely observed
    coverage[::3, 7::3] = 1.0  # a ray here and there: seen, but the pixels are sparser than the texels
    mask = resolved_mask(coverage)
    assert mask[:, :5].all() and not mask[:, 7:].any()
    truth = np.zeros((12, 12, 1))
    fitted = truth.copy()
    fitted[:, 6:] = 1.0
    assert map_rmse(fitted, truth, coverage, mask=mask)["rmse"] < 1e-12
    assert map_rmse(fitted, truth, coverage)["rmse"] > 0.3


def test_the_error_and_the_calibrations_misses_are_found_in_the_group_that_holds_them():
    truth = np.zeros((8, 8, 1))
    fitted = truth.copy()
    fitted[:2] = 0.3  # wrong in the top quarter only, and there well outside its 2 sigma of 0.1
    sigma = np.full((8, 8), 0.05)
    seen = np.ones((8, 8), bool)
    seen[:, 7] = False  # an unseen column counts nowhere
    top = np.zeros((8, 8), bool)
    top[:2] = True
    split = error_by_group(fitted, truth, sigma, seen, {"top": top, "rest": ~top, "none": np.zeros((8, 8), bool)})
    assert split["top"]["texels"] == 14 and split["top"]["share_of_seen"] == 14 / 56
    assert abs(split["top"]["rmse"] - 0.3) < 1e-12
    assert split["top"]["share_of_squared_error"] == 1.0 and split["top"]["share_of_misses"] == 1.0
    assert split["top"]["calibration"] == 0.0 and split["rest"]["calibration"] == 1.0
    assert split["rest"]["rmse"] == 0.0 and split["rest"]["share_of_misses"] == 0.0
    assert split["none"] == {"texels": 0}
    assert abs(split["top"]["mean_error"] - 0.3) < 1e-12 and abs(split["top"]["z_rms"] - 6.0) < 1e-9
    # A channel's error counts at its largest, as the report's calibration takes it; an offset is removed for a height.
    two = np.concatenate([truth, truth + 0.3], axis=-1)
    assert error_by_group(two, np.zeros((8, 8, 2)), sigma, seen, {"all": seen})["all"]["calibration"] == 0.0
    shifted = error_by_group(truth + 0.3, truth, sigma, seen, {"all": seen}, offset_invariant=True)
    assert shifted["all"]["rmse"] < 1e-12 and shifted["all"]["calibration"] == 1.0
