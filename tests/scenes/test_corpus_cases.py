"""The corpus of fitting cases (fitting/corpus.py, re-exported by benchmarks/corpus_cases.py) and its atlas mesh
(scenes.meshes.AtlasSphere):
each case builds and renders, and each truth is what its case claims to be; the runner reads the fitter's
uncertainty fields when present and says n/a when absent."""
import itertools

import numpy as np
import pytest

import materials  # noqa: F401  (first: libLLVM and the variant)
import mitsuba as mi

from benchmarks import corpus, corpus_cases as cc
from fitting import config_from_dict
from fitting.problem import Problem
from scenes.meshes import AtlasSphere


# ---------------------------------------------------------------- the atlas
@pytest.fixture(scope="module")
def atlas():
    return cc.atlas_sphere()


def test_atlas_has_many_islands_that_do_not_overlap(atlas):
    rects = [atlas.rect(i) for i in range(atlas.count)]
    assert len(rects) >= 50
    for (a0, b0, a1, b1), (c0, d0, c1, d1) in itertools.combinations(rects, 2):
        overlap = min(a1, c1) - max(a0, c0) > 0 and min(b1, d1) - max(b0, d0) > 0
        assert not overlap, "two islands share UV space"
    for u0, v0, u1, v1 in rects:  # inside the atlas, with a gutter on every side of every island
        assert 0 < u0 < u1 < 1 and 0 < v0 < v1 < 1
    # The islands are shuffled: surface neighbours (consecutive patches of one cube face) are not atlas neighbours.
    cells = atlas.cells[: atlas.patches]
    assert not np.all(np.diff(cells) == 1)


def test_every_triangle_lies_in_one_island_and_faces_outwards(atlas):
    positions, faces, normals, uvs = atlas.arrays()
    rects = np.array([atlas.rect(i) for i in range(atlas.count)])
    corners = uvs[faces]  # (F, 3, 2)
    per_island = len(faces) // atlas.count
    island = np.repeat(np.arange(atlas.count), per_island)
    lo, hi = rects[island, None, :2], rects[island, None, 2:]
    assert np.all((corners >= lo - 1e-6) & (corners <= hi + 1e-6))
    a, b, c = (positions[faces[:, i]].astype(np.float64) for i in range(3))
    assert np.all(np.einsum("ij,ij->i", np.cross(b - a, c - a), a + b + c) > 0)
    assert np.allclose(np.linalg.norm(positions, axis=1), 1.0, atol=1e-5)


def test_island_map_covers_every_island_and_matches_the_mesh(atlas):
    size = 512
    islands = atlas.island_map(size)
    assert set(np.unique(islands)) == set(range(-1, atlas.count))
    assert 0.3 < np.mean(islands >= 0) < 0.9  # gutters and empty cells are left out
    # A vertex's UV lands on a texel of its own island that shows (nearly) the vertex's point of the sphere.
    positions, _, _, uvs = atlas.arrays()
    points = atlas.surface_points(size)
    inset = 0.02 / atlas.grid  # move corner vertices off the island's edge texels
    centre = np.array([np.mean(np.reshape(atlas.rect(i), (2, 2)), axis=0) for i in range(atlas.count)])
    per_island = len(uvs) // atlas.count
    owner = np.repeat(np.arange(atlas.count), per_island)
    towards = centre[owner] - uvs
    moved = uvs + inset * towards / np.maximum(np.linalg.norm(towards, axis=1, keepdims=True), 1e-9)
    col, row = (np.clip((moved * size).astype(int), 0, size - 1)).T
    assert np.all(islands[row, col] == owner)
    assert np.max(np.linalg.norm(points[row, col] - positions, axis=1)) < 0.03


def test_baked_truth_is_continuous_on_the_surface_and_torn_in_the_atlas(atlas):
    size = 256
    truth = atlas.bake(lambda p: p[:, 0], size)[..., 0]  # the sphere's x coordinate
    islands = atlas.island_map(size)
    across = (islands[:, :-1] >= 0) & (islands[:, 1:] >= 0)
    same = across & (islands[:, :-1] == islands[:, 1:])
    other = across & (islands[:, :-1] != islands[:, 1:])
    step = np.abs(np.diff(truth, axis=1))
    assert step[same].max() < 0.05  # smooth within an island
    assert other.sum() == 0 or step[other].mean() > 5 * step[same].mean()
    assert np.all(truth[islands < 0] == 0.5)  # gutters hold the fill


def test_atlas_refuses_a_grid_too_small():
    with pytest.raises(ValueError, match="cannot hold"):
        AtlasSphere(patches=3, grid=5)


# ---------------------------------------------------------------- the procedural cases
def _tiny(case):
    table = {name: dict(value) for name, value in case["config"].items()}
    table["target"].update(views=2, held_out=0, resolution=16, spp=4)
    table["fit"].update(iterations=1, progress=False)
    return config_from_dict(table)


