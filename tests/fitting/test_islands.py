"""UV islands and island-aware resampling (fitting/islands.py): labels, no mixing across islands, the Dr.Jit
upsampling against the numpy one (values and gradient), and a fit on an atlas mesh."""
import numpy as np
import pytest

import materials  # noqa: F401  (first: libLLVM and the variant)
import drjit as dr
import mitsuba as mi
from scipy.sparse import coo_matrix

from fitting import fit
from fitting.islands import IslandAtlas, atlas_for, rasterise, triangle_islands
from fitting.resample import resize
from scenes.meshes import AtlasSphere, quad

from fit_fixtures import make_config

FINE = 64


def rectangle(u0, v0, u1, v1):
    """Two UV triangles of an axis-aligned rectangle."""
    a, b, c, d = (u0, v0), (u1, v0), (u1, v1), (u0, v1)
    return [[a, b, c], [a, c, d]]


def synthetic_atlas():
    """(triangles (F, 3, 2), expected island of each triangle): a rectangle, a triangle, a thin sliver
    narrower than a coarse texel, and a rectangle made of two halves that share an edge (their own
    corners, as a mesh split at a normal seam has): four islands, with gutters between them."""
    parts = [
        (rectangle(0.05, 0.05, 0.45, 0.30), 0),
        ([[(0.55, 0.08), (0.95, 0.08), (0.75, 0.45)]], 1),
        (rectangle(0.60, 0.60, 0.63, 0.95), 2),  # 0.03 wide: under one texel at 16²
        (rectangle(0.08, 0.55, 0.25, 0.92) + rectangle(0.25, 0.55, 0.42, 0.92), 3),
    ]
    triangles = np.array([t for tris, _ in parts for t in tris], np.float64)
    expected = np.array([island for tris, island in parts for _ in tris])
    return triangles, expected


def centre_inside(triangles, shape):
    """Reference labels: per texel centre, the triangle holding it (a slow, obvious loop)."""
    h, w = shape
    out = np.full(shape, -1)
    for i in range(h):
        for j in range(w):
            q = np.array([(j + 0.5) / w, (i + 0.5) / h])
            for f, (a, b, c) in enumerate(triangles):
                m = np.array([b - a, c - a]).T
                s, t = np.linalg.solve(m, q - a)
                if s >= -1e-9 and t >= -1e-9 and s + t <= 1 + 1e-9:
                    out[i, j] = f
    return out


@pytest.fixture(scope="module")
def atlas():
    triangles, _ = synthetic_atlas()
    return IslandAtlas.from_triangles(triangles, (FINE, FINE))


def per_island_constant(labels, gutter=9.0):
    """(h, w, 2): island k holds (0.1 + 0.2 k, 1 - 0.2 k); gutters hold ``gutter``."""
    k = labels.astype(np.float64)
    value = np.stack([0.1 + 0.2 * k, 1.0 - 0.2 * k], -1)
    value[labels < 0] = gutter
    return value


# ---------------------------------------------------------------- labels
def test_triangles_sharing_corners_form_one_island():
    triangles, expected = synthetic_atlas()
    islands = triangle_islands(triangles)
    assert len(np.unique(islands)) == 4
    for k in range(4):  # the same partition as the expected one (the numbering may differ)
        assert len(np.unique(islands[expected == k])) == 1
    assert len(np.unique([islands[expected == k][0] for k in range(4)])) == 4


def test_texels_take_the_island_of_the_triangle_holding_their_centre():
    triangles, expected = synthetic_atlas()
    islands = triangle_islands(triangles)
    labels = rasterise(triangles, islands, (32, 32))
    reference = centre_inside(triangles, (32, 32))
    covered = reference >= 0
    assert np.array_equal(labels >= 0, covered), "gutter texels are those no triangle covers"
    assert np.array_equal(labels[covered], islands[reference[covered]])


def test_sliver_and_coarse_labels_keep_every_island(atlas):
    assert atlas.count == 4
    for size in (32, 16, 8):
        coarse = atlas.labels((size, size))
        assert set(np.unique(coarse)) - {-1} == set(np.unique(atlas.fine_labels)) - {-1}, \
            f"an island vanished at {size}²"
    # A coarse texel's label is the island most of its fine island texels hold.
    coarse = atlas.labels((16, 16))
    block = atlas.fine_labels[8:12, 4:8]  # coarse texel (2, 1): inside the first rectangle
    assert coarse[2, 1] == np.bincount(block[block >= 0]).argmax()


