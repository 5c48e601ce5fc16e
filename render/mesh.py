"""Triangle-mesh arrays the rasterizer needs (NumPy, with a compiled kernel for the normals).

These work on NumPy arrays in float32, as the GPU does, and serve the per-frame upload of
:class:`~jaxhand.render.Renderer`: **unnormalised**, area-weighted vertex normals (the shader
normalises them), the vertex-face incidence they are summed with, whether a mesh is closed and
consistently oriented (which decides back-face culling), and bone pairs from a parent list.
For unit vertex normals in JAX (differentiable) use :func:`jaxhand.surface.vertex_normals`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = [
    "area_weighted_normals",
    "vertex_face_incidence",
    "is_closed",
    "bones_from_parents",
    "face_normals_into",
    "csr_matvecs",
    "normals_kernel",
]

_CSR_MATVECS = None
_NORMALS_KERNEL: Any = False  # False: not imported yet; None: numba unavailable


def _checked_faces(faces, n_vertices: int) -> np.ndarray:
    """``faces`` as an (F, 3) int64 array of indices into ``n_vertices`` vertices, else a
    `ValueError` naming what is wrong (NumPy's indexing raised an IndexError, or truncated
    float indices silently)."""
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
    if f.size and f.dtype.kind not in "iu":
        raise ValueError(f"faces must be integer vertex indices, got dtype {f.dtype}")
    f = f.astype(np.int64, copy=False)
    if f.size and (f.min() < 0 or f.max() >= n_vertices):
        raise ValueError(
            f"faces index out of range: indices span [{f.min()}, {f.max()}] but there are {n_vertices} vertices"
        )
    return f


def area_weighted_normals(vertices: np.ndarray, faces: np.ndarray, incidence=None) -> np.ndarray:
    """Area-weighted vertex normals of a triangle mesh, **not normalised** (zero for isolated
    vertices): what the renderer uploads and its shader normalises.

    **Arguments:**

    - ``vertices``: (V, 3) positions [m]; ``faces``: (F, 3) vertex indices.
    - ``incidence``: optional precomputed (V, F) sparse incidence (:func:`vertex_face_incidence`).

    **Returns:** (V, 3) float32, the sum over the faces at each vertex of their normals
    ``(v1 - v0) x (v2 - v0)`` (twice the face area long); the direction follows the winding.
    """
    v = np.asarray(vertices, dtype=np.float32)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {v.shape}")
    f = _checked_faces(faces, v.shape[0])
    v0, v1, v2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    fn = np.cross(v1 - v0, v2 - v0)
    if incidence is None:
        incidence = vertex_face_incidence(f, v.shape[0])
    return np.asarray(incidence @ fn, dtype=np.float32)


def vertex_face_incidence(faces: np.ndarray, n_vertices: int):
    """The (V, F) sparse CSR float32 matrix with a 1 where vertex v is a corner of face f."""
    import scipy.sparse as sp

    f = _checked_faces(faces, n_vertices)
    rows = f.reshape(-1)
    cols = np.repeat(np.arange(f.shape[0]), 3)
    data = np.ones(rows.shape[0], dtype=np.float32)
    return sp.csr_matrix((data, (rows, cols)), shape=(n_vertices, f.shape[0]))


def is_closed(faces: np.ndarray, n_vertices: int) -> bool:
    """Whether a triangle mesh is closed and consistently oriented: each directed edge occurs
    once and its reverse occurs too (every edge shared by two faces that traverse it in
    opposite directions)."""
    f = _checked_faces(faces, n_vertices)
    i, j = f.reshape(-1), f[:, [1, 2, 0]].reshape(-1)
    forward, reverse = np.sort(i * n_vertices + j), np.sort(j * n_vertices + i)
    return bool(np.all(forward[1:] != forward[:-1]) and np.array_equal(forward, reverse))


def bones_from_parents(parents: Sequence[int]) -> np.ndarray:
    """(E, 2) int64 bone index pairs ``(parent, child)`` from a parent list (-1 marks a root),
    for the renderer's ``bones=``. The hand's keypoint bones are
    :func:`jaxhand.skeleton.keypoint_bones`."""
    p = np.asarray(parents)
    if p.ndim != 1 or (p.size and p.dtype.kind not in "iu"):
        raise ValueError(f"parents must be a sequence of integer node indices, got shape {p.shape} {p.dtype}")
    n = p.shape[0]
    bad = ((p != -1) & ((p < 0) | (p >= n))) | (p == np.arange(n))  # out of range, or a node its own parent
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"parents[{i}] must be -1 (a root) or the index of another of the {n} nodes, got {int(p[i])}")
    return np.asarray([(p, i) for i, p in enumerate(parents) if p >= 0], dtype=np.int64).reshape(-1, 2)


def face_normals_into(vertices: np.ndarray, corners: tuple[np.ndarray, ...], scratch: tuple[np.ndarray, ...]):
    """Face normals (twice the area) of ``vertices`` without allocating.

    **Arguments:**

    - ``vertices``: (V, 3) float32.
    - ``corners``: the faces' three corner index columns, each (F,) intp.
    - ``scratch``: four (F, 3) float32 arrays and one (F,) float32 array, overwritten.

    **Returns:** ``(fn, vol6)``: fn (F, 3) float32 (``scratch[3]``) and six times the mesh's
    signed volume (positive when the faces wind counter-clockwise seen from outside a closed
    mesh).
    """
    a, b, c, fn, tmp = scratch
    i0, i1, i2 = corners
    np.take(vertices, i0, axis=0, out=a)
    np.take(vertices, i1, axis=0, out=b)
    np.take(vertices, i2, axis=0, out=c)
    np.subtract(b, a, out=b)
    np.subtract(c, a, out=c)
    for k, (p, q) in enumerate(((1, 2), (2, 0), (0, 1))):  # (b x c)_k = b_p c_q - b_q c_p
        np.multiply(b[:, p], c[:, q], out=fn[:, k])
        np.multiply(b[:, q], c[:, p], out=tmp)
        np.subtract(fn[:, k], tmp, out=fn[:, k])
    # the sum of v0 . (v1 - v0) x (v2 - v0) = v0 . v1 x v2
    return fn, float(np.vdot(a, fn))


def csr_matvecs(n_row, n_col, n_vecs, indptr, indices, data, x, y) -> None:
    """``y += A @ x`` for a CSR matrix A and row-major (n_col, n_vecs) ``x`` into (n_row, n_vecs)
    ``y`` (both flat), without allocating: SciPy's sparsetools kernel when it is importable (it
    sits behind ``A @ x``, whose dispatch costs more than the product for a hand-sized mesh),
    else the public product."""
    global _CSR_MATVECS
    if _CSR_MATVECS is None:
        try:
            from scipy.sparse._sparsetools import csr_matvecs as kernel

            _CSR_MATVECS = kernel
        except ImportError:  # a SciPy without the private module: the public product
            import scipy.sparse as sp

            def _CSR_MATVECS(m, n, k, ip, ind, d, xx, yy):
                a = sp.csr_matrix((d, ind, ip), shape=(m, n))
                yy += (a @ xx.reshape(n, k)).reshape(-1)

    _CSR_MATVECS(n_row, n_col, n_vecs, indptr, indices, data, x, y)


def normals_kernel():
    """The compiled normals kernel (:mod:`jaxhand.render._normals_kernel`,
    ``kernel(pos, faces, nrm) -> 6 * volume``), or None without numba (the NumPy path,
    :func:`face_normals_into` and :func:`csr_matvecs`, then computes the same normals)."""
    global _NORMALS_KERNEL
    if _NORMALS_KERNEL is False:
        try:
            from ._normals_kernel import accumulate_normals

            _NORMALS_KERNEL = accumulate_normals
        except ImportError:
            _NORMALS_KERNEL = None
    return _NORMALS_KERNEL