@pytest.mark.parametrize("name", list(cc.PROCEDURAL))
def test_each_procedural_case_builds_and_renders(name):
    case = cc.PROCEDURAL[name]()
    # The protocol: a case sets the scene, the views and the fitted parameters; nothing of the method.
    assert set(case["config"]) == {"scene", "target", "fit"} and set(case["config"]["fit"]) == {"params"}
    problem = Problem.build(_tiny(case))
    assert [fp.name for fp in problem.fitted] == case["config"]["fit"]["params"]
    for image in problem.targets:
        assert np.all(np.isfinite(image)) and image.mean() > 0.01
    for fp in problem.fitted:
        assert fp.kind == "map" and fp.seen_fraction > 0.2
        if fp.name in case["truth"]:  # the scene holds the truth the case declares
            truth = np.asarray(case["truth"][fp.name], np.float64).reshape(fp.truth.shape[:2])
            assert np.allclose(fp.truth[..., 0], truth, atol=1e-6)


def test_dark_case_base_colour_lies_in_its_luminance_band():
    truth = cc.case_dark()["truth"]
    lum = cc.luminance(truth["base_color"])
    assert lum.min() >= 0.02 - 1e-9 and lum.max() <= 0.1 + 1e-9
    metal = truth["metallic"]
    assert set(np.unique(metal)) == {0.0, 1.0} and 0.2 < metal.mean() < 0.8  # metal against dielectric


def test_roughness_cases_stay_near_their_ends():
    low = cc.case_rough_low()["truth"]["roughness"]
    high = cc.case_rough_high()["truth"]["roughness"]
    assert low.min() >= 0.02 - 1e-9 and low.max() <= 0.05 + 1e-9 and np.ptp(low) > 0.02
    assert high.min() >= 0.9 - 1e-9 and high.max() <= 1.0 + 1e-9 and np.ptp(high) > 0.08


def test_piecewise_truth_follows_the_base_colour():
    truth = cc.case_piecewise()["truth"]
    colours = truth["base_color"].reshape(-1, 3)
    for name in ("roughness", "metallic"):
        values = truth[name].ravel()
        _, region = np.unique(colours, axis=0, return_inverse=True)
        region = region.ravel()
        assert region.max() + 1 == 6
        for r in range(6):  # one value per colour region
            assert np.ptp(values[region == r]) == 0
    assert len(np.unique(truth["roughness"])) == 6


def test_smooth_case_is_low_frequency_with_a_wide_range():
    truth = cc.case_smooth()["truth"]
    for name in ("roughness", "metallic"):
        field = truth[name]
        assert np.ptp(field) > 0.5
        assert np.abs(np.diff(field, axis=0)).max() < 0.05 and np.abs(np.diff(field, axis=1)).max() < 0.05


def test_fine_detail_is_finer_than_the_views_pixels():
    case = cc.case_fine_detail()
    truth = case["truth"]["roughness"]
    assert truth.std() > 0.3
    # A 128-pixel view sees half the sphere, 64 of its 128 periods, across about 100 pixels: under two pixels
    # a period, so the views see the stripes' mean. Box-filtered to the views' width they are flat.
    width = case["config"]["target"]["resolution"]
    coarse = truth.reshape(truth.shape[0], width, -1).mean(axis=2)
    assert coarse.std() < 0.01
    assert case["truth"]["period_texels"] * width <= truth.shape[1]


def _render(scene_dict, roughness, seed, size=32, spp=256):
    """The case's sphere with one roughness everywhere, seen from the front; the sky itself hidden."""
    scene = scene_dict()
    scene["ball"]["bsdf"]["roughness"] = float(roughness)
    scene.update(type="scene", integrator={"type": "direct", "hide_emitters": True},
                 sensor={"type": "perspective", "fov": 35,
                         "to_world": mi.ScalarTransform4f().look_at([0, 0, 4.5], [0, 0, 0], [0, 1, 0]),
                         "film": {"type": "hdrfilm", "width": size, "height": size},
                         "sampler": {"type": "independent", "sample_count": spp}})
    return np.asarray(mi.render(mi.load_dict(scene), seed=seed), np.float64)


def _centre_change(scene_dict):
    """Relative change of the sphere's face-on pixels (inside 0.7 of its radius) from roughness 0.2 to 0.5,
    and the same measure between two seeds at 0.5 (the render noise)."""
    a, b, c = _render(scene_dict, 0.2, 1), _render(scene_dict, 0.5, 1), _render(scene_dict, 0.5, 2)
    on = b.sum(-1) > 0
    y, x = np.nonzero(on)
    radius = np.hypot(y - y.mean(), x - x.mean()).max()
    yy, xx = np.mgrid[:on.shape[0], :on.shape[1]]
    centre = on & (np.hypot(yy - y.mean(), xx - x.mean()) < 0.7 * radius)

    def change(p, q):
        return np.abs(p - q)[centre].mean() / q[centre].mean()
    return change(a, b), change(c, b)


