"""An uncertainty for every fitted texel: a Laplace approximation from the views' pixel derivatives.

Model: each target pixel channel is the render plus Gaussian noise of variance
``s²`` (target noise, render noise and what the model cannot explain). Around
the answer, the negative log-likelihood's Gauss-Newton curvature for texel
``i`` is ``H_i = sum_p (dI_p / d theta_i)² / s²`` over every pixel of every
fitted view, and with the prior that a value is anywhere in its range (a
uniform, of variance ``(hi - lo)² / 12``) the posterior standard deviation is
``sigma_i = (H_i + 12 / (hi - lo)²)^-1/2``. A texel that no pixel sees gets the
prior's spread; one the lighting cannot reveal (its derivative is zero)
likewise.

The diagonal ``sum_p J_pi²`` is estimated without forming the Jacobian: for a
random-sign image ``z`` (+-1 per pixel channel), backpropagating ``sum(z * I)``
gives ``J^T z``, and ``E[(J^T z)_i²] = sum_p J_pi²``. Monte Carlo noise in each
derivative would bias a square upwards (a noisy texel would look certain), so
each probe is differentiated twice with independent adjoint seeds and the
*product* of the two is averaged: its expectation is the square of the true
derivative. ``s²`` is the mean squared residual of the answer on the fitted
views (so a model that cannot explain the images widens every sigma).

The noise is not the same in every pixel: a highlight's Monte Carlo noise is many times a diffuse pixel's, and
the background (the environment seen directly, drawn alike by the fit and its target) has little, yet it counts
in the mean ``s²``. The fit minimises an unweighted squared error, and that answer's variance is the sandwich
``sum_p J_p² s_p² / (sum_p J_p²)²``, which is ``s² / sum_p J_p²`` only where every pixel is as noisy as the mean.
So each pixel's ``s_p²`` is estimated too (``pixel_noise``: the residuals' mean square less the renders' own
spread, over 4 x 4 tiles), a third adjoint of every probe carries ``s_p² z``, and its product with the first two
gives ``sum_p J_p² s_p²``; the texel's information is divided by the ratio (``heteroscedastic_factor``), and a
parameter's as a whole likewise from its forward-mode tangents. Measured on the corpus's fits, their estimates
held fixed: docs/fitting.md, "Each pixel's own noise".

Between parameters of one material the curvature is not diagonal: a metal whose base colour absorbs the
difference can render like a dielectric, and a texel's metallic is then pinned only *given* its base colour.
The same probes give the cross terms: on a common grid (the coarsest of the material's maps, at most
``JOINT_GRID`` a side), each probe's gradients of all the material's maps, summed into its cells, form a vector
``g`` per cell, and ``E[g gᵀ]`` (again the product of two independent estimates) is the cell's block of the
Gauss-Newton matrix. A parameter's marginal variance in that block over its variance given the others,
``[H⁻¹]_aa · H_aa >= 1``, widens its texels' sigma (``JOINT_INFLATION`` caps one cell's factor). A block this
few probes estimate is noisy, and that factor of a noisy block is biased upwards (noise off the diagonal reads as
coupling), so each cell's block is the mean of its 3 x 3 cells' and its off-diagonal terms are kept in the share
that stands out of their own noise (``significant_block``; measured on the corpus's fits in docs/fitting.md, "The
coupling's own noise"). Measured on WaterBottle with its base colour unknown (docs/fitting.md): factors
2.7 / 5.9 / 6.6 for roughness / metallic / base colour, the base colour's calibration 0.54 -> 0.95; but a
metallic flipped into the other basin (metal for dielectric) stays confidently wrong: a local curvature cannot
see another minimum.

The same holds for each parameter moved as a whole (a constant's one value, a map's mean): the probes' sums over
every texel of each of a material's parameters (maps and constants) form one ``D x D`` block, and its factor
widens the constant's sigma (``Uncertainty.whole_inflation``). A region's constant is then at least as uncertain
as the whole parameter's information, so coupled, over its share of it (``fitting.regions.fit_regions``,
``Uncertainty.coupled_whole_variance``): a region's least squares over its texels treat each as independent
evidence, and a difference the other parameters absorb is common to all of them. Measured on the same answers
with and without both (docs/fitting.md, "Two more terms in the uncertainty"): no figure of ``piecewise``,
``two_sided_plane_joint`` or ``waterbottle_sky`` moved; TwoSidedPlane's joint metallic regions stay 0.06 off
with a sigma of 0.02, a bias no local curvature sees. A parameter's own curvature as a whole comes from exact
forward-mode directions (``fitting.forward``); where Dr.Jit refuses those renders (another live scene holds
gradient-tracking values), it comes from the random probes instead, with a line in ``Uncertainty.notes`` (and
so in the report's warnings) saying so.

Moving the others as wholes is not every way they trade with one value: a metallic made larger darkens each
texel's diffuse by a share of that texel's own base colour, which the base colour scaled up by the same share gives
back, and where the base colour varies, moving all its texels alike does not. So one value's sigma is also coupled
with its material's maps *scaled* (every texel moved by its own value; ``WholeTrades``), from exact tangent images
of those directions and of the wholes (the product of two independent renders per entry, no probes), and takes the
larger of the two factors (``relative_inflation``). Only one value's sigma: a region's floor
(``coupled_whole_variance``) keeps the wholes' factor, as its texels carry their cells' trades in their own sigma.
Measured on TwoSidedPlane with its base colour unknown (docs/fitting.md, "A constant beside a map"): its metallic
constant, 0.0107 off the truth with a sigma of 0.0035 (no texel within 2 sigma), gets the factor's cap, 25, from
the base colour scaled (1.09 from the wholes alone), and a sigma of 0.0055 (every texel within 2 sigma).
A constant is coupled, last, with each texel of its material's maps one at a time (``texel_coupling``: the
maps' gradients of the constant's own tangent images give its cross-curvature with every texel, and the Schur
complement with each texel's variance its marginal precision); its sigma takes the largest of the three factors.
Measured on the course's metalness sphere with its diffuse fitted too (docs/fitting.md, "A constant beside each
texel of a map"): the diffuse's red, 0.063 off with a sigma of 0.007, gets the cap and a sigma of 0.033.

Between neighbouring texels of one map the curvature is not diagonal either: a pixel's lookup blends four
texels, and where a texel is smaller than what the views resolve, the views pin the mean of a neighbourhood
but not how it splits among its texels (a sub-pixel stripe, a 256² map seen by 128² views). The same probes give
the curvature of moving a 2 x 2 tile together, ``1ᵀ H_T 1``; against the sum of its texels' own curvatures its
ratio is ``1 + 3 rho`` for tiles whose texels are equally correlated (``rho`` = 0: each texel pinned by itself;
1: only their sum). Both sums are pooled over the 3 x 3 tiles around (``NEIGHBOUR_POOL``: a ratio of a few dozen
probe products is noisy), and a texel's variance is that tile's marginal under the uniform prior ``p``:
``[H_T⁻¹]_ii = 1/4 / (h (1 + 3 rho) + p) + 3/4 / (h (1 - rho) + p)`` for ``h`` its own curvature, which is
``1 / (h + p)`` at ``rho = 0`` and three quarters of the prior's where ``h (1 - rho)`` is small against ``p``
(``rho`` is capped at 0.999: at most 750 times a texel's own variance). Left out: tiles beyond 2 x 2
(a texel far below the views' resolution is then still understated by the 2 x 2 marginal's bound).

A map answered by constants per region (``fitting.regions``) is as uncertain as each region's own distance from the
optimum, which the regions' least squares over the texels' sigmas average away as if each texel's were its own: it
is measured at the answer (``region_distances``), the gradient summed over the region over the curvature of moving
it together, which the same probes give (``_neighbour_products``, ``_region_curvature``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import drjit as dr
import mitsuba as mi

from .forward import ForwardModeRefused, tangent_image
from .params import material_of
from .resample import resize

#: How far an exponential average (decay d) of iterates that are correlated over about 1 / (1 - beta1) steps
#: wanders, relative to the iterates' own spread: sqrt((1 - d) / (1 + d) / (1 - beta1)) = 0.36 at d = 0.95,
#: beta1 = 0.8 (the defaults).
AVERAGE_WANDER = 0.36
#: Independent estimates of the residual's gradient; the mean of their pairwise products estimates its square.
GRADIENT_ESTIMATES = 3
#: The longest side of the grid on which the parameters of one material are coupled (their cells' blocks).
JOINT_GRID = 32
#: The largest factor by which one cell's coupling may multiply a variance (the block is estimated from a few
#: dozen probes; a factor of 25 already widens a sigma five-fold, to most of a range).
JOINT_INFLATION = 25.0
#: A parameter whose median texel's variance its coupling multiplies by this much (a correlation of 0.87 with the
#: others) gets a warning line: the views pin it only given the others.
COUPLING_WARNING = 4.0
#: A metallic map whose regions where a metal and a dielectric render alike (``fitting.flips``) cover this share of
#: it gets a warning line.
AMBIGUOUS_WARNING = 0.1
#: The coupling blocks pooled over neighbouring cells and their off-diagonal terms kept by their significance
#: (``significant_block``); False: each cell's block as its probes estimate it.
SIGNIFICANT_COUPLING = True
#: Cells pooled on each side of a coupling block ((2k+1)² cells; ``significant_block``).
COUPLING_POOL = 1
#: One value of a parameter is also coupled with its material's maps scaled, each texel by its own value, from exact
#: tangents (``WholeTrades``); False: only with the others moved as wholes (the probes' block).
RELATIVE_TRADES = True
#: A constant is also coupled with each texel of its material's maps, one at a time (``texel_coupling``); False: only
#: with the maps moved as wholes and scaled.
TEXEL_TRADES = True
#: A map answered by constants per region (``fitting.regions``) is also as uncertain as each region's own
#: Gauss-Newton step at the answer (``region_distances``): the regions' least squares average their texels' distances
#: as if independent, and a lag the region shares does not average away (measured: the metal of WaterBottle fitted
#: with its base colour, 0.97 where the truth is 0.99, its sigma 0.006, 8 % of its texels within 2 sigma;
#: docs/fitting.md, "A region's own distance from the optimum"). False: the regions' sigma without it, as before.
REGION_DISTANCE = True
#: Texels apart (each way) whose probe products count towards a region's curvature (``_neighbour_products``): a
#: pixel's samples blend texels within its footprint, wider than one texel where the texels are smaller than it.
REGION_NEIGHBOURS = 2
#: Tiles (2 x 2 texels) pooled on each side when estimating a map's neighbour correlation: (2k+1)² tiles.
NEIGHBOUR_POOL = 1
#: Texels pooled on each side for the curvature under a map's Gauss-Newton step (``pooled_curvature``): the mean over
#: (2k+1)² texels; 0: each texel's own. A texel's curvature is the mean of a few dozen probe products (a relative
#: noise of at least 0.29 from 24), and the step's square divides by its square, so a texel whose curvature the
#: probes happened to understate reads as far from the optimum (``benchmarks/step_check.py``). Off: measured, pooled
#: it halved the distance's share and moved the identifiable fraction by under 2 points, but the region models,
#: which weigh the map's texels by their sigma, came out further from the truth (docs/fitting.md, "The step's
#: curvature pooled").
DISTANCE_POOL = 0
#: The same for the curvature of a map's information (its posterior variance); 0: each texel's own. Off: measured,
#: pooled it made the best-seen texels of a smooth roughness more overconfident still (docs/fitting.md, "The step's
#: curvature pooled").
INFORMATION_POOL = 0
#: A texel is *identifiable* when its sigma is at most this fraction of its range.
IDENTIFIABLE_SIGMA = 0.05
#: The terms a sigma's variance is made of, as the report names them (``summarise``'s ``unidentifiable_by``):
#: the views' information (curvature, pixel noise, coupling; for a parameter held at its start, the prior it
#: keeps), the answer's distance from the data's optimum (the Gauss-Newton step) or, where larger, the wander of
#: the iterates' average (the sigma takes the larger of the two), the spread a simpler model leaves in the map's
#: resolved texels (regions, a coarser map, a constant), and the difference to candidates the views did not tell
#: apart from the chosen one (``fitting.select``).
SIGMA_TERMS = ("information", "distance", "wander", "model_spread", "resolution", "ambiguity")
#: The noise is taken pixel by pixel (the sandwich variance of the least-squares answer, see
#: ``heteroscedastic_factor``); False: one noise variance for every pixel (the Laplace approximation alone).
HETEROSCEDASTIC = True
#: Pixels per side of the tiles over which each pixel's residual variance is averaged (one pixel's estimate, from
#: three renders, is too noisy to weight with).
NOISE_TILE = 4
#: The range of the factor by which a texel's own pixels' noise scales its variance against the mean pixel's (a
#: ratio of two sums of probe products, noisy where few pixels see the texel). Never below 1: the mean pixel's
#: noise already leaves out the answer's own error beyond the curvature (identifiable texels 2.4-8.9 sigma off on
#: the rows that miss their calibration), and where the quieter pixels narrowed a sigma the calibration fell
#: (``dark`` 1.0 -> 0.89, measured on the same estimates; with the floor, 1.0).
NOISE_FACTOR_RANGE = (1.0, 25.0)


@dataclass
class Uncertainty:
    sigma: dict  # key -> sigma (physical units), shaped like the answer: everything the answer may be off by
    constant_sigma: dict  # key -> (C,): sigma of one value per channel for the whole parameter (its own curvature)
    constant_information: dict  # key -> (C,): that sigma from the views' information alone (no distance term)
    inflation: dict  # key -> array like the answer: the factor (>= 1) on each variance from the material's other maps
    noise_variance: float  # s², per pixel channel
    seconds: float
    correlation: dict = None  # key -> array like the answer: rho, each texel's correlation with its 2 x 2 tile
    whole_inflation: dict = None  # key -> (C,): the factor on the variance of the parameter moved as a whole
    notes: list = None  # lines for the report's warnings: what the analysis could not do as designed, and why
    #: key -> float: the noise of the pixels that see the parameter against the mean pixel's, each pixel weighted by
    #: how much it sees of it (``sum J² s_p² / (sum J² · s²)`` over every texel; unclipped; ``heteroscedastic_factor``)
    noise_factor: dict = None
    #: key -> (C,): the factor on one value's variance from its material's others moved as wholes and scaled
    #: (``WholeTrades``): ``constant_sigma`` takes the larger of it and ``whole_inflation``
    relative_inflation: dict = None
    #: key -> {term: variance like the answer}: what ``sigma``'s variance is made of, before the prior's cap
    #: (``SIGMA_TERMS``: "information", the views' curvature with the pixels' noise and the coupling; "distance" or
    #: "wander", how far the answer may still be from the data's optimum, ``distance_terms``)
    terms: dict = None
    #: key -> {term: (C,)}: the same for ``constant_sigma``
    constant_terms: dict = None
    #: key -> {partition name: (R, C)}: the curvature of moving each region's texels together (``_region_curvature``),
    #: for the distance of a region model's constants from the optimum (``region_distances``)
    region_curvature: dict = None
    #: key -> (C,): a constant's factor from its trades with each texel of its material's maps (``texel_coupling``);
    #: ``constant_sigma`` takes the largest of it, ``whole_inflation`` and ``relative_inflation``
    texel_inflation: dict = None

    def coupled_whole_variance(self) -> dict:
        """key -> (C,): the information's variance of each parameter moved as a whole, times its coupling factor
        (not how far the answer may be from the optimum: a region's share of that is not the whole's over its
        share of the information)."""
        factors = self.whole_inflation or {}
        return {key: np.asarray(value, np.float64) ** 2 * factors.get(key, 1.0)
                for key, value in self.constant_information.items()}


class WholeTrades:
    """One material's parameters each moved as one value, against every way its other parameters may move as
    wholes: each one's value (all texels together) and, for a map, its texels scaled by the same share (the
    direction ``theta`` itself). The block of those directions comes from their exact tangent images, the product
    of two independent renders per entry (``_constant_directions``, ``_relative_directions``).

    Why the scaled direction: a metallic made larger darkens the diffuse of each texel by a share of its own base
    colour, which the base colour scaled up by the same share gives back; where the base colour varies, the base
    colour moved all texels alike does not (its block with the metallic's value barely couples). So a constant
    (or a map's constant candidate) is pinned only by what tells it apart from both."""

    def __init__(self, group, answers: dict):
        self.directions = []  # (key, channel, "value" | "scale")
        self.priors = []  # each direction's prior precision: the uniform prior's, moved along it
        for fp in group:
            span2 = (fp.mapping.hi - fp.mapping.lo) ** 2
            for c in range(fp.channels):
                self.directions.append((fp.key, c, "value"))
                self.priors.append(12.0 / span2)
        for fp in group:
            if fp.kind != "map":
                continue
            values = np.asarray(answers[fp.key], np.float64).reshape(-1, fp.channels)
            span2 = (fp.mapping.hi - fp.mapping.lo) ** 2
            for c in range(fp.channels):
                self.directions.append((fp.key, c, "scale"))
                self.priors.append(12.0 / span2 * float(np.sum(values[:, c] ** 2)))
        self.keys = [fp.key for fp in group]
        self.channels = {fp.key: fp.channels for fp in group}
        n = len(self.directions)
        self.block = np.zeros((n, n))

    @property
    def maps(self) -> set:
        return {key for key, _, kind in self.directions if kind == "scale"}

    def add(self, values: dict, scales: dict):
        """One view's tangents: ``values`` {(key, c): [t, t]} of the wholes, ``scales`` {(key, c): [t, t]} of the
        maps scaled."""
        pairs = [(values if kind == "value" else scales)[key, c] for key, c, kind in self.directions]
        for i, (a0, a1) in enumerate(pairs):
            for j in range(i, len(pairs)):
                b0, b1 = pairs[j]
                entry = 0.5 * (float(np.sum(a0 * b1)) + float(np.sum(a1 * b0)))
                self.block[i, j] += entry
                if j != i:
                    self.block[j, i] += entry

    def factors(self, noise: float) -> dict:
        """{key: (C,)} the factor (>= 1, at most ``JOINT_INFLATION``) on each parameter's variance as one value,
        its own other directions left out (a constant has none; a map's constant candidate is the map held flat)."""
        out = {}
        priors = np.asarray(self.priors)
        for key in self.keys:
            keep = [i for i, (k, _, kind) in enumerate(self.directions) if k != key or kind == "value"]
            h = self.block[np.ix_(keep, keep)] / noise
            factor = inflation_from_blocks(h[None], priors[keep])[0]
            out[key] = np.array([factor[keep.index(self.directions.index((key, c, "value")))]
                                 for c in range(self.channels[key])])
        return out


def _leaves(problem, answers: dict):
    """The answer put into the scene as gradient-tracking leaves, one per fitted key."""
    leaves, widths = {}, {}
    for fp in problem.fitted:
        array = np.ascontiguousarray(np.asarray(answers[fp.key], np.float32))
        value = fp.scene_value(mi.TensorXf(array))
        leaf = dr.detach(value)
        dr.enable_grad(leaf)
        leaves[fp.key] = leaf
        if fp.kind == "map":
            widths[fp.key] = array.shape[1]
    problem.put(leaves, widths)
    return leaves


def residual_gradient(problem, leaves, shapes, sensor, target, spp: int, seed: int) -> tuple:
    """(residual (H, W, C) numpy, {key: J^T r}): one render of ``sensor`` at the answer the ``leaves`` hold (seeds
    ``seed`` and ``seed + 1`` for its adjoint) and the gradient of half its squared residual."""
    image = mi.render(problem.scene, problem.params, sensor=sensor, spp=spp, seed=seed, seed_grad=seed + 1)
    r = image - target
    dr.backward(0.5 * dr.sum(dr.square(r).array))
    found = {fp.key: _grad_of(fp, leaves[fp.key], shapes[fp.key]) for fp in problem.fitted}
    for leaf in leaves.values():
        dr.clear_grad(leaf)
    return np.asarray(dr.detach(r).numpy(), np.float64), found


def probe_gradients(problem, leaves, shapes, sensor, probe_images, spp: int, seed: int) -> list:
    """[{key: J^T p}] for each probe image ``p``: renders at one primal seed (``seed``) with independent adjoint
    seeds, so that the products of two estimates carry no Monte Carlo noise of their own on average."""
    found = []
    for half, probe in enumerate(probe_images):
        image = mi.render(problem.scene, problem.params, sensor=sensor, spp=spp, seed=seed,
                          seed_grad=seed + 500_000 + half)
        dr.backward(dr.sum((image * probe).array))
        found.append({fp.key: _grad_of(fp, leaves[fp.key], shapes[fp.key]) for fp in problem.fitted})
        for leaf in leaves.values():
            dr.clear_grad(leaf)
    return found


def _grad_of(fp, leaf, shape) -> np.ndarray:
    """d/d(answer) from the scene leaf's gradient, reshaped like the answer (a constant sums its 2 x 2 map)."""
    g = np.asarray(dr.grad(leaf).numpy(), np.float64)
    if fp.kind == "constant":
        g = g.reshape(-1, fp.channels).sum(axis=0) if g.size != fp.channels else g.ravel()
    return g.reshape(shape)


def _by_material(fitted) -> list[list]:
    """Fitted parameters grouped by material, groups of two or more."""
    groups = {}
    for fp in fitted:
        groups.setdefault(material_of(fp.key), []).append(fp)
    return [group for group in groups.values() if len(group) > 1]


def coupled_maps(problem) -> list[list]:
    """The fitted maps grouped by material, groups of two or more (their texels trade against each other)."""
    return _by_material(fp for fp in problem.fitted if fp.kind == "map")


def material_groups(problem) -> list[list]:
    """The fitted parameters, maps and constants, grouped by material: groups of two or more (each moved as a
    whole trades against the others)."""
    return _by_material(problem.fitted)


def joint_grid(shapes) -> tuple[int, int]:
    """The coarsest of ``shapes`` (h, w, ...), at most ``JOINT_GRID`` on its longer side."""
    h, w = min(int(shape[0]) for shape in shapes), min(int(shape[1]) for shape in shapes)
    scale = min(1.0, JOINT_GRID / max(h, w))
    return max(1, int(round(h * scale))), max(1, int(round(w * scale)))


def cell_sums(gradient: np.ndarray, grid) -> np.ndarray:
    """(h * w, C): a map's gradient (H, W, C) summed into the cells of ``grid`` (the derivative with respect to
    moving all of a cell's texels together)."""
    g = np.asarray(gradient, np.float64)
    g = g.reshape(*g.shape[:2], -1)
    factor = g.shape[0] * g.shape[1] / float(grid[0] * grid[1])
    return (resize(g, grid) * factor).reshape(grid[0] * grid[1], -1)


def tile_sums(values: np.ndarray, tile: int = 2) -> np.ndarray:
    """(ceil(H/tile), ceil(W/tile), C): a map's values (H, W, C) summed over its ``tile`` x ``tile`` tiles (an edge
    that does not fill a tile is a smaller tile of its own)."""
    v = np.asarray(values, np.float64)
    v = v.reshape(*v.shape[:2], -1)
    h, w = v.shape[:2]
    padded = np.zeros((-(-h // tile) * tile, -(-w // tile) * tile, v.shape[2]))
    padded[:h, :w] = v
    return padded.reshape(padded.shape[0] // tile, tile, padded.shape[1] // tile, tile, -1).sum(axis=(1, 3))


def _pooled(values: np.ndarray, k: int) -> np.ndarray:
    """Sums over the (2k+1)² neighbourhood of every cell of an (h, w, C) grid (edges: the cells that exist)."""
    if k <= 0:
        return values
    padded = np.pad(values, ((k, k), (k, k), (0, 0)))
    c = padded.cumsum(axis=0).cumsum(axis=1)
    c = np.pad(c, ((1, 0), (1, 0), (0, 0)))
    n = 2 * k + 1
    return c[n:, n:] - c[:-n, n:] - c[n:, :-n] + c[:-n, :-n]


def pooled_curvature(curvature: np.ndarray, k: int) -> np.ndarray:
    """A map's curvature (H, W, C), each texel's as the mean over the (2k+1)² texels around it (at the map's edges,
    over the texels that exist; ``k`` = 0: its own), negative estimates as zero: the denominator of its Gauss-Newton
    step (``DISTANCE_POOL``) and of its information (``INFORMATION_POOL``)."""
    h = np.maximum(np.asarray(curvature, np.float64), 0.0)
    if k <= 0 or h.ndim < 2:
        return h
    grid = h.reshape(*h.shape[:2], -1)
    mean = _pooled(grid, k) / _pooled(np.ones((*grid.shape[:2], 1)), k)
    return mean.reshape(h.shape)


def neighbour_correlation(tile_curvature: np.ndarray, texel_curvature: np.ndarray) -> np.ndarray:
    """(H, W, C) ``rho`` in [0, 1) of every texel: from its tile's pooled ``1ᵀ H_T 1`` (``tile_curvature``,
    (ceil(H/2), ceil(W/2), C)) against its texels' pooled own curvatures (``texel_curvature``, (H, W, C))."""
    texel = np.maximum(np.asarray(texel_curvature, np.float64), 0.0)
    texel = texel.reshape(*texel.shape[:2], -1)
    together = _pooled(np.maximum(tile_curvature, 0.0), NEIGHBOUR_POOL)
    apart = _pooled(tile_sums(texel), NEIGHBOUR_POOL)
    ratio = np.where(apart > 0, together / np.maximum(apart, 1e-300), 1.0)
    rho = np.clip((ratio - 1.0) / 3.0, 0.0, 0.999)
    h, w = texel.shape[:2]
    return np.repeat(np.repeat(rho, 2, axis=0), 2, axis=1)[:h, :w].reshape(np.shape(texel_curvature))


def tile_marginal_variance(h: np.ndarray, rho: np.ndarray, prior: float) -> np.ndarray:
    """A texel's marginal variance in an equicorrelated 2 x 2 tile: curvature ``h`` each, correlation ``rho``,
    the uniform prior's precision ``prior`` on every texel (eigenvalues h (1 + 3 rho) + p once, h (1 - rho) + p
    thrice)."""
    return 0.25 / (h * (1.0 + 3.0 * rho) + prior) + 0.75 / (h * (1.0 - rho) + prior)


def inflation_from_blocks(blocks: np.ndarray, prior: np.ndarray) -> np.ndarray:
    """(N, D) factors ``[H⁻¹]_dd · H_dd`` of the cells' blocks ``H = blocks + diag(prior)`` (N, D, D), each
    block symmetrised and its eigenvalues floored at the smallest prior precision (an estimate from random probes
    can be indefinite), capped at ``JOINT_INFLATION``."""
    h = 0.5 * (blocks + np.swapaxes(blocks, 1, 2)) + np.eye(blocks.shape[1])[None] * prior[None, None, :]
    values, vectors = np.linalg.eigh(h)
    values = np.maximum(values, float(np.min(prior)))
    # The diagonals of V f(L) V^T are sum_j V_ij^2 f(l_j): no matrix is rebuilt.
    squares = vectors ** 2
    factor = np.einsum("nij,nj->ni", squares, 1.0 / values) * np.einsum("nij,nj->ni", squares, values)
    return np.clip(factor, 1.0, JOINT_INFLATION)


def significant_block(blocks: np.ndarray, squares: np.ndarray, samples: int, grid) -> np.ndarray:
    """(N, D, D): the cells' coupling blocks (sums of ``samples`` probe products each, ``squares`` the sums of
    their squares; N = h * w cells of ``grid``), each the mean of its (2k+1)² neighbourhood's (``COUPLING_POOL``)
    and its off-diagonal terms kept in the share their estimate stands out of its noise, ``max(0, 1 - se² / b²)``.
    Why: an estimated block is noisy, and ``[H⁻¹]_aa · H_aa`` of a noisy block is biased upwards (noise in the
    off-diagonal terms reads as coupling, an eigenvalue pushed below zero as a valley); simulated with Gaussian
    probes, uncoupled parameters whose probes' noise is 3x their signal got the cap (25) from 32 products, 1.15
    pooled and kept by their significance, and a true factor of 5.3 came out 4.9-5.0 where the noise was at most
    the signal (tests/fitting/test_uncertainty.py). The diagonal is unbiased and kept."""
    if not SIGNIFICANT_COUPLING:
        return blocks
    n, d = blocks.shape[0], blocks.shape[1]
    shape = (int(grid[0]), int(grid[1]), d * d)
    count = _pooled(np.ones((*shape[:2], 1)), COUPLING_POOL)
    pooled = _pooled(blocks.reshape(shape), COUPLING_POOL)
    pooled_squares = _pooled(squares.reshape(shape), COUPLING_POOL)
    total = samples * count
    # The sums' variance from their own products' spread (each product an independent term of the sum).
    variance = np.maximum(pooled_squares - pooled * pooled / total, 0.0) * total / np.maximum(total - 1, 1)
    mean, se2 = pooled / count, variance / (count * count)
    keep = np.clip(1.0 - se2 / np.maximum(mean * mean, 1e-300), 0.0, 1.0)
    off = ~np.eye(d, dtype=bool).ravel()
    mean[..., off] *= keep[..., off]
    return mean.reshape(n, d, d)


def pixel_noise(residuals: list, tile: int = NOISE_TILE) -> np.ndarray:
    """(H, W, C): each pixel's variance of the target about the answer's expected render, from ``residuals``
    (render - target, two or more independent renders of one view): their mean square less their own spread
    (the renders' noise), averaged over ``tile`` x ``tile`` pixels and floored at zero. Unbiased before the
    floor: the mean square is the squared difference plus the render variance, which the spread estimates."""
    r = np.stack([np.asarray(x, np.float64) for x in residuals])
    excess = np.mean(r * r, axis=0) - np.var(r, axis=0, ddof=1)
    h, w = excess.shape[:2]
    mean = np.maximum(tile_sums(excess, tile) / tile_sums(np.ones((h, w, 1)), tile), 0.0)
    return np.repeat(np.repeat(mean, tile, axis=0), tile, axis=1)[:h, :w]


def whole_noise_factor(weighted: np.ndarray, curvature: np.ndarray, noise: float) -> float | None:
    """The report's ``noise_factor``: ``heteroscedastic_factor``'s ratio over the whole parameter, unclipped. Its
    sums are of products of independent estimates and can come out negative where their own noise outweighs the
    pixels' (the random probes' did for a constant, which the report gave before its exact direction's: on 6 of 15
    gold-sphere fits, -13 to -0.8): None then, not a number (the sigma takes the mean pixel's noise there, the
    factor's floor)."""
    ratio = float(np.sum(weighted) / (np.sum(curvature) * noise))
    return ratio if ratio > 0 else None


def heteroscedastic_factor(weighted: np.ndarray, curvature: np.ndarray, noise: float) -> np.ndarray:
    """Each texel's ``sum_p J_p² s_p² / (sum_p J_p² · s²)``: the noise of the pixels that see it (``s_p²``,
    ``pixel_noise``) against the mean pixel's (``s²``), weighted by how much each pixel sees it. The fit minimises
    an unweighted squared error, whose answer's variance is ``sum_p J_p² s_p² / (sum_p J_p²)²`` (the sandwich),
    not ``s² / sum_p J_p²``: where a texel is seen through pixels noisier than the mean (a highlight's Monte
    Carlo noise, the texel that decides it), the Laplace approximation alone understates its sigma. Both sums
    are pooled over the texel's 3 x 3 neighbourhood (each is a sum of a few probe products) and the ratio is
    kept in ``NOISE_FACTOR_RANGE`` (it only ever widens); 1 where the curvature is not positive."""
    shape = np.shape(weighted)
    grid = (*shape[:2], -1) if len(shape) >= 2 else (1, 1, -1)  # a constant: one cell
    a = np.asarray(weighted, np.float64).reshape(grid)
    b = np.maximum(np.asarray(curvature, np.float64), 0.0).reshape(grid)
    pa, pb = _pooled(a, NEIGHBOUR_POOL), _pooled(b, NEIGHBOUR_POOL)
    lo, hi = NOISE_FACTOR_RANGE
    ratio = np.where(pb > 0, pa / np.maximum(pb * max(noise, 1e-300), 1e-300), 1.0)
    return np.clip(ratio, lo, hi).reshape(shape)


def _widths(problem, leaves) -> dict:
    return {fp.key: int(leaves[fp.key].shape[1]) for fp in problem.fitted
            if fp.kind == "map" and isinstance(leaves[fp.key], mi.TensorXf)}


def tangent_along(problem, leaves, fp, direction, sensor, spp, seed) -> np.ndarray:
    """One render's tangent image (H, W, C) of moving ``fp``'s leaf along ``direction`` (a Dr.Jit value of the
    leaf's type), every other parameter held without derivatives. The scene is left with a fresh copy of the leaf
    in it: the caller puts its ``leaves`` back (``problem.put``) when done."""
    leaf = leaves[fp.key]
    # A fresh leaf in the scene; only this parameter tracks derivatives: the others go in detached,
    # or forward mode would walk their edges into the scene too.
    fresh = type(leaf)(dr.detach(leaf))
    dr.enable_grad(fresh)
    others = {key: dr.detach(value) for key, value in leaves.items() if key != fp.key}
    problem.put({fp.key: fresh, **others}, _widths(problem, leaves))
    return tangent_image(problem, [(fresh, direction)], sensor, spp, seed)


def _tangent_pair(problem, leaves, fp, direction, sensor, spp, seed) -> list:
    """Two independent renders' tangent images (H, W, C) of moving ``fp``'s leaf along ``direction`` (a Dr.Jit value
    of the leaf's type), every other parameter held without derivatives."""
    tangents = [tangent_along(problem, leaves, fp, direction, sensor, spp, seed + 2 * half) for half in range(2)]
    problem.put(leaves, _widths(problem, leaves))
    return tangents


def _relative_directions(problem, leaves, sensor, spp, view, grouped) -> dict:
    """{(key, channel): [tangent, tangent]}: each map of ``grouped`` (keys of maps in a material with other fitted
    parameters) scaled about zero, channel by channel: the direction ``theta_c`` itself, every texel moved by its
    own value (a base colour made darker everywhere by the same share; see ``WholeTrades``)."""
    found = {}
    for fp in problem.fitted:
        leaf = leaves[fp.key]
        if fp.key not in grouped or not isinstance(leaf, mi.TensorXf):
            continue
        values = np.asarray(dr.detach(leaf).numpy(), np.float32)
        for c in range(fp.channels):
            direction = np.zeros(values.shape, np.float32)
            direction[..., c] = values[..., c]
            found[fp.key, c] = _tangent_pair(problem, leaves, fp, mi.TensorXf(direction), sensor, spp,
                                             80_000 + 37 * view + 5 * c)
    return found


def whole_direction(leaf, channel: int):
    """Channel ``channel`` of a parameter's leaf moved by one, every texel at once (a Dr.Jit value of its type)."""
    if isinstance(leaf, mi.TensorXf):
        direction = np.zeros(tuple(leaf.shape), np.float32)
        direction[..., channel] = 1.0
        return mi.TensorXf(direction)
    if isinstance(leaf, mi.Color3f):
        return mi.Color3f(*[1.0 if i == channel else 0.0 for i in range(3)])
    return mi.Float(1.0)


def _constant_directions(problem, leaves, sensor, spp, view, residuals, curvature_c, gradient_c, noise_image=None,
                         weighted_c=None):
    """Forward-mode derivatives of one view for each parameter moved as a whole, channel by channel: the tangent
    images of two independent renders give ``sum_p J_p²`` (their product) and, with two independent residuals,
    two estimates of the gradient ``sum_p r_p J_p`` (exact directions, no random probes: measured, the probes
    left a scalar's curvature negative in 2 of 6 seeds, which read as "no evidence"). Raises
    ``fitting.forward.ForwardModeRefused`` where Dr.Jit refuses such a render. ``noise_image`` (H, W, C): each
    pixel's noise variance (``pixel_noise``); with it, ``sum_p J_p² s_p²`` goes into ``weighted_c``. Returns
    {(key, channel): [tangent, tangent]}."""
    found = {}
    for fp in problem.fitted:
        leaf = leaves[fp.key]
        for c in range(fp.channels):
            tangents = found[fp.key, c] = _tangent_pair(problem, leaves, fp, whole_direction(leaf, c), sensor, spp,
                                                        70_000 + 37 * view + 5 * c)
            curvature_c[fp.key][c] += float(np.sum(tangents[0] * tangents[1]))
            if noise_image is not None:
                weighted_c[fp.key][c] += float(np.sum(tangents[0] * tangents[1] * noise_image))
            for half in range(2):
                gradient_c[fp.key][half, c] += float(np.sum(residuals[half] * tangents[half]))
    return found


def _whole_sums(gradient: np.ndarray, channels: int) -> np.ndarray:
    """(C,): a parameter's gradient summed over its texels (the derivative of moving it as a whole)."""
    return np.asarray(gradient, np.float64).reshape(-1, channels).sum(axis=0)


def constants_beside_maps(problem) -> dict:
    """{constant key: [map keys]}: each fitted constant with the fitted maps of its material (``material_groups``)."""
    found = {}
    for group in material_groups(problem):
        maps = [fp.key for fp in group if fp.kind == "map"]
        for fp in group:
            if fp.kind == "constant" and maps:
                found[fp.key] = maps
    return found


def texel_coupling(own: float, prior: float, cross: list, posterior: dict) -> float:
    """The factor (>= 1, at most ``JOINT_INFLATION``) on one value's variance from its trades with each texel of its
    material's maps, one at a time: the Schur complement of the Gauss-Newton matrix with each texel's own variance,
    ``(own + prior) / (own + prior - sum_i H_di² var_i)``.

    ``own``: the value's curvature over the noise; ``cross`` [{map key: (H, W, C)}, ...]: independent estimates of
    its cross-curvature with every texel, over the noise (the maps' gradients of the value's own tangent images:
    ``J_mᵀ J_d``; their squares from the products of two, summed over the texels before the floor at zero: floored
    texel by texel, as ``square_of_independent`` does, each texel's noise would add up over thousands of them);
    ``posterior`` {map key: the texels' variance from the views' information}. The wholes and the maps scaled
    (``WholeTrades``) move every texel together; a constant's trades with texels that each move their own way add up
    apart from those (a diffuse constant beside a metalness map whose every texel's error its colour takes up a
    little)."""
    taken = 0.0
    pairs = [(a, b) for a in range(len(cross)) for b in range(a + 1, len(cross))]
    for key, variance in posterior.items():
        weight = np.asarray(variance, np.float64)
        taken += float(np.mean([np.sum(cross[a][key] * cross[b][key] * weight) for a, b in pairs]))
    taken = max(taken, 0.0)
    precision = own + prior
    return float(np.clip(precision / max(precision - taken, precision / JOINT_INFLATION), 1.0, JOINT_INFLATION))


def texel_uncertainty(problem, answers: dict, probes: int = 4, spp: int = 8, seed: int = 0,
                      spread: dict | None = None, partitions: dict | None = None,
                      step_variance: dict | None = None) -> Uncertainty:
    """Sigma of every fitted texel around ``answers`` {key: physical array}; see the module docstring.

    ``spread`` {key: array}: the optimiser's iterates' standard deviation around the answer (their average);
    the average itself still wanders by ``AVERAGE_WANDER`` of it, which is added to the statistical spread.
    ``partitions`` {key: [fitting.regions.Partition]}: the regions a map's simpler models will be built on, whose
    curvature as wholes is measured too (``Uncertainty.region_curvature``). ``step_variance`` {key: (C,)}: what the
    noise of a Gauss-Newton polish's last step left in a constant (``fitting.polish``), added to its distance."""
    import time

    t0 = time.perf_counter()
    rng = np.random.default_rng([seed, 7717])
    shapes = {fp.key: np.shape(answers[fp.key]) for fp in problem.fitted}
    curvature = {key: np.zeros(shape) for key, shape in shapes.items()}
    channels = {fp.key: fp.channels for fp in problem.fitted}
    # The same for one value per channel moving every texel at once (a constant model's own curvature: its
    # derivative is the sum of the texels', summed *before* the product, so no texel's noise adds up).
    curvature_c = {key: np.zeros(channels[key]) for key in shapes}
    gradient_c = {key: np.zeros((2, channels[key])) for key in shapes}
    residual, render_noise, count = 0.0, 0.0, 0
    leaves = _leaves(problem, answers)
    # Each material's maps coupled on a common grid: (group, grid, blocks (cells, D, D)), see the docstring.
    joint = []
    for group in coupled_maps(problem):
        grid = joint_grid([shapes[fp.key] for fp in group])
        size = sum(fp.channels for fp in group)
        # The blocks and the sums of their products' squares (the blocks' own noise, ``significant_block``).
        cells = grid[0] * grid[1]
        joint.append((group, grid, np.zeros((cells, size, size)), np.zeros((cells, size, size))))
    # Each material's parameters moved as wholes (every texel of each together): (keys, channels, block (D, D),
    # its products' squares).
    wholes = []
    for group in material_groups(problem):
        size = sum(fp.channels for fp in group)
        wholes.append(([fp.key for fp in group], [fp.channels for fp in group], np.zeros((size, size)),
                       np.zeros((size, size))))
    # Each material's parameters as one value against its others moved as wholes and scaled (``WholeTrades``).
    trades = [WholeTrades(group, answers) for group in material_groups(problem)] if RELATIVE_TRADES else []
    grouped = set().union(*(trade.maps for trade in trades)) if trades else set()
    # Two independent estimates of the residual's gradient J^T r, summed over the views (see ``offset``).
    gradient = [{key: np.zeros(shape) for key, shape in shapes.items()} for _ in range(GRADIENT_ESTIMATES)]
    # Each map's 2 x 2 tiles moved together: the product of two independent estimates of their summed gradient.
    tiles = {fp.key: np.zeros(tile_sums(np.zeros(shapes[fp.key])).shape) for fp in problem.fitted
             if fp.kind == "map" and min(shapes[fp.key][:2]) >= 2}
    # Each parameter moved as a whole from the random probes: used only where Dr.Jit refuses the exact
    # forward-mode directions (``fitting.forward``), with the reason in ``Uncertainty.notes``.
    probed_c = {key: np.zeros(channels[key]) for key in shapes}
    # sum_p J_p² s_p², each pixel's own noise (``heteroscedastic_factor``): per texel and per parameter as a whole.
    weighted = {key: np.zeros(shape) for key, shape in shapes.items()}
    weighted_c = {key: np.zeros(channels[key]) for key in shapes}
    # Each offered region moved as one value: (key, partition name) -> shares (texels, R), and the probes' products
    # of its texels and their neighbours, the curvature of that direction (``_neighbour_products``).
    region_shares = _region_shares(problem, shapes, partitions) if REGION_DISTANCE else {}
    region_curvature = {pair: np.zeros((F.shape[1], channels[pair[0]])) for pair, F in region_shares.items()}
    # Each constant's cross-curvature with every texel of its material's maps: two independent estimates, summed over
    # the views, of the maps' gradients of the constant's tangent images (``texel_coupling``).
    beside = constants_beside_maps(problem) if TEXEL_TRADES else {}
    cross = {(key, c): [{m: np.zeros(shapes[m]) for m in maps} for _ in range(2)]
             for key, maps in beside.items() for c in range(channels[key])}
    refused = None
    for v, sensor in enumerate(problem.sensors):
        target = problem.target_tensors[v]
        renders = []
        for half in range(GRADIENT_ESTIMATES):
            r, found = residual_gradient(problem, leaves, shapes, sensor, target, 4 * spp, 40_000 + 31 * v + 2 * half)
            renders.append(r)
            residual += float(np.sum(r * r))
            count += r.size
            for key, value in found.items():
                gradient[half][key] += value
        # The evaluation's own render noise is in those residuals but not in the targets' relation to the
        # answer: take it out (half the mean squared difference of two independent renders).
        render_noise += 0.5 * float(np.sum((renders[0] - renders[1]) ** 2)) * GRADIENT_ESTIMATES
        noise_image = pixel_noise(renders) if HETEROSCEDASTIC else None
        noise_tensor = mi.TensorXf(noise_image.astype(np.float32)) if HETEROSCEDASTIC else None
        if refused is None:
            try:
                values = _constant_directions(problem, leaves, sensor, spp, v, renders, curvature_c, gradient_c,
                                              noise_image, weighted_c)
                if trades:
                    scales = _relative_directions(problem, leaves, sensor, spp, v, grouped)
                    for trade in trades:
                        trade.add(values, scales)
                for (key, c), estimates in cross.items():
                    tangents = [mi.TensorXf(np.asarray(t, np.float32)) for t in values[key, c]]
                    grads = probe_gradients(problem, leaves, shapes, sensor, tangents, spp, 90_000 + 37 * v + 5 * c)
                    for half in range(2):
                        for m in beside[key]:
                            estimates[half][m] += grads[half][m]
            except ForwardModeRefused as error:
                refused = str(error)
                problem.put(leaves, _widths(problem, leaves))
        for k in range(probes):
            z = mi.TensorXf(rng.choice(np.array([-1.0, 1.0], np.float32), size=tuple(target.shape)))
            # Two independent adjoint estimates of J^T z and, with each pixel's noise, a third of J^T (s² z): the
            # product of the first two estimates sum_p J_p², of either with the third sum_p J_p² s_p² (z² = 1).
            probe_images = [z, z] + ([z * noise_tensor] if HETEROSCEDASTIC else [])
            grads = probe_gradients(problem, leaves, shapes, sensor, probe_images, spp, 1000 + 97 * v + 13 * k)
            for key in curvature:
                curvature[key] += grads[0][key] * grads[1][key] / probes
                if HETEROSCEDASTIC:
                    weighted[key] += 0.5 * (grads[0][key] + grads[1][key]) * grads[2][key] / probes
            for key in tiles:
                tiles[key] += tile_sums(grads[0][key]) * tile_sums(grads[1][key]) / probes
            for (key, name), F in region_shares.items():
                product = _neighbour_products(F, grads[0][key], grads[1][key]) / probes
                region_curvature[(key, name)] += product
            for fp in problem.fitted:  # the probes' estimate of the same, should forward mode be refused
                probed_c[fp.key] += (_whole_sums(grads[0][fp.key], fp.channels) *
                                     _whole_sums(grads[1][fp.key], fp.channels) / probes)
            for keys, chans, block, squares in wholes:
                a, b = (np.concatenate([_whole_sums(g[key], c) for key, c in zip(keys, chans)]) for g in grads[:2])
                product = 0.5 * (np.outer(a, b) + np.outer(b, a)) / probes
                block += product
                squares += product * product
            for group, grid, block, squares in joint:
                a, b = (np.concatenate([cell_sums(g[fp.key], grid) for fp in group], axis=1) for g in grads[:2])
                product = 0.5 * (a[:, :, None] * b[:, None, :] + b[:, :, None] * a[:, None, :]) / probes
                block += product
                squares += product * product
    notes = []
    if refused is not None:
        curvature_c = probed_c
        gradient_c = {fp.key: np.stack([_whole_sums(gradient[h][fp.key], fp.channels) for h in range(2)])
                      for fp in problem.fitted}
        notes.append(f"{refused}: each parameter's sigma as a whole comes from random probes instead of exact "
                     "directions (noisier)")
    total = residual / max(count, 1)
    # Floored at a tenth of the raw value: never claim a noiseless fit from a noisy difference.
    noise = max(total - render_noise / max(count, 1), 0.1 * total, 1e-12)
    sigma, constant, information = {}, {}, {}
    inflation, correlation, noise_factor = {}, {}, {}
    terms, constant_terms = {}, {}
    samples = len(problem.sensors) * probes  # the products summed into every block
    for group, grid, block, squares in joint:
        # Each cell's prior: its texels' uniform priors, moved together (a cell of n texels, n times one's).
        prior = np.concatenate([np.full(fp.channels, 12.0 / (fp.mapping.hi - fp.mapping.lo) ** 2 *
                                        np.prod(shapes[fp.key][:2]) / float(grid[0] * grid[1])) for fp in group])
        factors = inflation_from_blocks(significant_block(block, squares, samples, grid) / noise, prior)
        start = 0
        for fp in group:
            cells = factors[:, start:start + fp.channels].reshape(*grid, fp.channels)
            inflation[fp.key] = resize(cells, shapes[fp.key][:2]).reshape(shapes[fp.key])
            start += fp.channels
    whole_inflation = {}
    spans = {fp.key: fp.mapping.hi - fp.mapping.lo for fp in problem.fitted}
    for keys, chans, block, squares in wholes:
        # Each parameter as one value: its prior is one value's (unlike a cell's, which moves n texels).
        prior = np.concatenate([np.full(c, 12.0 / spans[key] ** 2) for key, c in zip(keys, chans)])
        whole = significant_block(block[None], squares[None], samples, (1, 1))[0]
        factors = inflation_from_blocks((whole / noise)[None], prior)[0]
        start = 0
        for key, c in zip(keys, chans):
            whole_inflation[key] = factors[start:start + c]
            start += c
    relative_inflation = {}
    if refused is None:
        for trade in trades:
            relative_inflation.update(trade.factors(noise))
    texel_inflation = {}
    # The maps first: a constant's trades with their texels read the texels' variances (``texel_coupling``).
    for fp in sorted(problem.fitted, key=lambda f: f.kind == "constant"):
        span = fp.mapping.hi - fp.mapping.lo
        jtj = np.maximum(curvature[fp.key], 0.0)
        rho = 0.0
        if fp.key in tiles:
            rho = correlation[fp.key] = neighbour_correlation(tiles[fp.key], jtj)
        # The noise of the texel's own pixels (``heteroscedastic_factor``): the information is the curvature over it.
        factor = 1.0
        if HETEROSCEDASTIC:
            factor = heteroscedastic_factor(weighted[fp.key], jtj, noise)
            if float(np.sum(jtj)) > 0 and fp.kind == "map":  # a constant's is its exact direction's, below
                noise_factor[fp.key] = whole_noise_factor(weighted[fp.key], jtj, noise)
        informed = pooled_curvature(jtj, INFORMATION_POOL) if fp.kind == "map" else jtj
        posterior = (tile_marginal_variance(informed / (noise * factor), rho, 12.0 / span ** 2) *
                     inflation.get(fp.key, 1.0))
        # How far the answer may still be from the data's optimum: the diagonal Gauss-Newton step
        # (J^T r) / (J^T J), its square estimated by the product of two independent gradients (an optimiser
        # stopped by its budget is not at the optimum; measured, without this term a constant fit's sigma
        # was 7x smaller than its error). Capped at the prior's spread. ``DISTANCE_POOL``: over the curvature
        # pooled with the texel's neighbours' (``pooled_curvature``).
        under_step = pooled_curvature(jtj, DISTANCE_POOL) if fp.kind == "map" else jtj
        step2 = square_of_independent([g[fp.key] for g in gradient]) / np.maximum(under_step, 1e-30) ** 2
        wander = 0.0
        if spread and spread.get(fp.key) is not None:
            wander = (AVERAGE_WANDER * np.asarray(spread[fp.key], np.float64).reshape(shapes[fp.key])) ** 2
        terms[fp.key] = {"information": posterior, **distance_terms(step2, wander, np.shape(posterior))}
        sigma[fp.key] = np.sqrt(np.minimum(sum(terms[fp.key].values()), span ** 2 / 12.0))
        jtj_c = np.maximum(curvature_c[fp.key], 0.0)
        factor_c = 1.0
        if HETEROSCEDASTIC and refused is None:  # one cell: the same ratio, nothing to pool
            factor_c = heteroscedastic_factor(weighted_c[fp.key], jtj_c, noise)
            if fp.kind == "constant" and float(np.sum(jtj_c)) > 0:
                noise_factor[fp.key] = whole_noise_factor(weighted_c[fp.key], jtj_c, noise)
        step2_c = square_of_independent(gradient_c[fp.key]) / np.maximum(jtj_c, 1e-30) ** 2
        if step_variance and fp.key in step_variance:  # the polish's last step: its tangents' and residuals' noise
            step2_c = step2_c + np.asarray(step_variance[fp.key], np.float64).ravel()[: fp.channels]
        wander_c = 0.0
        if fp.kind == "constant" and spread and spread.get(fp.key) is not None:
            wander_c = (AVERAGE_WANDER * np.asarray(spread[fp.key], np.float64).ravel()[: fp.channels]) ** 2
        # Coupled: as a whole, the parameter trades against its material's others (a grey metal for a dielectric
        # whose colour absorbs the difference) as its texels do cell by cell.
        # And against the others' maps scaled (``WholeTrades``), the larger of the two. Not in the floor of a map's
        # regions (``coupled_whole_variance``): a region's texels carry their cells' trades in their own sigma.
        coupled_c = np.maximum(whole_inflation.get(fp.key, 1.0), relative_inflation.get(fp.key, 1.0))
        if fp.key in beside and refused is None:  # and with each texel of its material's maps (``texel_coupling``)
            own_noise = noise * np.broadcast_to(np.asarray(factor_c, np.float64), (fp.channels,))
            texel_inflation[fp.key] = np.array([
                texel_coupling(jtj_c[c] / own_noise[c], 12.0 / span ** 2,
                               [{m: value / own_noise[c] for m, value in half.items()} for half in cross[fp.key, c]],
                               {m: terms[m]["information"] for m in beside[fp.key]})
                for c in range(fp.channels)])
            coupled_c = np.maximum(coupled_c, texel_inflation[fp.key])
        coupled_variance = coupled_c / (jtj_c / (noise * factor_c) + 12.0 / span ** 2)
        constant_terms[fp.key] = {"information": coupled_variance,
                                  **distance_terms(step2_c, wander_c, np.shape(coupled_variance))}
        constant[fp.key] = np.sqrt(np.minimum(sum(constant_terms[fp.key].values()), span ** 2 / 12.0))
        information[fp.key] = np.sqrt(1.0 / (jtj_c / (noise * factor_c) + 12.0 / span ** 2))
        if fp.kind == "constant":  # one value: its exact direction beats the random probes
            sigma[fp.key] = constant[fp.key].reshape(shapes[fp.key])
            terms[fp.key] = {name: value.reshape(shapes[fp.key]) for name, value in constant_terms[fp.key].items()}
    region_curves = {}
    for (key, name), F in region_shares.items():
        diagonal = F.T @ np.maximum(curvature[key], 0.0).reshape(-1, channels[key])
        region_curves.setdefault(key, {})[name] = _region_curvature(region_curvature[(key, name)], diagonal)
    return Uncertainty(sigma, constant, information, inflation, noise, time.perf_counter() - t0, correlation,
                       whole_inflation, notes, noise_factor, relative_inflation, terms, constant_terms, region_curves,
                       texel_inflation)


def _neighbour_products(shares: np.ndarray, a: np.ndarray, b: np.ndarray,
                        radius: int = REGION_NEIGHBOURS) -> np.ndarray:
    """(R, C): for each region (``shares`` (texels, R) of the map grid of ``a``, ``b`` (h, w, C), two independent
    probe gradients), the sum over its pairs of texels at most ``radius`` apart of ``a_t b_t'`` (symmetrised): an
    estimate of the curvature of moving the region together, ``1ᵀ H 1``, that keeps only the pairs that can share
    a pixel. The product of the two region sums would be the same in expectation, but it carries every far pair's
    Monte Carlo noise as well (on WaterBottle's small roughness regions it came out negative)."""
    from scipy.ndimage import uniform_filter

    h, w, channels = a.shape
    masks = shares.reshape(h, w, -1, 1)
    size = 2 * radius + 1
    out = 0.0
    for x, y in ((a, b), (b, a)):
        near = uniform_filter(masks * y[:, :, None, :], size=(size, size, 1, 1), mode="constant") * size * size
        out = out + 0.5 * np.sum(masks * x[:, :, None, :] * near, axis=(0, 1))
    return np.asarray(out).reshape(-1, channels)


def _region_curvature(estimate: np.ndarray, diagonal: np.ndarray) -> np.ndarray:
    """The curvature of moving each region's texels together: the probes' estimate (``_neighbour_products``), but
    never less than the sum of the texels' own curvatures (``diagonal``). Each pixel's derivatives with respect to
    the texels its lookup blends have one sign, so the diagonal is the least the curvature can be, where a region of
    few texels can take the estimate's noise below it; where texels share pixels, moving them together bends the
    loss more than their sum says (a region of 258 texels of WaterBottle's roughness: 1745 against 527), and a step
    over the diagonal alone would be that much too long."""
    return np.maximum(estimate, diagonal)


def region_distances(problem, answers: dict, picks: dict, spp: int, seed: int = 0) -> dict:
    """{key: variance like ``answers[key]``}: how far each constant of a map answered by regions is from the views'
    optimum, measured at the answer itself (after the refit and the flips, whatever moved it): the region's own
    Gauss-Newton step, its texels' gradients summed over the curvature of moving them together, squared by the
    product of independent estimates (floored at zero; the optimum kept within the range); painted on the answer's
    grid, zero outside every region.

    ``picks`` {key: (labels (h, w) of the answer's grid, curvature (R, C): ``Uncertainty.region_curvature``)}.
    Why: a region's least squares average its texels' distances as if independent, and a lag the whole region
    shares (a metal short of the bound it leans against) does not average away (``REGION_DISTANCE``)."""
    from .regions import shares_of

    shapes = {fp.key: np.shape(answers[fp.key]) for fp in problem.fitted}
    fitted = {fp.key: fp for fp in problem.fitted}
    shares = {key: shares_of(labels, curve.shape[0], shapes[key][:2]) for key, (labels, curve) in picks.items()}
    sums = {key: np.zeros((GRADIENT_ESTIMATES, *curve.shape)) for key, (_, curve) in picks.items()}
    leaves = _leaves(problem, answers)
    for v, sensor in enumerate(problem.sensors):
        for e in range(GRADIENT_ESTIMATES):
            _, found = residual_gradient(problem, leaves, shapes, sensor, problem.target_tensors[v], 4 * spp,
                                         seed + 50_000 + 31 * v + 2 * e)
            for key, F in shares.items():
                sums[key][e] += F.T @ found[key].reshape(-1, shapes[key][-1])
    problem.put_physical(answers)
    out = {}
    for key, (_, curve) in picks.items():
        fp, F = fitted[key], shares[key]
        channels = shapes[key][-1]
        covered = np.maximum(F.sum(axis=0), 1e-12)[:, None]
        values = (F.T @ np.asarray(answers[key], np.float64).reshape(-1, channels)) / covered
        optima = np.clip(values - sums[key] / np.maximum(curve, 1e-30), fp.mapping.lo, fp.mapping.hi)
        out[key] = (F @ square_of_independent(optima - values)).reshape(shapes[key])
    return out


def square_of_independent(estimates) -> np.ndarray:
    """The square of a quantity from independent estimates of it (a sequence, or an array whose first axis runs over
    them): the mean of their pairwise products, whose expectation holds no share of the estimates' own noise (one
    estimate's square would read that noise as signal), floored at zero."""
    pairs = [estimates[a] * estimates[b] for a in range(len(estimates)) for b in range(a + 1, len(estimates))]
    return np.maximum(np.mean(pairs, axis=0), 0.0)


def _region_shares(problem, shapes: dict, partitions: dict | None) -> dict:
    """(key, partition name) -> (texels, R) each texel's share of each region (``fitting.regions.shares_of``), for
    every map with partitions offered."""
    from .regions import shares_of

    found = {}
    for fp in problem.fitted:
        if fp.kind != "map":
            continue
        for partition in (partitions or {}).get(fp.key, []):
            found[(fp.key, partition.name)] = shares_of(partition.labels, partition.count, shapes[fp.key])
    return found


def distance_terms(step2, wander, shape) -> dict:
    """{"distance", "wander"}: the variance of how far the answer may be from the data's optimum, which is the larger
    of the Gauss-Newton step's square and the iterates' average's wander, put down to whichever it is (so the two
    add up to that larger one, and a sigma is the sum of its terms)."""
    step2 = np.broadcast_to(np.asarray(step2, np.float64), shape)
    wander = np.broadcast_to(np.asarray(wander, np.float64), shape)
    return {"distance": np.where(step2 >= wander, step2, 0.0), "wander": np.where(step2 >= wander, 0.0, wander)}


def _largest_term(terms: dict) -> dict:
    """{term: variance}, all of one shape -> {term: where it is the largest}, a boolean array per term (a tie goes
    to the first in ``SIGMA_TERMS`` order)."""
    names = [name for name in SIGMA_TERMS if name in terms]
    stacked = np.stack([np.asarray(terms[name], np.float64) for name in names])
    best = np.argmax(stacked, axis=0)
    return {name: best == i for i, name in enumerate(names)}


def summarise(problem, fp, answer, sigma, terms: dict | None = None) -> dict:
    """Report figures of one parameter on the metric grid: identifiable fraction (seen texels with sigma at most
    5 % of the range), RMSE over them, the calibration (share of seen texels within 2 sigma of the truth).

    ``terms`` {term: variance like ``sigma``} (``SIGMA_TERMS``; the chosen model's, ``fitting.select``): what keeps
    the seen texels that are not identifiable so, as ``unidentifiable_by`` {term: share of the seen texels whose
    largest variance term it is}; the shares add up to one less the identifiable fraction."""
    span = fp.mapping.hi - fp.mapping.lo
    out = {"sigma_median": float(np.median(sigma))}
    if fp.metric_shape is None:  # a scene constant: one value
        s = float(np.max(sigma))
        out["identifiable_fraction"] = float(s <= IDENTIFIABLE_SIGMA * span)
        if terms and not out["identifiable_fraction"]:
            largest = _largest_term({name: np.max(value) for name, value in terms.items()})
            out["unidentifiable_by"] = {name: 1.0 for name, where in largest.items() if where}
        if fp.truth is not None:
            err = float(np.max(np.abs(np.asarray(answer).ravel() - fp.truth.ravel())))
            out["calibration"] = float(err <= 2 * s)
            if out["identifiable_fraction"]:
                out["rmse_identifiable"] = float(np.sqrt(np.mean((np.asarray(answer).ravel() - fp.truth.ravel()) ** 2)))
        return out
    grid = fp.metric_shape
    sig = np.asarray(sigma, np.float64)
    ans = np.asarray(answer, np.float64)
    if fp.kind == "constant":
        sig = np.broadcast_to(sig.ravel()[: fp.channels], (*grid, fp.channels))
        ans = np.broadcast_to(ans.ravel()[: fp.channels], (*grid, fp.channels))
    sig = np.sqrt(np.maximum(resize(sig * sig, grid), 0.0)).max(axis=-1)
    seen = fp.metric_coverage > 0
    identifiable = seen & (sig <= IDENTIFIABLE_SIGMA * span)
    out["identifiable_fraction"] = float(identifiable.sum() / max(seen.sum(), 1))
    if terms:
        on_grid = {}
        for name, value in terms.items():
            value = np.asarray(value, np.float64)
            if fp.kind == "constant":
                value = np.broadcast_to(value.ravel()[: fp.channels], (*grid, fp.channels))
            on_grid[name] = np.maximum(resize(value, grid), 0.0).max(axis=-1)
        wide = seen & ~identifiable
        out["unidentifiable_by"] = {name: float((wide & where).sum() / max(seen.sum(), 1))
                                    for name, where in _largest_term(on_grid).items() if (wide & where).any()}
    if fp.truth is not None:
        fit = fp.on_metric_grid(ans)
        truth = fp.truth_metric
        if fp.offset_invariant:  # only differences are seen: compare after removing the seen means
            fit = fit - fit[seen].mean(axis=0)
            truth = truth - truth[seen].mean(axis=0)
        err = np.abs(fit - truth).max(axis=-1)
        out["calibration"] = float(np.mean(err[seen] <= 2 * sig[seen])) if seen.any() else None
        if identifiable.any():
            d = (fit - truth)[identifiable]
            out["rmse_identifiable"] = float(np.sqrt(np.mean(d * d)))
    return out


#: What a user can do where two parameters trade against each other (both warnings about it end with it).
TELL_APART = "hold one of them at a known value, or add views or lighting that tell them apart"
#: What a user can do where a parameter is mostly unidentifiable, by the term that keeps most of its texels so
#: (``summarise``'s ``unidentifiable_by``).
UNIDENTIFIABLE_HINTS = {
    "information": "add views or a sharper environment",
    "distance": "the fit had not settled: give it more time (fit.seconds)",
    "wander": "the optimiser's steps still wander: give the fit more time (fit.seconds)",
    "ambiguity": "the views do not choose between its models (report.json: not_told_apart); add views or a "
                 "sharper environment",
    "model_spread": "its texels vary more than the model the views chose can hold; add views to resolve them",
    "resolution": "its texels hold borders finer than its grid, which these views cannot place; add views nearer "
                  "the object (more pixels per texel)",
}


def warning_for(fp, figures: dict) -> str | None:
    """One line when a parameter is mostly unidentifiable under this lighting and these views, or when its texels
    trade strongly against the material's other fitted maps (a local sigma cannot rule out another combination
    that renders alike: a metal for a dielectric whose base colour absorbs the difference)."""
    flips = figures.get("flips") or {}
    if flips.get("ambiguous_share", 0.0) >= AMBIGUOUS_WARNING:
        held, open_ = len(flips.get("held", [])), len(flips.get("ambiguous", []))
        regions = held + open_
        kept = f", {held} of them kept at the start" if held else ""
        return (f"{fp.name}: in {regions} region{'s' if regions != 1 else ''} ({100 * flips['ambiguous_share']:.0f} % "
                f"of the map) a metal and a dielectric of another base colour render alike{kept}; the sigma covers "
                f"both: {TELL_APART}")
    traded = figures.get("traded_with")
    if traded and figures.get("model") == "held":
        return (f"{fp.name}: the {' and '.join(traded)} fitted beside it can take up any relief's shading, and the "
                f"views do not prefer a relief decisively: kept at its start; {TELL_APART}")
    check = figures.get("start_check") or {}
    if check.get("kept") == "start" and figures.get("model") == "held":
        return (f"{fp.name}: the views do not prefer its chosen model ({check['choice']}) to its start decisively: "
                f"kept at its start; add views or a sharper environment")
    fraction = figures.get("identifiable_fraction")
    if fraction is not None and fraction < 0.5:
        causes = figures.get("unidentifiable_by") or {}
        cause = max(causes, key=causes.get) if causes else "information"
        return (f"{fp.name}: {100 * fraction:.0f} % of seen texels identifiable under this lighting; "
                f"{UNIDENTIFIABLE_HINTS[cause]}")
    coupling = figures.get("coupling_inflation_median")
    if coupling is not None and coupling >= COUPLING_WARNING:
        return (f"{fp.name}: trades against the material's other fitted maps (their coupling multiplies its "
                f"variance by {coupling:.1f} at the median texel): another combination may render alike; {TELL_APART}")
    return None


__all__ = ["texel_uncertainty", "summarise", "warning_for", "Uncertainty", "IDENTIFIABLE_SIGMA", "SIGMA_TERMS",
           "UNIDENTIFIABLE_HINTS", "JOINT_GRID",
           "JOINT_INFLATION", "coupled_maps", "inflation_from_blocks", "NEIGHBOUR_POOL", "tile_sums",
           "DISTANCE_POOL", "INFORMATION_POOL", "pooled_curvature", "residual_gradient", "probe_gradients",
           "tangent_along",
           "neighbour_correlation", "tile_marginal_variance", "material_groups"]
