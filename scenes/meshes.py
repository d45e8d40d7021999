"""Triangle meshes built in memory (no file on disk), with their BSDF and emitter.

Why not Mitsuba's ``rectangle``: its uv (0, 0) is the bottom-left corner while
its ``bitmap`` texture puts uv (0, 0) at the image's top row, so a texture on a
rectangle comes out upside down. The course's quad and the glTF loader both
need the glTF convention (uv (0, 0) = top-left of the image), so they build
meshes with explicit UVs here.
"""
from __future__ import annotations

import numpy as np


def make_mesh(name: str, positions, faces, normals=None, uvs=None, bsdf: dict | None = None,
              emitter: dict | None = None, attributes: dict | None = None):
    """A ``mi.Mesh`` from numpy arrays, ready to be a value in a scene dict.

    ``positions`` (N, 3), ``faces`` (F, 3) vertex indices, optional ``normals``
    (N, 3) and ``uvs`` (N, 2); ``bsdf``/``emitter`` are plugin dicts;
    ``attributes`` maps names such as ``"vertex_tangent"`` to (N, k) arrays.
    """
    import mitsuba as mi

    from .loader import load_dict

    positions = np.asarray(positions, np.float32).reshape(-1, 3)
    faces = np.asarray(faces, np.uint32).reshape(-1, 3)
    props = mi.Properties()
    if bsdf is not None:
        props["bsdf"] = load_dict(bsdf)  # a plugin's refusal as one line
    if emitter is not None:
        props["emitter"] = load_dict(emitter)
    mesh = mi.Mesh(name, len(positions), len(faces), props,
                   has_vertex_normals=normals is not None, has_vertex_texcoords=uvs is not None)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(positions.ravel())
    params["faces"] = mi.UInt32(faces.ravel())
    if normals is not None:
        params["vertex_normals"] = mi.Float(np.asarray(normals, np.float32).reshape(-1, 3).ravel())
    if uvs is not None:
        params["vertex_texcoords"] = mi.Float(np.asarray(uvs, np.float32).reshape(-1, 2).ravel())
    params.update()
    for key, values in (attributes or {}).items():
        values = np.asarray(values, np.float32)
        width = 1 if values.ndim == 1 else values.shape[1]
        mesh.add_attribute(key, width, mi.Float(values.ravel()))
    return mesh


def quad(name: str = "quad", size: float = 1.0, bsdf: dict | None = None, emitter: dict | None = None,
         to_world=None):
    """The course's TP8 quad: two triangles in the z = 0 plane facing +z, half-extent ``size``.

    UVs follow glTF: (0, 0) at the top-left corner (-size, +size), u to the
    right, v downwards, so an image shows upright seen from +z with +y up.
    ``to_world`` (a ``mi.ScalarTransform4f``) is baked into the vertices.
    """
    s = float(size)
    positions = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]], np.float32)
    normals = np.array([[0, 0, 1]] * 4, np.float32)
    if to_world is not None:
        m = np.array(to_world.matrix, dtype=np.float64).reshape(4, 4)
        positions = (positions @ m[:3, :3].T + m[:3, 3]).astype(np.float32)
        n = normals @ np.linalg.inv(m[:3, :3])  # normals take the inverse transpose
        normals = (n / np.linalg.norm(n, axis=1, keepdims=True)).astype(np.float32)
    uvs = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    faces = np.array([[0, 3, 2], [0, 2, 1]], np.uint32)  # counter-clockwise seen from +z
    return make_mesh(name, positions, faces, normals, uvs, bsdf=bsdf, emitter=emitter)