def test_atlas_sphere_labels_match_its_island_map():
    """The corpus's atlas (54 islands): labels equal AtlasSphere.island_map up to numbering."""
    sphere = AtlasSphere(patches=3, gutter=0.12, quads=4, seed=9)
    found = atlas_for([sphere.mesh("atlas")], (64, 64))
    truth = sphere.island_map(64)
    assert found is not None and found.count == sphere.count
    assert np.array_equal(found.fine_labels < 0, truth < 0)
    pairs = set(zip(found.fine_labels[truth >= 0].tolist(), truth[truth >= 0].tolist()))
    assert len(pairs) == sphere.count, "one found island per true island, and the other way round"


def test_one_island_gets_no_atlas():
    """A plane whose UVs cover everything, and a primitive without mesh UVs: the plain resampling stays."""
    assert atlas_for([quad("plane")], (16, 16)) is None
    assert atlas_for([mi.load_dict({"type": "sphere"})], (16, 16)) is None


# ---------------------------------------------------------------- resampling
def test_per_island_constant_survives_down_and_up_exactly(atlas):
    fine = per_island_constant(atlas.fine_labels)
    covered = atlas.fine_labels >= 0
    for size in (32, 16, 8):
        coarse = atlas.resize(fine, (size, size))
        labels = atlas.labels((size, size))
        assert np.allclose(coarse[labels >= 0], per_island_constant(labels)[labels >= 0], rtol=0, atol=1e-12), \
            f"a coarse texel at {size}² mixed islands"
        back = atlas.resize(coarse, (FINE, FINE))
        assert np.allclose(back[covered], fine[covered], rtol=0, atol=1e-12), f"down to {size}² and up mixed islands"
    # The check has teeth: the plain resampling does mix them.
    plain = resize(resize(fine, (8, 8)), (FINE, FINE))
    assert np.abs(plain[covered] - fine[covered]).max() > 0.1


def test_the_ladder_up_never_mixes_islands(atlas):
    """Level to level (8² -> 16² -> 32² -> 64²), as Latents.set_level moves a latent."""
    value = atlas.resize(per_island_constant(atlas.fine_labels), (8, 8))
    for size in (16, 32, FINE):
        value = atlas.resize(value, (size, size))
        labels = atlas.labels((size, size))
        assert np.allclose(value[labels >= 0], per_island_constant(labels)[labels >= 0], rtol=0, atol=1e-12)


def test_gutters_are_padded_from_the_nearest_island(atlas):
    """A gutter texel reads the value of its nearest island texel (so a lookup at a border stays in-island)."""
    from scipy import ndimage

    fine = per_island_constant(atlas.fine_labels)
    back = atlas.resize(atlas.resize(fine, (16, 16)), (FINE, FINE))
    gutter = atlas.fine_labels < 0
    _, (rows, cols) = ndimage.distance_transform_edt(gutter, return_indices=True)
    nearest = per_island_constant(atlas.fine_labels[rows, cols])
    assert np.allclose(back[gutter], nearest[gutter], rtol=0, atol=1e-12)


def test_smooth_map_within_an_island_is_interpolated(atlas):
    """Inside an island, away from its border, the island-aware upsampling is the plain bilinear one."""
    y, x = np.mgrid[0:16, 0:16] / 16.0
    coarse = (0.3 + 0.4 * x + 0.2 * y)[..., None]
    up, plain = atlas.resize(coarse, (FINE, FINE)), resize(coarse, (FINE, FINE))
    interior = np.zeros((FINE, FINE), bool)
    interior[8:16, 8:24] = True  # deep inside the first rectangle (u 0.05-0.45, v 0.05-0.30)
    assert np.all(atlas.fine_labels[interior] == atlas.fine_labels[10, 10])
    assert np.allclose(up[interior], plain[interior], atol=1e-12)


# ---------------------------------------------------------------- Dr.Jit
def operator_matrix(atlas, coarse_shape):
    index, weight = atlas.upsample_operator(coarse_shape, atlas.fine_shape)
    rows = np.repeat(np.arange(len(index)), 4)
    n = coarse_shape[0] * coarse_shape[1]
    return coo_matrix((weight.ravel(), (rows, index.ravel())), shape=(len(index), n)).tocsr()


