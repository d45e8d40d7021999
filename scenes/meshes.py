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
