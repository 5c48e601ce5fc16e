"""The deformable skin surface: rest vertices, triangles and skinning weights over the joint frames.

A `Surface` is what every image, silhouette and fit later uses: `skinning.skin` carries its rest
vertices to a posture, and `vertex_normals` shades the result. The weights are over the 20 joint
frames of `jaxhand.skeleton` (link j is the bone from joint j to its child; the wrist's link is
the palm), one row per vertex, non-negative, summing to 1.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

__all__ = ["Surface", "vertex_normals", "NUM_FRAMES"]

from ._checks import is_concrete
from .compilation_cache import on_device
from .skeleton import N_JOINTS

NUM_FRAMES = N_JOINTS
"""Number of joint frames a `Surface`'s weights run over (wrist, 3 thumb joints, 4 x 4 fingers)."""

_WEIGHT_SUM_TOL = 1e-4  # loose enough for float32 weights read from files




class Surface(eqx.Module):
    """A triangle mesh at rest with per-vertex linear-blend skinning weights.

    **Fields:**

    - `vertices`: `(V, 3)` rest positions [m], in the skeleton's world frame at rest.
    - `faces`: `(F, 3)` int32 vertex indices of each triangle (counter-clockwise seen from outside).
    - `weights`: `(V, 20)` skinning weight of each vertex on each joint frame; rows are >= 0
      and sum to 1.

    Constructing one checks shapes (always, also under `jit`) and, when the arrays are concrete,
    values: vertices are finite, faces index existing vertices, weights are non-negative and
    rows sum to 1 (within 1e-4). A violation raises `ValueError` naming the argument.
    """

    vertices: Float[Array, "V 3"]
    faces: Int[Array, "F 3"]
    weights: Float[Array, "V 20"]

    def __init__(self, vertices, faces, weights):
        """**Arguments:**

        - `vertices`: `(V, 3)` rest positions [m].
        - `faces`: `(F, 3)` integer vertex indices (stored as int32).
        - `weights`: `(V, 20)` skinning weights, rows >= 0 summing to 1.

        **Raises:** `ValueError` on a wrong shape, a NaN or infinite vertex, a face index outside
        `[0, V)`, a negative weight or a weight row that does not sum to 1.
        """
        vertices = on_device(vertices)
        weights = on_device(weights)
        faces_np = None
        if is_concrete(faces):
            faces_np = np.asarray(faces)  # range-checked below as given, before the int32 cast wraps 2**32 to 0
            real = np.issubdtype(faces_np.dtype, np.integer) or np.issubdtype(faces_np.dtype, np.floating)
            if faces_np.size and not real:  # a boolean mask indexed vertices 0 and 1; text failed in NumPy
                raise ValueError(f"faces must hold integer vertex indices, got dtype {faces_np.dtype}")
            if faces_np.size and not np.issubdtype(faces_np.dtype, np.integer):
                if not np.all(faces_np == np.round(faces_np)):
                    raise ValueError(f"faces must hold integer vertex indices, got dtype {faces_np.dtype}")
            faces = on_device(faces_np.astype(np.int32))
        else:
            faces = faces.astype(jnp.int32)
        if not jnp.issubdtype(vertices.dtype, jnp.floating):
            vertices = vertices.astype(jnp.result_type(float))
        if not jnp.issubdtype(weights.dtype, jnp.floating):
            weights = weights.astype(jnp.result_type(float))
        if vertices.ndim != 2 or vertices.shape[-1] != 3:
            raise ValueError(f"vertices must have shape (V, 3), got {vertices.shape}")
        n = vertices.shape[0]
        if faces.ndim != 2 or faces.shape[-1] != 3:
            raise ValueError(f"faces must have shape (F, 3), got {faces.shape}")
        if weights.shape != (n, NUM_FRAMES):
            raise ValueError(
                f"weights must have shape (V, {NUM_FRAMES}) = ({n}, {NUM_FRAMES}) for {n} vertices, "
                f"got {weights.shape}"
            )
        if faces_np is not None and faces_np.size:
            lo, hi = int(faces_np.min()), int(faces_np.max())
            if lo < 0 or hi >= n:
                raise ValueError(f"faces index vertices out of range [0, {n}): min {lo}, max {hi}")
        if is_concrete(vertices) and n and not np.all(np.isfinite(np.asarray(vertices))):
            bad = np.flatnonzero(~np.all(np.isfinite(np.asarray(vertices)), axis=1))
            raise ValueError(f"vertices must be finite: {len(bad)} hold NaN or inf (first {bad[:5].tolist()})")
        if is_concrete(weights) and n:
            w = np.asarray(weights, dtype=np.float64)
            if not np.all(np.isfinite(w)):
                raise ValueError("weights must be finite")
            if w.min() < -_WEIGHT_SUM_TOL:
                raise ValueError(f"weights must be non-negative, got min {w.min():.3g}")
            err = np.abs(w.sum(axis=1) - 1.0).max()
            if err > _WEIGHT_SUM_TOL:
                raise ValueError(f"weights rows must sum to 1, worst row is off by {err:.3g}")
        self.vertices = vertices
        self.faces = faces
        self.weights = weights

    @property
    def num_vertices(self) -> int:
        return self.vertices.shape[0]

    @property
    def num_faces(self) -> int:
        return self.faces.shape[0]

    def normals(self) -> Float[Array, "V 3"]:
        """Unit area-weighted vertex normals of the rest surface (see `vertex_normals`)."""
        return vertex_normals(self.vertices, self.faces)