def test_drjit_upsampling_equals_numpy_and_its_gradient_is_the_transpose(atlas):
    rng = np.random.default_rng(5)
    coarse = rng.uniform(0, 1, (16, 16, 3))
    x = mi.TensorXf(coarse.astype(np.float32))
    dr.enable_grad(x)
    fine = atlas.to_fine(x)
    assert tuple(fine.shape) == (FINE, FINE, 3)
    expected = atlas.resize(coarse, (FINE, FINE))
    assert np.allclose(fine.numpy(), expected, atol=1e-6)
    # d/dx sum(g * U x) = U^T g: the adjoint of the gathers is a scatter-add.
    g = rng.normal(size=(FINE, FINE, 3))
    dr.backward(dr.sum(fine.array * mi.Float(g.astype(np.float32).ravel())))
    m = operator_matrix(atlas, (16, 16))
    reference = (m.T @ g.reshape(-1, 3)).reshape(16, 16, 3)
    assert np.allclose(dr.grad(x).numpy(), reference, atol=1e-4)
    assert np.abs(reference).max() > 1  # a gradient that is there, not zeros compared with zeros


def test_finest_level_passes_through(atlas):
    x = mi.TensorXf(np.ones((FINE, FINE, 1), np.float32))
    assert atlas.to_fine(x) is x


def test_a_grid_finer_than_the_atlas_passes_through(atlas):
    # A region model's answer lives on its partition's grid, finer than the ladder's last level: brought "up"
    # to the finest level it would be point-sampled, and judged at a resolution it was not refitted at.
    x = mi.TensorXf(np.random.default_rng(0).random((4 * FINE, 4 * FINE, 2)).astype(np.float32))
    assert atlas.to_fine(x) is x


# ---------------------------------------------------------------- a fit
def test_fit_on_an_atlas_mesh_renders_coarse_levels_within_islands(tmp_path):
    sphere = AtlasSphere(patches=1, gutter=0.12, quads=2, seed=1)  # 6 islands on a 3 x 3 grid
    roughness = sphere.bake(lambda p: 0.3 + 0.3 * (p[:, 1] > 0), 16)
    from scenes.images import bitmap_texture

    bsdf = {"type": "principled", "base_color": {"type": "rgb", "value": [0.8, 0.6, 0.3]}, "metallic": 1.0,
            "roughness": bitmap_texture(roughness, "linear", 1)}
    scene = {"ball": sphere.mesh("ball", bsdf)}
    config = make_config(scene, ["roughness"], res=16, views=4, iterations=8, start_resolution=4,
                         max_resolution=16, islands=True)
    result = fit(config, tmp_path / "out")
    assert result.status == "completed"
    entry = result.report["params"]["roughness"]
    assert entry["uv_islands"] == 6 and entry["ladder"] == [4, 8, 16]
    answer = result.maps["roughness"]
    assert answer.shape[:2] == (16, 16), "the fit climbed the ladder to its finest level"
    assert np.all(np.isfinite(answer)) and np.all((answer >= 0) & (answer <= 1))
    assert np.isfinite(entry["rmse_seen"])


def test_problem_gives_an_atlas_map_its_islands_and_renders_coarse_levels_at_the_finest():
    from fitting.latents import Latents
    from fitting.problem import Problem
    from fitting.step import render_loss
    from fitting import losses
    from scenes.images import bitmap_texture

    sphere = AtlasSphere(patches=1, gutter=0.12, quads=2, seed=1)
    bsdf = {"type": "principled", "roughness": bitmap_texture(np.full((16, 16, 1), 0.4, np.float32), "linear", 1)}

    def config(**options):
        return make_config({"ball": sphere.mesh("ball", bsdf)}, ["roughness"], res=16, views=2,
                           start_resolution=4, max_resolution=16, **options)

    assert Problem.build(config(islands=False)).fitted[0].islands is None, "off: the plain resampling"
    problem = Problem.build(config())
    fp = problem.fitted[0]
    assert fp.islands is not None and fp.islands.count == 6
    latents = Latents(problem.fitted, 0.8, 0.99)
    latents.set_physical(fp, problem.start_value(fp), 0)
    render_loss(problem, latents, [0, 1], 2, 0, 0, losses.l2)
    assert tuple(problem.params[fp.key].shape)[:2] == fp.islands.fine_shape, "a coarse level is put at the finest"
    assert np.any(dr.grad(latents.latent(fp.key)).numpy() != 0), "the gradient reaches the coarse latent"


