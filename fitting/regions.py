"""Regions of a map that the scene itself suggests, and the models built on them: constants per region, and a
map whose weakly seen texels borrow from the resolved texels of their region.

A *partition* labels the texels of a grid (``Partition``); where it comes from:

- the base colour: k-means clusters in Oklab (colour-science converts the linear sRGB texture), at
  ``COLOUR_COUNTS`` cluster counts. Materials are often painted region by region, and a roughness or
  metalness that changes where the colour changes is the common case (WaterBottle: 8 clusters of its base
  colour explain its metallic map to 0.019 RMSE);
- the UV islands of the meshes that carry the map (``fitting.islands`` finds them), and the meshes
  themselves where several share the material: an island or a glTF primitive is often one part of the
  object.

From a fitted map ``a`` with per-texel sigma ``s``, the per-region constants are the weighted least-squares
solution of ``a ≈ F m`` (``F``: each map texel's share of each region, a texel straddling a border belongs
to both in proportion), with weights ``1 / s²`` and a prior ``m ~ N(mean, range² / 12)`` per region, so a
region that no view sees is the information-weighted mean of the map with the prior's spread as its sigma.
The sigma of a region is its least-squares sigma plus the spread that the region's own texels show beyond
their noise (a region that is not constant in truth must not report the confidence of a constant).

*Sharing* (``shared_map``): every texel of the map is combined with its region's prediction, weighted by
their variances (the texel's sigma against the region's spread), so texels no view resolves take the value
of the resolved texels that look like them instead of staying at the start; well-resolved texels keep
their own value. The judge (``fitting.select``) decides between the map, the shared map and the region
constants on the views.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: The largest side of a partition's label grid: regions are rendered at this resolution (or the texture's,
#: when smaller), finer than a fitted map usually is, so region borders stay sharp.
REGION_GRID = 256
#: Base-colour cluster counts tried (each one candidate): few regions for uniform materials, many for
#: painted ones.
COLOUR_COUNTS = (16, 4)
#: A partition of more regions than this is not offered: it is a map by another name.
MAX_REGIONS = 256
#: A texel whose sigma is at most this share of the range counts as resolved when a region's spread is measured.
RESOLVED_SIGMA = 0.05
#: How a region's spread beyond its texels' noise is estimated (``region_sigmas``; read at each call, so that a
#: reanalysis can compare): True, the mean of the texels' squared deviations less their variances, clipped at 0 once
#: (unbiased where the truth is constant); False, each texel's excess clipped at 0 before the mean, which is positive
#: for noise alone (a texel's excess of pure noise averages half its variance once clipped). Off: measured on five
#: corpus fits, clipped once it left two calibrations below 90 % (the maps' resolved texels are further off than
#: their sigma says, which the clipped excess carries; docs/fitting.md, "A region's spread clipped once").
UNBIASED_SPREAD = False
#: Pixels drawn for the k-means (the labels of all texels follow from the centres).
KMEANS_SAMPLE = 20_000


@dataclass
class Partition:
    """Labels (h, w) int of a grid, 0..count-1 (-1: no region, e.g. a gutter between UV islands)."""

    source: str
    labels: np.ndarray

    @property
    def count(self) -> int:
        return int(self.labels.max()) + 1 if self.labels.size and self.labels.max() >= 0 else 0

    @property
    def name(self) -> str:
        return f"{self.source} ({self.count})"


@dataclass
class RegionModel:
    """Per-region constants fitted from a map: ``values`` (R, C), ``sigma`` (R, C), and the texels' shares
    ``shares`` (texels of the map grid, R)."""

    partition: Partition
    values: np.ndarray
    sigma: np.ndarray
    shares: np.ndarray
    fallback: np.ndarray  # (C,) the value of unlabelled texels: the information-weighted mean of the map
    fallback_sigma: np.ndarray
    variance: np.ndarray  # (R, C) the least-squares variance of each region's constant (its information alone)

    def with_values(self, values) -> "RegionModel":
        """The same regions with other constants (a refit); the sigmas measure the regions, not the values."""
        return RegionModel(self.partition, np.asarray(values, np.float64), self.sigma, self.shares, self.fallback,
                           self.fallback_sigma, self.variance)

    def painted(self, per_region, outside) -> np.ndarray:
        """(h, w, C) on the partition's grid: each labelled texel its region's row of ``per_region`` (R, C), an
        unlabelled one ``outside``."""
        labels = self.partition.labels
        inside = labels >= 0
        return np.where(inside[..., None], per_region[np.where(inside, labels, 0)], outside)

    def as_map(self) -> tuple[np.ndarray, np.ndarray]:
        """(answer, sigma), each (h, w, C) on the partition's grid."""
        return self.painted(self.values, self.fallback), self.painted(self.sigma, self.fallback_sigma)

    def terms_map(self) -> dict:
        """{term: variance (h, w, C)} on the partition's grid, as ``as_map``'s sigma is made: "information" (the
        regions' least squares, floored by the whole parameter's) and "model_spread" (the spread of their resolved
        texels, ``region_sigmas``)."""
        information = np.minimum(self.variance, self.sigma ** 2)
        spread = np.maximum(self.sigma ** 2 - self.variance, 0.0)
        return {"information": self.painted(information, self.fallback_sigma ** 2),
                "model_spread": self.painted(spread, 0.0)}

    def prediction(self, shape) -> tuple[np.ndarray, np.ndarray]:
        """(mean, variance) of each texel of the map grid ``shape`` (h, w, C) under this model."""
        covered = self.shares.sum(axis=1, keepdims=True)
        mean = self.shares @ self.values + (1.0 - covered) * self.fallback
        var = self.shares @ (self.sigma ** 2) + (1.0 - covered) * self.fallback_sigma ** 2
        return mean.reshape(shape), var.reshape(shape)