def _safe_unit(v: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3"]:
    # Double-where: a zero vector maps to zero with a zero (not NaN) gradient. NaN (from NaN or
    # infinite vertices) is not "zero": it propagates, so bad input never reads as a valid
    # zero normal.
    sq = jnp.sum(v * v, axis=-1, keepdims=True)
    tiny = jnp.finfo(v.dtype).tiny
    zero = sq <= tiny
    return jnp.where(zero, 0.0, v / jnp.sqrt(jnp.where(zero, 1.0, sq)))


def _vertex_normals_single(vertices: Float[ArrayLike, "V 3"], faces: Int[ArrayLike, "F 3"]) -> Float[Array, "V 3"]:
    a = vertices[faces[:, 0]]
    b = vertices[faces[:, 1]]
    c = vertices[faces[:, 2]]
    # |cross| = twice the triangle area, so summing raw cross products weights by area; a
    # degenerate face contributes exactly zero.
    face_n = jnp.cross(b - a, c - a)
    acc = jnp.zeros_like(vertices)
    acc = acc.at[faces[:, 0]].add(face_n)
    acc = acc.at[faces[:, 1]].add(face_n)
    acc = acc.at[faces[:, 2]].add(face_n)
    return _safe_unit(acc)


def vertex_normals(
    vertices: Float[ArrayLike, "*batch V 3"], faces: Int[ArrayLike, "F 3"]
) -> Float[Array, "*batch V 3"]:
    """Area-weighted unit vertex normals of a triangle mesh.

    Each vertex normal is the normalized sum of the (unnormalized) normals of its incident
    triangles, so larger triangles count more. Degenerate triangles contribute nothing; a vertex
    with no (non-degenerate) incident triangle gets the zero vector, with finite gradients. A NaN
    or infinite vertex gives NaN normals at its own and its neighbours' vertices (never a silent
    zero).

    **Arguments:**

    - `vertices`: `(*batch, V, 3)` positions [m], any frame.
    - `faces`: `(F, 3)` int vertex indices in `[0, V)`, counter-clockwise seen from outside.

    **Returns:** `(*batch, V, 3)` unit normals (outward for counter-clockwise faces), same frame.

    **Raises:** `ValueError` for a wrong shape, non-integer faces, or (when `faces` is concrete)
    a face index outside `[0, V)`.
    """
    vertices = jnp.asarray(vertices)
    faces_host = np.asarray(faces) if is_concrete(faces) else None
    faces = jnp.asarray(faces)
    if vertices.ndim < 2 or vertices.shape[-1] != 3:
        raise ValueError(f"vertices must have shape (*batch, V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[-1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {faces.shape}")
    if not jnp.issubdtype(faces.dtype, jnp.integer):
        raise ValueError(f"faces must hold integer vertex indices, got dtype {faces.dtype}")
    if faces_host is not None and faces_host.size:
        # JAX clamps an index past the end and wraps a negative one: such a face would be
        # another triangle's normal, silently (a Surface's faces are checked when it is built)
        n, lo, hi = vertices.shape[-2], int(faces_host.min()), int(faces_host.max())
        if lo < 0 or hi >= n:
            raise ValueError(f"faces index vertices out of range [0, {n}): min {lo}, max {hi}")
    batch = vertices.shape[:-2]
    flat = vertices.reshape((-1,) + vertices.shape[-2:])
    out = jax.vmap(_vertex_normals_single, in_axes=(0, None))(flat, faces)
    return out.reshape(batch + vertices.shape[-2:])
