"""UV islands of a fitted map, and resampling between ladder levels that never blends two islands.

A texture atlas packs the surface into islands separated by gutters; two texels
side by side in the atlas often show far-apart parts of the surface. A plain
box or bilinear resample (``fitting.resample.resize``), and Mitsuba's bilinear
lookup in a coarse texture, blend them. This module finds the islands and
resamples within them:

- ``triangle_islands``: the UV triangles of the meshes carrying the map, joined
  into islands where they share a UV corner. Islands come from the mesh, not
  from covered texels, because texel connectivity depends on the resolution: at
  a coarse level a gutter thinner than a texel would join two islands, and a
  thin island would fall apart.
- ``rasterise``: every texel whose centre lies in a UV triangle takes that
  triangle's island (a triangle holding no centre claims its corners' texels); texels no triangle covers are gutter
  (-1). A coarser grid's label is the majority island of the fine texels whose
  centres it holds.
- ``IslandAtlas``: downsampling averages, per coarse texel, only the fine
  texels of its own island; upsampling keeps the bilinear weights of the coarse
  texels of the fine texel's island (renormalised; a fine texel with none of
  them among its four takes the nearest coarse texel of its island); gutter
  texels are padded from the nearest island texel, so that a bilinear lookup at
  an island's border reads the island's own values. A map constant per island
  survives down and up exactly.
- ``IslandAtlas.to_fine``: the upsampling as a Dr.Jit operation (4 gathers and a
  weighted sum, its adjoint a scatter-add), so that a fit at a coarse level
  renders the map at the finest level's resolution, where no coarse texel is
  blended across islands by the renderer's lookup.

The fit uses it where ``fit.islands`` is true (the default; measured on the corpus: docs/fitting.md). A
map with one island (a plane, a sphere primitive, a mesh without UVs) gets no atlas (``atlas_for``
returns None) and keeps the plain resampling.
"""
from __future__ import annotations

import numpy as np

from .resample import resize

#: UV corners closer than this (in UV units) are one corner: meshes split vertices at normal or tangent
#: seams, and such copies of one UV corner must not split an island.
WELD = 2.0 ** -20
#: A texel centre this close outside a triangle's edge (in texels) still counts as inside: centres on an
#: edge shared by two triangles must belong to one of them.
EDGE_SLACK = 1e-6


# ---------------------------------------------------------------- islands of a mesh
def mesh_uv_triangles(shapes) -> np.ndarray:
    """(F, 3, 2) UV triangles of the meshes among ``shapes`` that have UVs (empty if none)."""
    import mitsuba as mi

    triangles = []
    for shape in shapes:
        params = mi.traverse(shape)
        if "vertex_texcoords" not in params.keys() or "faces" not in params.keys():
            continue  # a primitive (sphere, rectangle): its UVs are a parameterisation, one island
        uv = np.asarray(params["vertex_texcoords"].numpy(), np.float64).reshape(-1, 2)
        faces = np.asarray(params["faces"].numpy(), np.int64).reshape(-1, 3)
        if len(uv) and len(faces):
            triangles.append(uv[faces])
    return np.concatenate(triangles) if triangles else np.zeros((0, 3, 2))


def triangle_islands(triangles: np.ndarray) -> np.ndarray:
    """Island index (F,) of every UV triangle: connected components of triangles sharing a UV corner."""
    from scipy.sparse import coo_matrix  # here, not at the top: ``import fitting`` stays quick
    from scipy.sparse.csgraph import connected_components

    if len(triangles) == 0:
        return np.zeros(0, np.int64)
    corners = np.round(triangles.reshape(-1, 2) / WELD).astype(np.int64)
    _, vertex = np.unique(corners, axis=0, return_inverse=True)
    vertex = vertex.reshape(-1, 3)
    count = int(vertex.max()) + 1
    # Each triangle links its three corners; the corners' components are the islands.
    rows = np.concatenate([vertex[:, 0], vertex[:, 1]])
    cols = np.concatenate([vertex[:, 1], vertex[:, 2]])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(count, count))
    _, component = connected_components(graph, directed=False)
    return component[vertex[:, 0]]