# ---------------------------------------------------------------- partitions
def label_grid(shape) -> tuple[int, int]:
    """The partition grid for a texture of ``shape``: its own size, or ``REGION_GRID`` on the longer side."""
    h, w = int(shape[0]), int(shape[1])
    scale = min(1.0, REGION_GRID / max(h, w))
    return max(1, int(round(h * scale))), max(1, int(round(w * scale)))


def perceptual(rgb) -> np.ndarray:
    """Oklab coordinates of linear sRGB values (..., 3): distances there follow perceived colour differences,
    so a dark red and a dark brown are told apart as readily as two light ones."""
    import colour

    rgb = np.clip(np.asarray(rgb, np.float64), 0.0, None)
    return colour.XYZ_to_Oklab(colour.RGB_to_XYZ(rgb, colour.RGB_COLOURSPACES["sRGB"]))


def _compact(labels: np.ndarray) -> np.ndarray:
    """Labels renumbered 0..n-1 in order of first use (-1 kept)."""
    out = np.full(labels.shape, -1, np.int64)
    used = np.unique(labels[labels >= 0])
    lookup = np.full(int(labels.max()) + 1 if labels.size and labels.max() >= 0 else 1, -1, np.int64)
    lookup[used] = np.arange(used.size)
    out[labels >= 0] = lookup[labels[labels >= 0]]
    return out


def colour_partition(base_rgb, count: int, seed: int = 0) -> Partition | None:
    """k-means clusters of a base-colour texture (h, w, 3, linear) in Oklab; None where the texture has a
    single colour (a constant model says the same)."""
    from scipy.cluster.vq import kmeans2, vq

    lab = perceptual(base_rgb).reshape(-1, 3)
    distinct = np.unique(np.round(lab, 3), axis=0)
    if len(distinct) < 2:
        return None
    k = int(min(count, len(distinct)))
    rng = np.random.default_rng(seed)
    sample = lab[rng.choice(len(lab), size=min(len(lab), KMEANS_SAMPLE), replace=False)]
    centres, _ = kmeans2(sample, k, minit="++", seed=seed, iter=25)
    labels, _ = vq(lab, centres)
    labels = _compact(labels.reshape(np.shape(base_rgb)[:2]))
    partition = Partition("base colour", labels)
    return partition if partition.count >= 2 else None


def base_colour_texture(problem, fp, answers: dict) -> np.ndarray | None:
    """The base colour (h, w, 3) of the material that holds ``fp``: the fitted answer when it is fitted too,
    else the scene's texture; None when it is a constant or the material has none."""
    from .params import fittable_keys, material_of

    material = material_of(fp.key) + "."
    for key, (_, declaration) in fittable_keys(problem.params).items():
        if key == fp.key or not key.startswith(material) or not declaration.color:
            continue
        value = answers.get(key)
        if value is None:
            value = np.asarray(problem.params[key], np.float64)
        value = np.asarray(value, np.float64)
        if value.ndim == 3 and value.shape[-1] >= 3 and value.shape[0] * value.shape[1] > 1:
            return value[..., :3]
    return None