def test_an_answer_finer_than_the_atlas_is_put_at_its_own_grid():
    # What the judge renders for a region model (``Problem.put_physical``) must be the texture the refit
    # optimised (``FittedParam.scene_value`` at the partition's grid), not its samples at the ladder's finest.
    from fitting.problem import Problem
    from scenes.images import bitmap_texture

    sphere = AtlasSphere(patches=1, gutter=0.12, quads=2, seed=1)
    bsdf = {"type": "principled", "roughness": bitmap_texture(np.full((64, 64, 1), 0.4, np.float32), "linear", 1)}
    problem = Problem.build(make_config({"ball": sphere.mesh("ball", bsdf)}, ["roughness"], res=16, views=2,
                                        start_resolution=4, max_resolution=16, islands=True))
    fp = problem.fitted[0]
    assert fp.islands is not None and fp.islands.fine_shape == (16, 16)
    stripes = np.zeros((64, 64, 1))
    stripes[:, ::2] = 1.0  # detail that sampling at 16² would alias to a constant
    problem.put_physical({fp.key: stripes})
    put = np.asarray(problem.params[fp.key].numpy())
    assert put.shape[:2] == (64, 64)
    assert np.allclose(put, stripes)


def test_the_switch_must_be_a_boolean():
    from fitting import ConfigError

    with pytest.raises(ConfigError, match="fit.islands"):
        make_config({"ball": quad("ball")}, ["roughness"], islands="yes")


# ---------------------------------------------------------------- the metric grid
def test_the_metric_grid_scores_each_texel_within_its_own_island(atlas):
    from fitting.metrics import IslandGrid, grid_rmse

    labels = atlas.fine_labels
    truth = per_island_constant(labels, gutter=9.0)[..., :1]
    grid = IslandGrid(labels, (8, 8))
    on_grid = grid.mean(truth)
    surface = grid.surface
    # Each grid texel holds its own island's value, never a blend with another island or the gutters' fill.
    expected = per_island_constant(grid.labels, gutter=9.0)[..., :1]
    assert np.allclose(on_grid[surface], expected[surface])
    plain = resize(truth, (8, 8))
    assert np.abs(plain[surface] - expected[surface]).max() > 0.5, "the plain box blends islands and gutters"
    # A grid texel with no island texel is no surface: none is scored there.
    assert not surface[grid.labels < 0].any() and surface[grid.labels >= 0].all()
    # The truth itself, at the texture's resolution, scores 0; a map on the grid is compared texel for texel.
    assert grid_rmse(grid.answer(truth), on_grid, surface)["rmse"] < 1e-12
    assert np.allclose(grid.answer(on_grid), on_grid)
    # A constant is scored against every island's texels (0.1, 0.3, 0.5, 0.7), not against their blend.
    constant = np.full((8, 8, 1), 0.4)
    error = grid_rmse(constant, on_grid, surface)["rmse"]
    assert error == pytest.approx(np.sqrt(np.mean((expected[surface] - 0.4) ** 2)))


def test_an_atlas_problem_scores_its_maps_within_islands_whatever_the_fit_resamples():
    from fitting.problem import Problem
    from scenes.images import bitmap_texture

    sphere = AtlasSphere(patches=1, gutter=0.12, quads=2, seed=1)  # 6 islands on a 3 x 3 grid
    labels = sphere.island_map(64)
    truth = np.where(labels >= 0, 0.2 + 0.12 * np.maximum(labels, 0), 0.0)[..., None].astype(np.float32)
    bsdf = {"type": "principled", "roughness": bitmap_texture(truth, "linear", 1)}
    for islands in (True, False):
        problem = Problem.build(make_config({"ball": sphere.mesh("ball", bsdf)}, ["roughness"], res=16, views=4,
                                            start_resolution=4, max_resolution=8, islands=islands))
        fp = problem.fitted[0]
        assert fp.metric_islands is not None, "the metric is the scene's, on or off"
        assert fp.metric_shape == (8, 8)
        seen = fp.metric_coverage > 0
        assert seen.any() and not seen[~fp.metric_islands.surface].any()
        # The truth brought down within its islands scores 0; the plain box of the truth (gutters at 0) does not.
        within = fp.metric_islands.mean(truth)
        assert problem.map_errors({fp.key: within})["roughness"] < 1e-9
        assert problem.map_errors({fp.key: resize(truth, (8, 8))})["roughness"] > 0.02
        if islands:  # a coarse level is scored as the fit renders it: brought to the finest within islands
            coarse = fp.islands.resize(within, (4, 4))
            plain = fp.metric_islands.answer(coarse)  # bilinear onto the grid, across islands
            seen_error = problem.map_errors({fp.key: coarse})["roughness"]
            assert seen_error < 0.8 * float(np.sqrt(np.mean((plain - within)[seen] ** 2)))  # 0.057 against 0.094
        # A constant is scored against every texel of the islands.
        value = np.asarray(fp.truth_metric)[seen]
        expected = float(np.sqrt(np.mean((value - 0.4) ** 2)))
        assert problem.map_errors({fp.key: np.array([0.4])})["roughness"] == pytest.approx(expected)