def rasterise(triangles: np.ndarray, islands: np.ndarray, shape) -> np.ndarray:
    """(h, w) int labels: the island of the triangle covering each texel centre, -1 where none does (a
    triangle that covers no centre claims its centroid's texel if it is free). UVs wrap (Mitsuba's
    textures repeat): a triangle is moved by whole periods to the atlas's own square first."""
    h, w = int(shape[0]), int(shape[1])
    labels = np.full((h, w), -1, np.int64)
    if len(triangles) == 0:
        return labels
    scale = np.array([w, h], np.float64)
    tri = triangles - np.floor(triangles.mean(axis=1, keepdims=True))  # wrap into [0, 1) by the centroid
    p = tri * scale - 0.5  # texel coordinates: texel (i, j) has its centre at (j, i)
    lo = np.ceil(p.min(axis=1) - EDGE_SLACK).astype(np.int64)
    hi = np.floor(p.max(axis=1) + EDGE_SLACK).astype(np.int64)
    span = np.clip(hi - lo + 1, 0, [w, h])  # a triangle wider than the atlas covers at most every column once
    count = span[:, 0] * span[:, 1]
    owner = np.repeat(np.arange(len(tri)), count)
    local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    x = lo[owner, 0] + local % span[owner, 0]
    y = lo[owner, 1] + local // span[owner, 0]
    a, b, c = p[owner, 0], p[owner, 1], p[owner, 2]
    inside = _inside(a, b, c, np.stack([x, y], -1).astype(np.float64))
    labels[y[inside] % h, x[inside] % w] = islands[owner[inside]]
    # A triangle smaller than a texel may hold no centre: the texel of its centroid is its own, where no
    # other triangle's centre claimed it (a sliver island must not vanish).
    empty = np.bincount(owner[inside], minlength=len(tri)) == 0
    centroid = np.floor(tri[empty].mean(axis=1) * scale).astype(np.int64)
    rows, cols = centroid[:, 1] % h, centroid[:, 0] % w
    free = labels[rows, cols] < 0
    labels[rows[free], cols[free]] = islands[empty][free]
    return labels


def _inside(a, b, c, q) -> np.ndarray:
    """Whether the points ``q`` lie in the triangles (a, b, c) (either winding; edges included)."""
    def edge(p0, p1):
        return (p1[:, 0] - p0[:, 0]) * (q[:, 1] - p0[:, 1]) - (p1[:, 1] - p0[:, 1]) * (q[:, 0] - p0[:, 0])

    e0, e1, e2 = edge(a, b), edge(b, c), edge(c, a)
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    sign = np.where(area < 0, -1.0, 1.0)
    slack = EDGE_SLACK * np.maximum(np.abs(area), 1e-12)
    return (np.abs(area) > 0) & (sign * e0 >= -slack) & (sign * e1 >= -slack) & (sign * e2 >= -slack)


# ---------------------------------------------------------------- grids
def parent_texels(fine_shape, coarse_shape) -> np.ndarray:
    """(H * W,) flat index of the coarse texel holding each fine texel's centre."""
    (H, W), (h, w) = fine_shape, coarse_shape
    rows = np.minimum(((np.arange(H) + 0.5) * h / H).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(W) + 0.5) * w / W).astype(np.int64), w - 1)
    return (rows[:, None] * w + cols[None, :]).ravel()


def majority_labels(fine_labels: np.ndarray, shape) -> np.ndarray:
    """(h, w) labels of a coarser grid: per coarse texel, the island most of its fine island texels hold
    (gutter texels do not vote, so that a small island survives at a coarse level); -1 where none."""
    h, w = int(shape[0]), int(shape[1])
    out = np.full(h * w, -1, np.int64)
    parent = parent_texels(fine_labels.shape, (h, w))
    flat = fine_labels.ravel()
    keep = flat >= 0
    if not keep.any():
        return out.reshape(h, w)
    pairs, votes = np.unique(np.stack([parent[keep], flat[keep]], -1), axis=0, return_counts=True)
    order = np.lexsort((votes, pairs[:, 0]))  # by coarse texel, then by votes: the last of a run wins
    pairs = pairs[order]
    last = np.r_[pairs[1:, 0] != pairs[:-1, 0], True]
    out[pairs[last, 0]] = pairs[last, 1]
    return out.reshape(h, w)


def nearest_texel(mask: np.ndarray) -> np.ndarray:
    """(h * w,) flat index of the nearest texel where ``mask`` is true (Euclidean, in texels)."""
    from scipy import ndimage

    h, w = mask.shape
    _, (rows, cols) = ndimage.distance_transform_edt(~mask, return_indices=True)
    return (rows * w + cols).ravel()


