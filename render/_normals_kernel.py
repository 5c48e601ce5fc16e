"""Compiled vertex normals for the rasterizer's per-frame upload (numba).

The renderer recomputes area-weighted vertex normals of the posed mesh every frame. In NumPy
that takes three gathers, a strided cross product and a sparse product; this is one pass over
the faces. Imported lazily by :func:`jaxhand.render.mesh.normals_kernel`; without numba the
NumPy path computes the same normals. Compiled once per machine (``cache=True``: later
processes load the cached machine code). Frame costs: ``benchmarks/results/render.md``.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(
    "float32(float32[:, ::1], intp[:, ::1], float32[:, ::1])", cache=True, nogil=True, boundscheck=False
)
def accumulate_normals(pos, faces, nrm):  # pragma: no cover - compiled (its callers are tested)
    """Write into ``nrm`` (V, 3) the sum of the (twice-area) normals of the faces at each
    vertex of ``pos`` (V, 3), face winding as given; return six times the mesh's signed volume
    (positive when the faces wind counter-clockwise seen from outside a closed mesh)."""
    for i in range(nrm.shape[0]):
        nrm[i, 0] = 0.0
        nrm[i, 1] = 0.0
        nrm[i, 2] = 0.0
    vol = np.float32(0.0)
    for t in range(faces.shape[0]):
        a, b, c = faces[t, 0], faces[t, 1], faces[t, 2]
        ax, ay, az = pos[a, 0], pos[a, 1], pos[a, 2]
        ux, uy, uz = pos[b, 0] - ax, pos[b, 1] - ay, pos[b, 2] - az
        wx, wy, wz = pos[c, 0] - ax, pos[c, 1] - ay, pos[c, 2] - az
        nx = uy * wz - uz * wy
        ny = uz * wx - ux * wz
        nz = ux * wy - uy * wx
        vol += ax * nx + ay * ny + az * nz  # v0 . (v1 - v0) x (v2 - v0) = v0 . v1 x v2
        for k in (a, b, c):
            nrm[k, 0] += nx
            nrm[k, 1] += ny
            nrm[k, 2] += nz
    return vol