# ---------------------------------------------------------------- a fragmented UV atlas
#: The four turns an island may take in its atlas cell: (s, t) -> the cell's local (x, y).
_TURNS = (lambda s, t: (s, t), lambda s, t: (1 - t, s), lambda s, t: (1 - s, 1 - t), lambda s, t: (t, 1 - s))
#: Their inverses: the cell's local (x, y) -> the patch's (s, t).
_UNTURNS = (lambda x, y: (x, y), lambda x, y: (y, 1 - x), lambda x, y: (1 - x, 1 - y), lambda x, y: (1 - y, x))
#: The six cube faces as (normal axis, sign, first tangent axis, second tangent axis).
_CUBE_FACES = ((0, 1, 2, 1), (0, -1, 2, 1), (1, 1, 0, 2), (1, -1, 0, 2), (2, 1, 0, 1), (2, -1, 0, 1))


class AtlasSphere:
    """A unit sphere UV-unwrapped into many small islands, shuffled and turned over the atlas, with gutters.

    The sphere is a cube projected onto it: each of the six faces is cut into ``patches`` x ``patches``
    patches, and each patch becomes one UV island: a square in a cell of a ``grid`` x ``grid`` atlas,
    the cells assigned at random (``seed``) and each island turned by a random multiple of 90 degrees.
    ``gutter`` is the empty margin on every side of an island, as a fraction of its cell. Neighbours on
    the surface are thus far apart in the atlas, and a texel's neighbours in the atlas mostly lie on
    other islands: the layout of a real asset's atlas, which a resampler that ignores islands blends.

    ``mesh(name, bsdf)`` builds the ``mi.Mesh``; ``island_map(size)`` gives every texel's island (-1 in
    gutters); ``surface_points(size)`` the point of the sphere each island texel shows, so that a truth
    can be defined on the surface and baked into the atlas (``bake``).
    """

    def __init__(self, patches: int = 3, grid: int | None = None, gutter: float = 0.12, quads: int = 4,
                 seed: int = 0):
        self.patches, self.quads, self.gutter = int(patches), int(quads), float(gutter)
        self.count = 6 * self.patches ** 2
        self.grid = int(grid) if grid is not None else int(np.ceil(np.sqrt(self.count)))
        if self.grid ** 2 < self.count:
            raise ValueError(f"an atlas of {self.grid}² cells cannot hold {self.count} islands")
        if not 0.0 <= self.gutter < 0.5:
            raise ValueError(f"gutter must lie in [0, 0.5), got {self.gutter}")
        rng = np.random.default_rng(seed)
        self.cells = rng.permutation(self.grid ** 2)[: self.count]  # island -> atlas cell
        self.turns = rng.integers(0, 4, self.count)  # island -> quarter turns

    # ------------------------------------------------------------ geometry
    def _island(self, index: int) -> tuple[int, int, int]:
        """(cube face, patch column, patch row) of island ``index``."""
        face, rest = divmod(index, self.patches ** 2)
        row, column = divmod(rest, self.patches)
        return face, column, row

    def surface_point(self, index: int, s, t) -> np.ndarray:
        """The sphere point at patch coordinates (s, t) in [0, 1]² of island ``index``: (..., 3)."""
        face, column, row = self._island(index)
        axis, sign, first, second = _CUBE_FACES[face]
        s, t = np.asarray(s, np.float64), np.asarray(t, np.float64)
        point = np.zeros(s.shape + (3,))
        point[..., axis] = sign
        point[..., first] = -1 + 2 * (column + s) / self.patches
        point[..., second] = -1 + 2 * (row + t) / self.patches
        return point / np.linalg.norm(point, axis=-1, keepdims=True)

    def rect(self, index: int) -> tuple[float, float, float, float]:
        """The island's UV rectangle (u0, v0, u1, v1), gutters excluded."""
        row, column = divmod(int(self.cells[index]), self.grid)
        cell = 1.0 / self.grid
        return ((column + self.gutter) * cell, (row + self.gutter) * cell,
                (column + 1 - self.gutter) * cell, (row + 1 - self.gutter) * cell)

    def arrays(self):
        """(positions, faces, normals, uvs): every island its own vertices, so seams split the UVs."""
        n = self.quads + 1
        grid = np.linspace(0.0, 1.0, n)
        s, t = np.meshgrid(grid, grid)  # row-major: t down the rows
        positions, uvs, faces = [], [], []
        for index in range(self.count):
            u0, v0, u1, v1 = self.rect(index)
            x, y = _TURNS[self.turns[index]](s, t)
            positions.append(self.surface_point(index, s, t).reshape(-1, 3))
            uvs.append(np.stack([u0 + x * (u1 - u0), v0 + y * (v1 - v0)], -1).reshape(-1, 2))
            base = index * n * n
            for r in range(self.quads):
                for c in range(self.quads):
                    a, b, d, e = base + r * n + c, base + r * n + c + 1, base + (r + 1) * n + c, base + (r + 1) * n + c + 1
                    faces += [[a, d, e], [a, e, b]]
        positions, uvs, faces = np.concatenate(positions), np.concatenate(uvs), np.asarray(faces, np.int64)
        faces = _outward(positions, faces)
        return positions.astype(np.float32), faces.astype(np.uint32), positions.astype(np.float32), uvs.astype(np.float32)

    def mesh(self, name: str = "atlas_sphere", bsdf: dict | None = None):
        positions, faces, normals, uvs = self.arrays()
        return make_mesh(name, positions, faces, normals, uvs, bsdf=bsdf)

    # ------------------------------------------------------------ the atlas's texels
    def _texel_coordinates(self, size: int):
        """Per texel: its island (-1 in a gutter or an empty cell) and its patch coordinates (s, t)."""
        centres = (np.arange(size) + 0.5) / size
        u, v = np.meshgrid(centres, centres)
        column, row = np.floor(u * self.grid).astype(int), np.floor(v * self.grid).astype(int)
        x = (u * self.grid - column - self.gutter) / (1 - 2 * self.gutter)
        y = (v * self.grid - row - self.gutter) / (1 - 2 * self.gutter)
        inside = (x >= 0) & (x <= 1) & (y >= 0) & (y <= 1)
        island_of_cell = np.full(self.grid ** 2, -1)
        island_of_cell[self.cells] = np.arange(self.count)
        island = np.where(inside, island_of_cell[row * self.grid + column], -1)
        s, t = np.zeros_like(u), np.zeros_like(u)
        for turn in range(4):
            pick = self.turns[np.maximum(island, 0)] == turn
            s[pick], t[pick] = (a[pick] for a in _UNTURNS[turn](x, y))
        return island, s, t

    def island_map(self, size: int) -> np.ndarray:
        """(size, size) int: the island each texel belongs to, -1 where none (gutters, empty cells)."""
        return self._texel_coordinates(size)[0]

    def surface_points(self, size: int) -> np.ndarray:
        """(size, size, 3): the sphere point each island texel shows (zero in gutters)."""
        island, s, t = self._texel_coordinates(size)
        points = np.zeros((size, size, 3))
        for index in np.unique(island[island >= 0]):
            pick = island == index
            points[pick] = self.surface_point(index, s[pick], t[pick])
        return points

    def bake(self, field, size: int, fill=0.5) -> np.ndarray:
        """A texture (size, size, C) float32 of ``field(points (N, 3)) -> (N,) or (N, C)`` on the islands;
        gutter texels hold ``fill`` (no view sees them)."""
        island = self.island_map(size)
        points = self.surface_points(size)
        values = np.asarray(field(points[island >= 0]), np.float64)
        values = values[:, None] if values.ndim == 1 else values
        out = np.empty((size, size, values.shape[1]))
        out[...] = fill
        out[island >= 0] = values
        return out.astype(np.float32)


def _outward(positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces wound counter-clockwise seen from outside (a centred convex mesh: outward = away from 0)."""
    a, b, c = (positions[faces[:, i]] for i in range(3))
    inward = np.einsum("ij,ij->i", np.cross(b - a, c - a), a + b + c) < 0
    faces = faces.copy()
    faces[inward] = faces[inward][:, [0, 2, 1]]
    return faces