# ---------------------------------------------------------------- the atlas
class IslandAtlas:
    """The islands of one map at its finest ladder level, and island-aware resampling between levels."""

    def __init__(self, fine_labels: np.ndarray):
        self.fine_labels = np.asarray(fine_labels, np.int64)
        self.fine_shape = tuple(self.fine_labels.shape)
        self.count = int(len(np.unique(self.fine_labels[self.fine_labels >= 0])))
        self._labels = {self.fine_shape: self.fine_labels}
        self._operators: dict = {}
        self._jit: dict = {}

    @classmethod
    def from_triangles(cls, triangles: np.ndarray, shape) -> "IslandAtlas":
        return cls(rasterise(triangles, triangle_islands(triangles), shape))

    def labels(self, shape) -> np.ndarray:
        """(h, w) island labels at ``shape`` (-1: gutter)."""
        shape = (int(shape[0]), int(shape[1]))
        if shape not in self._labels:
            if shape[0] * shape[1] > self.fine_labels.size:  # finer than the atlas (a full-size map): nearest
                rows = parent_texels(shape, self.fine_shape).reshape(shape)
                self._labels[shape] = self.fine_labels.ravel()[rows]
            else:
                self._labels[shape] = majority_labels(self.fine_labels, shape)
        return self._labels[shape]

    # ------------------------------------------------------------ numpy
    def resize(self, image, shape) -> np.ndarray:
        """``image`` (h, w[, C]) resampled to ``shape`` within islands: down by island means, up by
        island-restricted bilinear weights; gutters padded from the nearest island texel."""
        image = np.asarray(image, np.float64)
        squeeze = image.ndim == 2
        flat = image.reshape(image.shape[0] * image.shape[1], -1)
        source, target = tuple(image.shape[:2]), (int(shape[0]), int(shape[1]))
        if target == source:
            out = flat.copy()
        elif target[0] * target[1] < source[0] * source[1]:
            out = self._downsample(flat, source, target)
        else:
            index, weight = self.upsample_operator(source, target)
            out = np.einsum("nk,nkc->nc", weight, flat[index])
        out = out.reshape(*target, -1)
        return out[..., 0] if squeeze else out

    def _downsample(self, flat: np.ndarray, source, target) -> np.ndarray:
        """Per target texel, the mean of the source texels of its own island whose centres it holds."""
        src, tgt = self.labels(source).ravel(), self.labels(target).ravel()
        parent = parent_texels(source, target)
        keep = (src >= 0) & (src == tgt[parent])
        n = target[0] * target[1]
        counts = np.bincount(parent[keep], minlength=n).astype(np.float64)
        sums = np.stack([np.bincount(parent[keep], weights=flat[keep, c], minlength=n)
                         for c in range(flat.shape[1])], -1)
        valued = counts > 0
        if not valued.any():  # no island at all: the plain resample
            return resize(flat.reshape(*source, -1), target).reshape(n, -1)
        out = np.zeros((n, flat.shape[1]))
        out[valued] = sums[valued] / counts[valued, None]
        return out[nearest_texel(valued.reshape(target))]  # the rest padded from the nearest valued texel

    def upsample_operator(self, coarse_shape, fine_shape) -> tuple[np.ndarray, np.ndarray]:
        """(index (N, 4), weight (N, 4)): each of the N fine texels as a weighted sum of 4 coarse texels
        (flat indices), bilinear weights restricted to its island and renormalised; cached."""
        key = (tuple(coarse_shape), tuple(fine_shape))
        if key not in self._operators:
            self._operators[key] = _island_bilinear(self.labels(coarse_shape), self.labels(fine_shape))
        return self._operators[key]

    # ------------------------------------------------------------ Dr.Jit
    def to_fine(self, tensor):
        """A Dr.Jit (h, w, C) tensor upsampled to the finest level within islands (differentiable: gathers,
        whose adjoint is a scatter-add); the finest level itself, and a grid at least as fine (a region model's
        answer lives on its partition's grid, often finer than the ladder's last level), are returned as they
        are: resampling those to the finest level would point-sample them (measured: a region model judged at
        32² where it had been refitted at 256², on WaterBottle: docs/fitting.md, "Maps that respect the atlas")."""
        import drjit as dr
        import mitsuba as mi

        h, w, channels = (int(s) for s in tensor.shape)
        if h >= self.fine_shape[0] and w >= self.fine_shape[1]:
            return tensor
        key = (h, w)
        if key not in self._jit:
            index, weight = self.upsample_operator((h, w), self.fine_shape)
            self._jit[key] = ([mi.UInt32(np.ascontiguousarray(index[:, k], np.uint32)) for k in range(4)],
                              [mi.Float(np.ascontiguousarray(weight[:, k], np.float32)) for k in range(4)])
        indices, weights = self._jit[key]
        size = self.fine_shape[0] * self.fine_shape[1] * channels
        slot = dr.arange(mi.UInt32, size)
        texel, channel = slot // channels, slot % channels
        flat = tensor.array
        out = mi.Float(0.0)
        for k in range(4):
            source = dr.gather(mi.UInt32, indices[k], texel) * channels + channel
            out = dr.fma(dr.gather(mi.Float, weights[k], texel), dr.gather(mi.Float, flat, source), out)
        return mi.TensorXf(out, (*self.fine_shape, channels))