def test_uniform_sky_hides_roughness_where_the_sphere_faces_the_views():
    case = cc.case_uniform_sky()
    assert case["config"]["scene"]["environment"] is None  # the scene's own white sky, not the default one
    # Measured (32², 256 spp): 0.010 against a noise of 0.011 here; a white metal under the same sky
    # changes by 0.12 and under the structured sky by 0.26. Only the grazing rim keeps a weak signal.
    change, noise = _centre_change(case["config"]["scene"]["scene_dict"])
    assert change < 0.02 and change < 2 * noise, (change, noise)
    revealed, _ = _centre_change(cc.pbr_sphere([1.0, 1.0, 1.0], 0.5, 1.0, emitter=cc.WHITE_SKY))
    assert revealed > 5 * change, (revealed, change)


def test_real_cases_skip_cleanly_without_assets(tmp_path, monkeypatch):
    monkeypatch.setenv("PBRFIT_ASSETS", str(tmp_path))
    assert len(cc.REAL) == 14  # seven set-ups, each also as a joint fit
    for name, build in cc.REAL.items():
        assert build() is None, name


def test_real_cases_add_the_base_colour_in_their_joint_fit():
    built = {name: build() for name, build in cc.REAL.items()}
    if all(case is None for case in built.values()):
        pytest.skip("shared assets absent")
    for name, case in built.items():
        if case is None or name.endswith("_joint"):
            continue
        joint = built[f"{name}_joint"]
        known = case["config"]["fit"]["params"]
        assert set(case["config"]["fit"]) == {"params"}
        assert joint["config"]["fit"]["params"][:len(known)] == known
        assert len(joint["config"]["fit"]["params"]) == len(known) + 1


def test_the_duck_fits_one_roughness_and_one_metallic_beside_its_colour_map():
    # A held-out asset whose roughness and metallic are its material's factors: the corpus's only real case
    # where the truth of those two is a single value, so the fit's answer there is a constant, not a map.
    from fitting.params import build_params
    from fitting.views import load_scene

    case = cc.REAL["duck_joint"]()
    if case is None:
        pytest.skip("shared assets absent")
    config = config_from_dict(case["config"])
    fitted = {fp.name: fp for fp in build_params(config.fit, mi.traverse(load_scene(config)), config.source)}
    assert [fitted[n].kind for n in ("roughness", "metallic", "base_color")] == ["constant", "constant", "map"]
    assert fitted["roughness"].truth.tolist() == [1.0] and fitted["metallic"].truth.tolist() == [0.0]
    assert fitted["base_color"].channels == 3 and np.ptp(fitted["base_color"].truth) > 0.3


# ---------------------------------------------------------------- the runner
def test_runner_reads_the_uncertainty_fields_and_says_na_without_them():
    bare = {"rmse_initial": 0.3, "rmse_seen": 0.1, "seen_fraction": 0.5, "kind": "map"}
    record = corpus.param_record(bare, 0.4)
    assert record["rmse_identifiable"] is None and record["calibration"] is None and record["model"] is None
    assert record["ratio"] == pytest.approx(4.0) and not record["above_start"]
    full = dict(bare, rmse_identifiable=0.04, identifiable_fraction=0.8, calibration={"within_2sigma": 0.93},
                model={"chosen": "regions"})
    record = corpus.param_record(full, 0.05)
    assert (record["rmse_identifiable"], record["identifiable_fraction"], record["calibration"],
            record["model"]) == (0.04, 0.8, 0.93, "regions")
    row = corpus.table_rows({"c": {"status": "completed", "pbrfit": {"seconds": 20.0},
                                   "params": {"roughness": corpus.param_record(bare, 0.4)}}})[0]
    assert row[4:9] == ("n/a", "n/a", "", "n/a", "n/a"), "no term named where the report gives none"
    wide = corpus.param_record(dict(full, unidentifiable_by={"information": 0.05, "ambiguity": 0.15}), 0.05)
    row = corpus.table_rows({"c": {"status": "completed", "pbrfit": {"seconds": 20.0}, "params": {"r": wide}}})[0]
    assert row[6] == "ambiguity 15%"
    tiny = corpus.param_record(dict(full, unidentifiable_by={"information": 0.002}), 0.05)
    row = corpus.table_rows({"c": {"status": "completed", "pbrfit": {"seconds": 20.0}, "params": {"r": tiny}}})[0]
    assert row[6] == "information <1%", "a share that rounds to nothing is not printed as 0 %"
    worse = corpus.param_record(dict(bare, rmse_seen=0.35), 0.4)
    assert worse["above_start"] and "above start" in corpus.table_rows(
        {"c": {"status": "completed", "pbrfit": {"seconds": 1.0}, "params": {"r": worse}}})[0][-1]


def test_runner_refuses_a_bad_command_line_in_one_line(capsys):
    assert corpus.main(["--cases", "atlas,nope"]) == 2
    assert corpus.main(["--seconds", "0"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2 and all(line.startswith("pbrfit: error: --") for line in lines)
    assert "'nope'" in lines[0]


def test_runner_adds_only_the_budget():
    table = corpus.case_table(cc.case_smooth(), 7)
    assert table["fit"] == {"params": ["roughness", "metallic"], "seconds": 7.0,
                            "iterations": corpus.ITERATIONS, "progress": False}