def partitions(problem, fp, answers: dict, seed: int = 0) -> list[Partition]:
    """The partitions the scene offers for map ``fp`` (see the module docstring), each on ``label_grid``."""
    grid = label_grid(fp.full_shape)
    found = []
    base = base_colour_texture(problem, fp, answers)
    if base is not None:
        from .resample import resize

        base = resize(base, grid) if base.shape[:2] != grid else base
        seen = set()
        for count in COLOUR_COUNTS:
            partition = colour_partition(base, count, seed)
            if partition is not None and partition.count not in seen:
                seen.add(partition.count)
                found.append(partition)
    found.extend(mesh_partitions(problem, fp, grid))
    return [p for p in found if 2 <= p.count <= MAX_REGIONS]


def mesh_partitions(problem, fp, grid) -> list[Partition]:
    """The UV islands of the meshes that carry ``fp`` (``fitting.islands``), and the meshes themselves where
    several share the material (a glTF primitive is often one part: a cap, a label), on ``grid``."""
    from .islands import mesh_uv_triangles, rasterise, triangle_islands
    from .views import shapes_for_key

    shapes = [s for s in shapes_for_key(problem.scene, fp.key) if len(mesh_uv_triangles([s]))]
    if not shapes:
        return []
    found = []
    triangles = mesh_uv_triangles(shapes)
    islands = rasterise(triangles, triangle_islands(triangles), grid)
    found.append(Partition("UV islands", _compact(islands)))
    if len(shapes) > 1:
        per_shape = [mesh_uv_triangles([s]) for s in shapes]
        owner = np.concatenate([np.full(len(t), i) for i, t in enumerate(per_shape)])
        found.append(Partition("meshes", _compact(rasterise(np.concatenate(per_shape), owner, grid))))
    return found


# ---------------------------------------------------------------- models
def shares_of(labels: np.ndarray, count: int, shape) -> np.ndarray:
    """(h * w, count): the share of each texel of grid ``shape`` (h, w) covered by each region (box average of
    the labels' one-hot images; rows sum to the texel's labelled share, at most 1)."""
    from .resample import resize

    onehot = np.zeros((*labels.shape, count))
    inside = labels >= 0
    onehot[inside, labels[inside]] = 1.0
    if labels.shape != tuple(shape[:2]):
        onehot = np.clip(resize(onehot, shape[:2]), 0.0, 1.0)
    return onehot.reshape(-1, count)


def texel_evidence(answer, sigma, lo: float, hi: float):
    """What a model of fewer values built from a fitted map starts from: the texels ``a`` (N, C), their sigma
    ``s`` (N, C, floored), their information ``w = 1 / s²``, its weighted mean (C,) (the prior's centre and the
    value of what no view sees) and the prior's variance, the range's spread squared."""
    answer = np.asarray(answer, np.float64)
    channels = answer.shape[-1]
    a = answer.reshape(-1, channels)
    s = np.maximum(np.asarray(sigma, np.float64).reshape(-1, channels), 1e-6)
    w = 1.0 / s ** 2
    return a, s, w, (w * a).sum(axis=0) / w.sum(axis=0), (hi - lo) ** 2 / 12.0


def floored_variance(variance, information, total_information, whole_variance, prior_var: float):
    """(R, C) variances of R values built from a map, each at least the variance of the parameter moved as a whole
    (``whole_variance`` (C,), or None: no floor) over its share of the map's information (``information`` (R, C)
    of ``total_information`` (C,)), and at most the prior's."""
    if whole_variance is None:
        return variance
    share = information / np.maximum(total_information, 1e-300)
    floor = np.ravel(whole_variance)[: variance.shape[1]] / np.maximum(share, 1e-12)
    return np.minimum(np.maximum(variance, floor), prior_var)


def fit_regions(partition: Partition, answer, sigma, lo: float, hi: float, whole_variance=None) -> RegionModel:
    """Per-region constants of a map (see the module docstring): weighted least squares with a prior.

    ``whole_variance`` (C,): the variance of the parameter moved as a whole (its own direction, coupled with the
    material's other parameters: ``fitting.uncertainty``). A region holding a share ``f`` of the map's information
    is at least that uncertain over ``f``: the least squares treat every texel as independent evidence, and a
    difference the other parameters absorb is common to all of them."""
    shape = np.shape(answer)
    channels = shape[-1]
    a, s, w, fallback, prior_var = texel_evidence(answer, sigma, lo, hi)
    fallback_sigma = np.sqrt(1.0 / (w.sum(axis=0) + 1.0 / prior_var))
    F = shares_of(partition.labels, partition.count, shape)
    values = np.empty((partition.count, channels))
    variance = np.empty((partition.count, channels))
    for c in range(channels):
        normal = F.T @ (w[:, c:c + 1] * F) + np.eye(partition.count) / prior_var
        rhs = F.T @ (w[:, c] * a[:, c]) + fallback[c] / prior_var
        values[:, c] = np.linalg.solve(normal, rhs)
        variance[:, c] = np.diag(np.linalg.inv(normal))
    variance = floored_variance(variance, F.T @ w, w.sum(axis=0), whole_variance, prior_var)
    values = np.clip(values, lo, hi)
    region_sigma = region_sigmas(F, a, s, variance, lo, hi)
    return RegionModel(partition, values, region_sigma, F, fallback, fallback_sigma, variance)