def _bilinear(coarse_shape, fine_shape) -> tuple[np.ndarray, np.ndarray]:
    """Plain bilinear (index, weight) of ``fitting.resample``'s convention (texel centres at (i + 0.5) / n,
    edges clamped)."""
    (h, w), (H, W) = coarse_shape, fine_shape

    def axis(n_in, n_out):
        pos = np.clip((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0, n_in - 1)
        i0 = np.floor(pos).astype(np.int64)
        return i0, np.minimum(i0 + 1, n_in - 1), pos - i0

    y0, y1, fy = (a[:, None] for a in axis(h, H))
    x0, x1, fx = (a[None, :] for a in axis(w, W))
    index = np.stack(np.broadcast_arrays(y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1), -1)
    weight = np.stack(np.broadcast_arrays((1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx), -1)
    return index.reshape(-1, 4), weight.reshape(-1, 4)


def _island_bilinear(coarse_labels: np.ndarray, fine_labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The island-restricted bilinear operator from ``coarse_labels``' grid to ``fine_labels``' grid."""
    index, weight = _bilinear(coarse_labels.shape, fine_labels.shape)
    coarse, fine = coarse_labels.ravel(), fine_labels.ravel()
    island = fine >= 0
    weight = np.where(coarse[index] == fine[:, None], weight, 0.0)
    total = weight.sum(axis=1)
    ok = island & (total > 0)
    weight[ok] /= total[ok, None]
    _nearest_same_island(index, weight, np.flatnonzero(island & ~ok), coarse_labels, fine_labels)
    if island.any():  # gutter texels copy the operator of their nearest island texel: padding across seams
        nearest = nearest_texel(island.reshape(fine_labels.shape))
        index, weight = index[nearest], weight[nearest]
    return index, weight


def _nearest_same_island(index, weight, orphans, coarse_labels, fine_labels):
    """In place: each orphan fine texel (no coarse texel of its island among its four) takes the nearest coarse
    texel of its island, or, where the island has none at this level, the nearest coarse island texel."""
    if len(orphans) == 0:
        return
    (h, w), (H, W) = coarse_labels.shape, fine_labels.shape
    coarse = coarse_labels.ravel()
    fine_pos = np.stack([(orphans // W + 0.5) / H, (orphans % W + 0.5) / W], -1)
    any_island = np.flatnonzero(coarse >= 0)
    for label in np.unique(fine_labels.ravel()[orphans]):
        pick = fine_labels.ravel()[orphans] == label
        candidates = np.flatnonzero(coarse == label)
        if len(candidates) == 0:
            candidates = any_island
        coarse_pos = np.stack([(candidates // w + 0.5) / h, (candidates % w + 0.5) / w], -1)
        d = ((fine_pos[pick, None, :] - coarse_pos[None, :, :]) ** 2).sum(-1)
        rows = orphans[pick]
        index[rows] = candidates[np.argmin(d, axis=1)][:, None]
        weight[rows] = [1.0, 0.0, 0.0, 0.0]


def atlas_for(shapes, fine_shape) -> IslandAtlas | None:
    """The atlas of the map the ``shapes`` carry, at its finest level; None where the meshes' UVs form fewer
    than two islands (one island: the plain resampling is island-aware already, and costs less)."""
    triangles = mesh_uv_triangles(shapes)
    if len(triangles) == 0:
        return None
    atlas = IslandAtlas.from_triangles(triangles, fine_shape)
    return atlas if atlas.count >= 2 else None


__all__ = ["IslandAtlas", "atlas_for", "mesh_uv_triangles", "triangle_islands", "rasterise", "majority_labels",
           "parent_texels", "nearest_texel"]