def resolved_deviations(shares, answer, sigma, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(deviation (N, C), weight (N, R, C), total (R, C)) of a map's texels ``answer`` (N, C) from their regions'
    means: each region's mean over its *resolved* texels (sigma ``sigma`` at most ``RESOLVED_SIGMA`` of the range),
    weighted by their ``shares`` (N, R) of it; a texel across a border is predicted by the regions it covers, in
    proportion. ``weight``: each resolved texel's share of each region (0 for the others), ``total`` its sum."""
    a = np.asarray(answer, np.float64)
    channels = np.shape(answer)[-1]
    a, s = a.reshape(-1, channels), np.asarray(sigma, np.float64).reshape(-1, channels)
    resolved = (s <= RESOLVED_SIGMA * (hi - lo)).astype(np.float64)
    weight = shares[:, :, None] * resolved[:, None, :]  # (texels, R, C)
    total = weight.sum(axis=0)
    mean = (weight * a[:, None, :]).sum(axis=0) / np.maximum(total, 1e-300)
    return a - np.einsum("tr,rc->tc", shares, mean), weight, total


def region_sigmas(shares, answer, sigma, variance, lo: float, hi: float) -> np.ndarray:
    """(R, C) sigma of each region's constant: its least-squares variance plus the spread of the region's
    *resolved* texels (sigma at most ``RESOLVED_SIGMA`` of the range) around their own mean, beyond their
    noise: a region that is not constant in truth must not report the confidence of a constant.

    Around their own mean, not around the region's constant: a map that has not converged is offset from
    the truth region by region (measured on the ``piecewise`` case after 250 steps: its metallic regions
    read 0.80-0.86 where the truth is 1), and that offset is the map's lag, not detail that a constant
    misses; the weakly seen texels are left out for the same reason. How much of the spread is the truth's and
    how much the map's own error, the views are asked later (``fitting.detail``)."""
    channels = variance.shape[1]
    s = np.asarray(sigma, np.float64).reshape(-1, channels)
    deviation, weight, total = resolved_deviations(shares, answer, s, lo, hi)
    excess = deviation ** 2 - s ** 2
    if not UNBIASED_SPREAD:
        excess = np.maximum(excess, 0.0)  # each texel's own, before the mean
    safe = np.maximum(total, 1e-300)
    spread = np.maximum(np.where(total > 0, (weight * excess[:, None, :]).sum(axis=0) / safe, 0.0), 0.0)
    return np.sqrt(np.minimum(variance + spread, (hi - lo) ** 2 / 12.0))


def region_values(labels: np.ndarray, answer, count: int) -> np.ndarray:
    """(count, C): the value each region holds in a region-constant ``answer`` (h, w, C) on ``labels``' grid."""
    answer = np.asarray(answer, np.float64)
    flat = answer.reshape(-1, answer.shape[-1])
    values = np.zeros((count, answer.shape[-1]))
    for r in range(count):
        where = np.flatnonzero(labels.ravel() == r)
        if where.size:
            values[r] = flat[where[0]]
    return values


def shared_map(model: RegionModel, answer, sigma, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    """(answer, sigma) of the map with every texel combined with its region's prediction by their variances:
    a resolved texel keeps its value, one no view resolves takes its region's."""
    answer = np.asarray(answer, np.float64)
    s2 = np.maximum(np.asarray(sigma, np.float64), 1e-6) ** 2
    mean, var = model.prediction(answer.shape)
    var = np.maximum(var, 1e-12)
    combined = (answer / s2 + mean / var) / (1.0 / s2 + 1.0 / var)
    return np.clip(combined, lo, hi), np.sqrt(1.0 / (1.0 / s2 + 1.0 / var))


__all__ = ["Partition", "RegionModel", "partitions", "colour_partition", "base_colour_texture", "fit_regions",
           "shared_map", "region_sigmas", "resolved_deviations", "texel_evidence", "floored_variance", "region_values",
           "perceptual", "shares_of", "label_grid", "REGION_GRID", "COLOUR_COUNTS"]
