"""A differentiable soft silhouette in pure JAX (SoftRas-style), and a loss to fit it.

For every pixel centre ``p`` and projected triangle ``f`` (Liu et al., Soft Rasterizer, 2019)::

    D(p, f) = sigmoid(s * d(p, f)^2 / sigma),    s = +1 if p is inside f, -1 outside,
    silhouette(p) = 1 - prod_f (1 - D(p, f)),

with ``d`` the 2-D distance from ``p`` to the boundary of the projected triangle, in pixels.
The product is taken in log space, ``log(1 - D) = -softplus(s d^2 / sigma)``, so it neither
underflows nor produces ``log(0)`` deep inside the mesh: ``silhouette = -expm1(sum_f
-softplus(...))``.

**Units.** ``sigma`` is in *squared pixels* of the rendered image: a pixel centre ``sqrt(sigma)``
pixels outside an isolated edge gets ``D = sigmoid(-1) = 0.27``; at ``2 sqrt(sigma)``, 0.018.
Small ``sigma`` (<= 0.1) approaches the hard (rasterized) silhouette; large ``sigma`` (1 to 20)
gives gradients that reach farther, for a coarse-to-fine fit.

**Conventions** are those of :mod:`jaxhand.camera` (OpenCV camera frame, pixel (row i, col j)
centred at ``(u, v) = (j + 0.5, i + 0.5)``, row 0 at the top). Faces are two-sided (a silhouette
does not care about winding).

**Clipping.** Faces with any vertex at camera depth ``z <= near`` or ``z >= far`` are dropped
(not clipped), so geometry behind or at the camera never explodes; their projection is computed
with a guarded (double ``where``) division, so values and gradients stay finite.

**Degenerate triangles.** A zero-area projected triangle has no inside: it contributes as a
segment (``D <= 1/2`` on it), as in SoftRas, so the image is continuous when a triangle flattens.
Zero-length edges are guarded with a double ``where``; values and gradients are finite. A face
whose three indices are equal, ``(i, i, i)``, is padding (a mesh padded to a fixed face count,
so that meshes of several sizes share one compiled program) and is skipped.

**How memory stays bounded** (:func:`soft_silhouette`): the image is cut into square tiles of
``tile_size`` pixels. Each face's screen bounding box, dilated by ``sqrt(20 sigma)`` pixels
(beyond which ``D < e^-20 = 2e-9``), lists the tiles it overlaps; the (face, tile) pairs of all
faces are enumerated into a fixed-size list of ``max_pairs`` entries (an exclusive cumulative
sum of per-face tile counts and a ``searchsorted``: no sort, no per-tile cap), every pair is
evaluated on the ``tile_size**2`` pixels of its tile, and ``segment_sum`` adds the log terms
into the tiles. Work and memory are ``O(max_pairs * tile_size**2)`` instead of
``O(faces * pixels)``. The pair kernel has a hand-written JVP (reverse mode by transposition)
whose residuals are a few arrays of that size, so the gradient's memory is of the same order:
value and gradient of the default hand (8224 faces, float32) take about 115 MB of XLA
temporaries at 64 to 256 px, where the dense formula needs 1.9 GB at 64 px and 7.5 GB at 128 px.
Several images (a batch of meshes, several views) are rendered one after the other
(``lax.map``), so memory does not grow with their number. The result equals the dense formula
up to the dropped ``< 2e-9`` tails. If a frame needs more pairs than ``max_pairs`` (a mesh very
close to the camera, a huge ``sigma``), the call raises (``eqx.error_if``) instead of returning
a silhouette with faces missing; :func:`silhouette_pairs_needed` tells how many a frame needs.

**Bias.** Thresholded at 1/2, the soft silhouette is slightly dilated: a pixel just outside the
outline collects ``D`` from every nearby face. Against the rasterizer's mask at 128 px (WebXR
hand, 3 views) the IoU is about 0.87 at ``sigma = 0.5``, 0.95 to 0.97 at 0.05 and >= 0.98 at
0.01; fit a soft silhouette to a hard mask at a small final ``sigma`` (or compare soft to soft).

:func:`dense_soft_silhouette` evaluates all (pixel, face) pairs at once: the reference, and the
benchmark's peer; its memory is ``O(faces * pixels)``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ._checks import array_module, check_finite, error_if
from ._numbers import is_integer
from .camera import Camera, stack_views
from .compilation_cache import cacheable_jit, on_device

__all__ = [
    "soft_silhouette",
    "silhouette_jacobian",
    "dense_soft_silhouette",
    "silhouette_loss",
    "silhouette_pairs_needed",
]

# Bounding boxes are dilated until D = sigmoid(-d^2 / sigma) < sigmoid(-_CUTOFF) ~ e^-20.
_CUTOFF = 20.0

DEFAULT_SIGMA = 0.5  # [px^2]
DEFAULT_TILE_SIZE = 4  # [px] fastest of 4, 8, 16 for the default hand at 128 and 256 px on CPU
_TRACED_SIGMA_BOUND = 4.0  # [px^2] the default max_pairs assumes this when sigma is traced
_JACOBIAN_CHUNK = 1024  # kept pairs per iteration of `silhouette_jacobian`'s loop


# ----------------------------------------------------------------------------------------------
# Input handling (trace-time checks, camera stacking, the image size).


def _image_size(camera: Camera, size) -> tuple[int, int]:
    if size is None:
        return camera.height, camera.width
    if is_integer(size):
        hw = (int(size), int(size))
    else:
        try:
            hw = tuple(size)
        except TypeError:
            raise ValueError(f"size must be None, an int or (height, width), got {size!r}") from None
        if len(hw) != 2 or not all(is_integer(s) for s in hw):
            raise ValueError(f"size must be None, an int or (height, width) integers, got {size!r}")
        hw = (int(hw[0]), int(hw[1]))
    if hw[0] <= 0 or hw[1] <= 0:
        raise ValueError(f"size must be positive (height, width) [px], got {hw} (zero-size image)")
    return hw


def _check_sigma(sigma):
    if isinstance(sigma, (int, float, np.floating, np.integer)):
        if not (float(sigma) > 0 and math.isfinite(float(sigma))):
            raise ValueError(f"sigma must be positive and finite [px^2], got {sigma}")
        return sigma
    sigma = jnp.asarray(sigma)
    if sigma.shape != ():
        raise ValueError(f"sigma must be a scalar [px^2], got shape {sigma.shape}")
    if not isinstance(sigma, jax.core.Tracer):
        if not (float(sigma) > 0 and math.isfinite(float(sigma))):
            raise ValueError(f"sigma must be positive and finite [px^2], got {float(sigma)}")
        return sigma
    return error_if(sigma, ~(sigma > 0) | ~jnp.isfinite(sigma), "sigma must be positive and finite [px^2]")


def _check_mesh(vertices, faces):
    vertices = jnp.asarray(vertices)
    if vertices.ndim < 2 or vertices.shape[-1] != 3 or vertices.shape[-2] == 0:
        raise ValueError(f"vertices must have shape (*batch, V, 3) with V >= 1, got {vertices.shape}")
    if not jnp.issubdtype(vertices.dtype, jnp.floating):
        vertices = vertices.astype(float)
    vertices = check_finite("vertices", vertices)  # a NaN vertex would silently drop its faces
    if isinstance(faces, jax.core.Tracer):
        if faces.ndim != 2 or faces.shape[-1] != 3 or not jnp.issubdtype(faces.dtype, jnp.integer):
            raise ValueError(f"faces must be an (F, 3) integer array, got {faces.shape} {faces.dtype}")
        return vertices, faces
    faces_np = np.asarray(faces)
    if faces_np.ndim != 2 or faces_np.shape[-1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {faces_np.shape}")
    if faces_np.size and not np.issubdtype(faces_np.dtype, np.integer):
        raise ValueError(f"faces must hold integer vertex indices, got dtype {faces_np.dtype}")
    n_vertices = vertices.shape[-2]
    if faces_np.size and (faces_np.min() < 0 or faces_np.max() >= n_vertices):
        raise ValueError(f"faces index vertices out of range [0, {n_vertices}): min {faces_np.min()}, max {faces_np.max()}")
    return vertices, on_device(faces_np.astype(np.int32))


def _checked_views(camera) -> tuple[Camera, bool]:
    """`stack_views` of `camera`, its leaves checked to be finite (under jit too: a NaN camera, say
    from a step of a camera fit, gave a silhouette partly NaN and partly empty)."""
    cams, single = stack_views(camera, "camera")
    leaves = (check_finite("camera.intrinsics", cams.intrinsics), check_finite("camera.world_to_camera", cams.world_to_camera))
    return eqx.tree_at(lambda c: (c.intrinsics, c.world_to_camera), cams, leaves), single


def _scaled_intrinsics(camera: Camera, height: int, width: int) -> Array:
    """Intrinsics for rendering ``camera``'s field of view at ``(height, width)`` pixels."""
    sx, sy = width / camera.width, height / camera.height
    scale = jnp.asarray([sx, sy, sx, sy], dtype=camera.intrinsics.dtype)
    return camera.intrinsics * scale


# ----------------------------------------------------------------------------------------------
# The per-face geometry and the per-pixel kernel, shared by the tiled and the dense versions.


def _project_faces(vertices, faces, intrinsics, world_to_camera, near, far):
    """Projected triangles (F, 3, 2) [px] and a (F,) mask of faces inside the depth range."""
    p = vertices @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
    z = p[:, 2]
    ok = (z > near) & (z < far)
    z_safe = jnp.where(ok, z, 1.0)  # double where: no inf/NaN (nor NaN gradient) behind the camera
    fx, fy, cx, cy = intrinsics[0], intrinsics[1], intrinsics[2], intrinsics[3]
    u = jnp.where(ok, fx * p[:, 0] / z_safe, 0.0) + cx
    v = jnp.where(ok, fy * p[:, 1] / z_safe, 0.0) + cy
    uv = jnp.stack([u, v], axis=-1)
    padding = (faces[:, 0] == faces[:, 1]) & (faces[:, 1] == faces[:, 2])  # (i, i, i): no extent, skipped
    return uv[faces], jnp.all(ok[faces], axis=-1) & ~padding


def _edge_data(tri):
    """Per-face constants of the pixel kernel: tri (..., 3, 2) -> a list of three edges.

    Each edge is ``(ox, oy, ex, ey, inv_len2)`` of shape (...,): its origin, its vector, and
    ``1 / |e|^2`` (0 for a zero-length edge: double ``where``, so no NaN value or gradient).
    """
    edges = []
    for k in range(3):
        o, q = tri[..., k, :], tri[..., (k + 1) % 3, :]
        ex, ey = q[..., 0] - o[..., 0], q[..., 1] - o[..., 1]
        len2 = ex * ex + ey * ey
        nonzero = len2 > 0
        inv_len2 = jnp.where(nonzero, 1.0 / jnp.where(nonzero, len2, 1.0), 0.0)
        edges.append((o[..., 0], o[..., 1], ex, ey, inv_len2))
    return tuple(edges)


def _geometry(px, py, edges):
    """Squared distance to the boundary [px^2], inside flag, and the nearest edge's data.

    **Returns:** ``(d2, inside, best, t, qx, qy)``: ``best`` the index (0, 1, 2) of the nearest
    edge (the first on ties), ``t`` the clamped position of the closest point on it and
    ``(qx, qy)`` the pixel minus that point.
    """
    d2 = best = pos = neg = tb = qxb = qyb = None  # all set by the first of the three edges
    for k, (ox, oy, ex, ey, inv_len2) in enumerate(edges):
        dx, dy = px - ox, py - oy
        cross = ex * dy - ey * dx  # edge function
        t = jnp.clip((dx * ex + dy * ey) * inv_len2, 0.0, 1.0)  # closest point on the segment
        qx, qy = dx - t * ex, dy - t * ey
        q2 = qx * qx + qy * qy
        if d2 is None:
            d2, best, tb, qxb, qyb = q2, jnp.zeros(q2.shape, jnp.int8), t, qx, qy
        else:
            closer = q2 < d2
            best = jnp.where(closer, jnp.int8(k), best)
            tb, qxb, qyb = jnp.where(closer, t, tb), jnp.where(closer, qx, qxb), jnp.where(closer, qy, qyb)
            d2 = jnp.minimum(d2, q2)
        pos = cross > 0 if pos is None else pos & (cross > 0)
        neg = cross < 0 if neg is None else neg & (cross < 0)
    return d2, pos | neg, best, tb, qxb, qyb


def _log_one_minus_d(px, py, edges, sigma):
    """log(1 - D) for pixel centres ``(px, py)`` against triangles given by :func:`_edge_data`.

    All arguments broadcast together (e.g. pixels (P, B*B) against edges (P, 1)); the three edges
    are unrolled so that every intermediate is a plain 2-D array (fast on CPU). Plain autodiff.
    """
    d2, inside = _geometry(px, py, edges)[:2]
    return -jax.nn.softplus(jnp.where(inside, d2, -d2) / sigma)  # log(1 - sigmoid(x)), any x


def _materialise(tree, probe):
    """``tree``, computed once into memory: XLA cannot fuse its producers into the consumers.

    ``optimization_barrier`` does not survive XLA:CPU's pipeline; a ``cond`` on a run-time
    predicate (always true: ``probe`` is finite) does. Without it XLA recomputes the whole
    pixel geometry inside every reduction of the reverse-mode rule (several times the cost).
    """
    keep = jnp.isfinite(probe.reshape(-1)[0])
    return jax.lax.cond(keep, lambda x: x, lambda x: jax.tree_util.tree_map(jnp.zeros_like, x), tree)


def _is_zero(t) -> bool:
    return isinstance(t, jax.custom_derivatives.SymbolicZero)


@jax.custom_jvp
def _log_one_minus_d_fast(px, py, edges, sigma):
    """:func:`_log_one_minus_d` with a hand-written JVP (reverse mode by transposition).

    Autodiff of the clamp / min / where chain is several times slower than the value on CPU.
    The rule uses that the closest point is optimal: with ``q = p - o - t e`` and ``t`` the
    clamped minimiser, ``d(q^2) = 2 q . (dp - do - t de)`` (the ``dt`` term vanishes: ``q . e =
    0`` at an interior ``t``, ``dt = 0`` at a clamped one), so ``1/|e|^2`` has no partial
    derivative of its own as long as it equals ``1/|e|^2`` (as :func:`_edge_data` makes it).
    """
    return _log_one_minus_d(px, py, edges, sigma)


@functools.partial(_log_one_minus_d_fast.defjvp, symbolic_zeros=True)
def _log_one_minus_d_jvp(primals, tangents):
    px, py, edges, sigma = primals
    dpx, dpy, dedges, dsigma = tangents
    # Materialise the geometry and (below) the coefficients once: otherwise XLA re-fuses the
    # whole geometry into each of them, several times the cost of the value on CPU.
    d2, inside, best, t, qx, qy = _materialise(_geometry(px, py, edges), px)
    x = jnp.where(inside, d2, -d2) / sigma
    out = -jax.nn.softplus(x)
    sig = jax.nn.sigmoid(x)
    # d out = coef * d(d2), d(d2) = 2 q . (dp - do - t de) along the nearest edge.
    coef = jnp.where(inside, -2.0, 2.0) * sig / sigma
    cx, cy = coef * qx, coef * qy
    masks = [(best == k).astype(out.dtype) for k in range(3)]
    dsig = sig * x / sigma
    out, cx, cy, t, masks, dsig = _materialise((out, cx, cy, t, masks, dsig), px)
    # Products with float masks fuse into the transposed rule's reductions (cheap; a compare
    # there is not).
    gx, gy = [cx * m for m in masks], [cy * m for m in masks]
    hx, hy = [g * t for g in gx], [g * t for g in gy]
    terms = []
    if not _is_zero(dpx):
        terms.append(cx * dpx)
    if not _is_zero(dpy):
        terms.append(cy * dpy)
    for k, (dox, doy, dex, dey, _) in enumerate(dedges):
        for g, dv in ((gx[k], dox), (gy[k], doy), (hx[k], dex), (hy[k], dey)):
            if not _is_zero(dv):
                terms.append(-g * dv)
    if not _is_zero(dsigma):
        terms.append(dsig * dsigma)
    dout = functools.reduce(jnp.add, terms) if terms else jnp.zeros_like(out)
    return out, jnp.broadcast_to(dout, out.shape).astype(out.dtype)


# ----------------------------------------------------------------------------------------------
# The tiled (bounded-memory) kernel for one mesh and one camera.


def _tile_ranges(tri, valid, sigma, height, width, tile_size):
    """Per-face tile ranges ``(tx0, ty0, nx, ny)`` (int32, (F,)) of the dilated bounding box."""
    radius = jnp.sqrt(_CUTOFF * sigma)
    lo = jnp.min(tri, axis=-2) - radius  # (F, 2) u, v
    hi = jnp.max(tri, axis=-2) + radius
    # Pixel centres j + 0.5 inside [lo, hi]: j in [ceil(lo - 0.5), floor(hi - 0.5)].
    size = jnp.asarray([width, height], dtype=tri.dtype)
    first = jnp.ceil(lo - 0.5)
    last = jnp.floor(hi - 0.5)
    empty = jnp.any((first > last) | (last < 0) | (first > size - 1), axis=-1) | ~valid
    first = jnp.clip(first, 0, size - 1).astype(jnp.int32) // tile_size
    last = jnp.clip(last, 0, size - 1).astype(jnp.int32) // tile_size
    n = jnp.where(empty[:, None], 0, last - first + 1)
    return first[:, 0], first[:, 1], n[:, 0], n[:, 1]


def _pair_list(tri, valid, sigma, height, width, tile_size, max_pairs):
    """The (face, tile) pairs, padded to ``max_pairs``: face (P,), tile (P,), used (P,), total."""
    ntx = -(-width // tile_size)
    tx0, ty0, nx, ny = _tile_ranges(tri, valid, sigma, height, width, tile_size)
    counts = nx * ny
    ends = jnp.cumsum(counts)
    total = ends[-1]
    pair = jnp.arange(max_pairs, dtype=ends.dtype)
    # the face of each pair, #{f : ends[f] <= pair} (searchsorted(ends, pair, "right")), as a
    # histogram of the ends and its running sum: a third of a binary search's time on CPU
    starts_after = jnp.zeros(max_pairs, ends.dtype).at[ends].add(1, mode="drop")
    face = jnp.minimum(jnp.cumsum(starts_after), counts.shape[0] - 1)
    local = pair - (ends[face] - counts[face])
    nx_f = jnp.maximum(nx[face], 1)
    tile = (ty0[face] + local // nx_f) * ntx + tx0[face] + local % nx_f
    used = pair < total
    return face, jnp.where(used, tile, 0), used, total


def _tiled_one(vertices, faces, intrinsics, world_to_camera, sigma, *, height, width, near, far, tile_size, max_pairs):
    tri, valid = _project_faces(vertices, faces, intrinsics, world_to_camera, near, far)
    edges = _edge_data(tri)
    face, tile, used, total = _pair_list(
        jax.lax.stop_gradient(tri), valid, jax.lax.stop_gradient(sigma), height, width, tile_size, max_pairs
    )
    ntx, nty = -(-width // tile_size), -(-height // tile_size)
    n_tiles = ntx * nty
    local = jnp.arange(tile_size * tile_size)
    off_x = (local % tile_size).astype(tri.dtype) + 0.5
    off_y = (local // tile_size).astype(tri.dtype) + 0.5

    def pair_terms(edges_p, tile_p, used_p):
        px = ((tile_p % ntx) * tile_size).astype(tri.dtype)[:, None] + off_x  # (P, B*B)
        py = ((tile_p // ntx) * tile_size).astype(tri.dtype)[:, None] + off_y
        edges_p = jax.tree_util.tree_map(lambda x: x[:, None], edges_p)
        terms = _log_one_minus_d_fast(px, py, edges_p, sigma)
        return jnp.where(used_p[:, None], terms, 0.0)

    edges_p = jax.tree_util.tree_map(lambda x: x[face], edges)
    terms = pair_terms(edges_p, tile, used)
    log_empty = jax.ops.segment_sum(terms, tile, num_segments=n_tiles)  # (T, B*B)
    log_empty = log_empty.reshape(nty, ntx, tile_size, tile_size).transpose(0, 2, 1, 3)
    log_empty = log_empty.reshape(nty * tile_size, ntx * tile_size)[:height, :width]
    return -jnp.expm1(log_empty), total


def _projected_jacobian(vertices, vertex_jacobian, intrinsics, world_to_camera, near, far):
    """Pixel coordinates (V, 2) [px] and their Jacobian (V, 2, P) from world vertices (V, 3) and
    their Jacobian (V, 3, P); zero where a vertex is outside the depth range (its faces drop)."""
    rot, shift = world_to_camera[:3, :3], world_to_camera[:3, 3]
    p = vertices @ rot.T + shift
    # rot @ each vertex's (3, P) block, unrolled: XLA:CPU runs this tiny-contraction einsum ten
    # times slower than the nine multiply-adds
    dp = jnp.stack([sum(rot[i, j] * vertex_jacobian[:, j] for j in range(3)) for i in range(3)], axis=1)
    z = p[:, 2]
    ok = (z > near) & (z < far)
    inv_z = jnp.where(ok, 1.0 / jnp.where(ok, z, 1.0), 0.0)
    f = intrinsics[:2]
    uv = f * p[:, :2] * inv_z[:, None] + intrinsics[2:]
    duv = f[None, :, None] * (dp[:, :2] - p[:, :2, None] * (dp[:, 2:3] * inv_z[:, None, None])) * inv_z[:, None, None]
    return uv, duv


def _truncation_level(weight, rtol, capacity):
    """The smallest weight kept: ``rtol * max``, or a power of 4 of the max above it where more
    than ``capacity`` weights would pass (one reduction per level, no sort)."""
    top = jnp.max(weight)
    n_levels = max(1, math.ceil(-math.log2(rtol) / 2))
    levels = top * jnp.exp2(-2.0 * jnp.arange(n_levels, dtype=weight.dtype))
    levels = levels.at[-1].set(top * rtol)
    counts = jnp.stack([jnp.sum((weight > levels[i]).astype(jnp.int32)) for i in range(n_levels)])
    return jnp.min(jnp.where(counts <= capacity, levels, top))


def _jacobian_one(
    vertices, vertex_jacobian, faces, intrinsics, world_to_camera, sigma, *, height, width, near, far, tile_size, max_pairs,
    rtol, capacity,
):
    """One view of `silhouette_jacobian`: ((H, W), (H, W, P), pairs needed)."""
    tri, valid = _project_faces(vertices, faces, intrinsics, world_to_camera, near, far)
    _, duv = _projected_jacobian(vertices, vertex_jacobian, intrinsics, world_to_camera, near, far)
    face, tile, used, total = _pair_list(tri, valid, sigma, height, width, tile_size, max_pairs)
    ntx, nty = -(-width // tile_size), -(-height // tile_size)
    local = jnp.arange(tile_size * tile_size)
    px = ((tile % ntx) * tile_size).astype(tri.dtype)[:, None] + (local % tile_size).astype(tri.dtype) + 0.5
    py = ((tile // ntx) * tile_size).astype(tri.dtype)[:, None] + (local // tile_size).astype(tri.dtype) + 0.5
    edge_data = _edge_data(tri)
    edges = jax.tree_util.tree_map(lambda x: x[face][:, None], edge_data)
    d2, inside = _geometry(px, py, edges)[:2]
    x = jnp.where(inside, d2, -d2) / sigma
    on = used[:, None]
    log_empty = jax.ops.segment_sum(jnp.where(on, -jax.nn.softplus(x), 0.0), tile, num_segments=ntx * nty)
    image = -jnp.expm1(log_empty)
    # d image = -exp(L) d L, d log(1 - D) = C q . ((1 - t) d(start) + t d(end)) along the nearest
    # edge (see `_log_one_minus_d_jvp`), C = 2 s sigmoid(x) / sigma, s = +1 inside, -1 outside;
    # c below is -exp(L) C.
    # Most pairs matter little (deep inside, exp(L) ~ 0; far outside, sigmoid ~ 0): only those
    # with a term above `rtol` of the largest get the nearest-edge geometry and the corners'
    # Jacobians, in a compacted list of `capacity` pairs.
    c = jnp.where(on, jnp.where(inside, -2.0, 2.0) * jax.nn.sigmoid(x) / sigma, 0.0) * jnp.exp(log_empty)[tile]
    weight = jnp.max(jnp.abs(c) * jnp.sqrt(d2), axis=1)  # |q| = distance to the nearest edge
    keep = weight > jnp.maximum(_truncation_level(weight, rtol, capacity), jnp.finfo(weight.dtype).tiny)
    kept = jnp.cumsum(keep.astype(jnp.int32))
    # The kept pairs, compacted and cut into chunks of `_JACOBIAN_CHUNK`: a loop over as many
    # chunks as hold kept pairs (a traced bound), so the cost follows the pairs that matter, not
    # the static capacity (a coarse stage in a program sized for the finest keeps a tenth).
    chunk = min(_JACOBIAN_CHUNK, capacity)
    n_slots = -(-capacity // chunk) * chunk
    sel = jnp.minimum(jnp.searchsorted(kept, jnp.arange(1, n_slots + 1), side="left"), keep.shape[0] - 1)
    n_sel = jnp.minimum(kept[-1], capacity)
    sel_on = jnp.arange(n_slots) < n_sel
    p_count = vertex_jacobian.shape[-1]

    def add_chunk(i, d_tiles):
        sel_i = jax.lax.dynamic_slice_in_dim(sel, i * chunk, chunk)
        on_i = jax.lax.dynamic_slice_in_dim(sel_on, i * chunk, chunk)
        face_s, tile_s = face[sel_i], tile[sel_i]
        edges_s = jax.tree_util.tree_map(lambda x: x[face_s][:, None], edge_data)
        _, _, best, t, qx, qy = _geometry(px[sel_i], py[sel_i], edges_s)
        c_s = jnp.where(on_i[:, None], c[sel_i], 0.0)
        corner_jac = duv[faces[face_s]]  # (chunk, 3 corners, 2, P)
        contrib = jnp.zeros(best.shape + (p_count,), duv.dtype)
        for k in range(3):  # corner k: the start (1 - t) or the end (t) of the nearest edge
            w = c_s * (jnp.where(best == k, 1.0 - t, 0.0) + jnp.where(best == (k - 1) % 3, t, 0.0))
            contrib = contrib + (w * qx)[..., None] * corner_jac[:, None, k, 0] + (w * qy)[..., None] * corner_jac[:, None, k, 1]
        return d_tiles.at[tile_s].add(contrib)

    d_tiles = jnp.zeros((ntx * nty, tile_size * tile_size, p_count), duv.dtype)
    d_image = jax.lax.fori_loop(0, (n_sel + chunk - 1) // chunk, add_chunk, d_tiles)

    def to_image(a):
        a = a.reshape((nty, ntx, tile_size, tile_size) + a.shape[2:])
        a = jnp.moveaxis(a, 2, 1).reshape((nty * tile_size, ntx * tile_size) + a.shape[4:])
        return a[:height, :width]

    return to_image(image), to_image(d_image), total


def _dense_one(vertices, faces, intrinsics, world_to_camera, sigma, *, height, width, near, far, fast=True):
    tri, valid = _project_faces(vertices, faces, intrinsics, world_to_camera, near, far)
    edges = jax.tree_util.tree_map(lambda x: x[None], _edge_data(tri))  # (1, F)
    jj, ii = jnp.meshgrid(jnp.arange(width), jnp.arange(height))
    px = (jj.reshape(-1) + 0.5).astype(tri.dtype)[:, None]  # (H*W, 1)
    py = (ii.reshape(-1) + 0.5).astype(tri.dtype)[:, None]
    terms = (_log_one_minus_d_fast if fast else _log_one_minus_d)(px, py, edges, sigma)  # (H*W, F)
    log_empty = jnp.sum(jnp.where(valid[None], terms, 0.0), axis=-1)
    return -jnp.expm1(log_empty).reshape(height, width)


def _default_max_pairs(n_faces: int, height: int, width: int, tile_size: int, sigma) -> int:
    """1.5 x the tiles a face of 2 px overlaps once dilated (``(1 + (2 r + 2) / B)^2``), + 2 T."""
    if isinstance(sigma, jax.core.Tracer):
        sigma = _TRACED_SIGMA_BOUND
    radius = math.sqrt(_CUTOFF * float(sigma))
    n_tiles = -(-height // tile_size) * -(-width // tile_size)
    per_face = 1.5 * (1.0 + (2.0 * radius + 2.0) / tile_size) ** 2
    return int(min(n_faces * n_tiles, math.ceil(n_faces * per_face) + 2 * n_tiles))


def _render(kernel, vertices, faces, cams, single, height, width, sigma):
    """Map ``kernel(vertices (V,3), faces, intrinsics, w2c, sigma)`` over the batch and views."""
    intr = _scaled_intrinsics(cams, height, width)
    cam_batch = cams.batch_shape
    intr = intr.reshape(-1, 4)
    w2c = cams.world_to_camera.reshape(-1, 4, 4)
    batch = vertices.shape[:-2]
    verts = vertices.reshape((-1,) + vertices.shape[-2:])
    dtype = jnp.result_type(verts.dtype, intr.dtype)
    verts, intr, w2c = verts.astype(dtype), intr.astype(dtype), w2c.astype(dtype)
    n_mesh, n_view = verts.shape[0], intr.shape[0]
    if n_mesh * n_view == 1:
        out = jax.tree_util.tree_map(lambda x: x[None, None], kernel(verts[0], faces, intr[0], w2c[0], sigma))
    else:
        # One image at a time (a scan, not a vmap): memory stays that of one image, and XLA:CPU
        # runs each image's kernels at full width anyway.
        def one(k):
            return kernel(verts[k // n_view], faces, intr[k % n_view], w2c[k % n_view], sigma)

        out = jax.lax.map(one, jnp.arange(n_mesh * n_view))
        out = jax.tree_util.tree_map(lambda x: x.reshape((n_mesh, n_view) + x.shape[1:]), out)
    view_shape = () if single else cam_batch
    reshape = lambda x: x.reshape(batch + view_shape + x.shape[2:])  # noqa: E731
    return jax.tree_util.tree_map(reshape, out)


@cacheable_jit
def _tiled(vertices, faces, cams, single, height, width, sigma, tile_size, max_pairs):
    if faces.shape[0] == 0:
        return _render(lambda *a: jnp.zeros((height, width)), vertices, faces, cams, single, height, width, sigma)
    kernel = lambda v, f, i, w, s: _tiled_one(  # noqa: E731
        v, f, i, w, s, height=height, width=width, near=cams.near, far=cams.far, tile_size=tile_size,
        max_pairs=max_pairs,
    )
    out, total = _render(kernel, vertices, faces, cams, single, height, width, sigma)
    return error_if(
        out,
        jnp.any(total > max_pairs),
        "soft_silhouette: the frame needs more (face, tile) pairs than max_pairs; pass a larger "
        "max_pairs (see silhouette_pairs_needed), a larger tile_size or a smaller sigma",
    )


@cacheable_jit
def _dense(vertices, faces, cams, single, height, width, sigma, fast=True):
    if faces.shape[0] == 0:
        return _render(lambda *a: jnp.zeros((height, width)), vertices, faces, cams, single, height, width, sigma)
    kernel = lambda v, f, i, w, s: _dense_one(  # noqa: E731
        v, f, i, w, s, height=height, width=width, near=cams.near, far=cams.far, fast=fast
    )
    return _render(kernel, vertices, faces, cams, single, height, width, sigma)


# ----------------------------------------------------------------------------------------------
# Public API.

def _tiling(faces, camera, size, sigma, tile_size, max_pairs):
    """The checked cameras, image size, tile size and pair capacity of a tiled silhouette."""
    if not is_integer(tile_size) or tile_size < 1:
        raise ValueError(f"tile_size must be a positive integer [px], got {tile_size!r}")
    cams, single = _checked_views(camera)
    height, width = _image_size(cams, size)
    tile_size = int(min(tile_size, max(height, width)))
    if max_pairs is None:
        max_pairs = _default_max_pairs(max(faces.shape[0], 1), height, width, tile_size, sigma)
    if not is_integer(max_pairs) or max_pairs < 1:
        raise ValueError(f"max_pairs must be a positive integer, got {max_pairs!r}")
    return cams, single, height, width, tile_size, int(max_pairs)



def soft_silhouette(
    vertices: Float[ArrayLike, "*batch V 3"],
    faces: Int[ArrayLike, "F 3"],
    camera: Camera | Sequence[Camera],
    size: int | tuple[int, int] | None = None,
    sigma: float | Float[ArrayLike, ""] = DEFAULT_SIGMA,
    *,
    tile_size: int = DEFAULT_TILE_SIZE,
    max_pairs: int | None = None,
) -> Float[Array, "*batch *views H W"]:
    """Differentiable soft silhouette of a triangle mesh, tiled for bounded memory.

    ``1 - prod_f (1 - sigmoid(s d^2 / sigma))`` per pixel (see the module docstring for the
    formula, the conventions and how the tiling bounds memory). Differentiable (reverse and
    forward mode) in ``vertices``, the camera's leaves and ``sigma``; works under ``jit``/``vmap``.

    **Arguments:**

    - ``vertices``: (*batch, V, 3) world positions [m].
    - ``faces``: (F, 3) integer vertex indices (winding does not matter).
    - ``camera``: a :class:`jaxhand.Camera`; a Camera batched over views (leaves
      (*views, 4) and (*views, 4, 4)); or a list of unbatched Cameras of one size (stacked).
    - ``size``: ``(height, width)`` [px] or an int for a square image; default the camera's own.
      Another size renders the same field of view (intrinsics scaled by ``size / camera size``),
      e.g. for a coarse-to-fine schedule.
    - ``sigma``: sharpness [px^2, squared pixels of the rendered image], > 0; a Python float or a
      (traced) scalar. Default 0.5.
    - ``tile_size``: tile edge [px] (static).
    - ``max_pairs``: static capacity of the (face, tile) pair list. The default,
      ``1.5 F (1 + (2 sqrt(20 sigma) + 2) / tile_size)^2 + 2 tiles``, fits meshes whose faces
      span up to ~2 px, like the default hand seen whole at 32 to 256 px (with 1.5x to 2x
      room); a traced ``sigma`` is assumed <= 4 px^2 for it. A frame that needs more raises at
      run time (``eqx.error_if``); for close-ups, coarse meshes or a traced sigma schedule,
      pass ``max_pairs`` from :func:`silhouette_pairs_needed` (times a margin for motion).
      Run time is proportional to it.

    **Returns:** (*batch, H, W) for a single camera, (*batch, *views, H, W) for several; values in
    [0, 1], row 0 at the top of the image. Faces with a vertex outside ``(near, far)`` are dropped.
    The dtype is that of ``vertices`` and the camera's leaves, promoted together.

    **Example** (a fit against rasterized masks from three views)::

        from jaxhand import render
        from jaxhand.silhouette import silhouette_loss, silhouette_pairs_needed

        cams = jaxhand.default_views(v0, n=3, width=128, height=128)
        with render.Renderer(128, 128) as r:
            target = r.render(v_true, faces, cams, outputs=("mask",)).mask  # (3, 128, 128)
        pairs = 2 * silhouette_pairs_needed(v0, faces, cams, sigma=4.0)

        @jax.jit
        def loss(theta, sigma):
            v = hand.posed_vertices(theta)
            pred = jaxhand.soft_silhouette(v, faces, cams, sigma=sigma, max_pairs=pairs)
            return silhouette_loss(pred, target).sum()  # (3,) -> ()

        value, grad = jax.value_and_grad(loss)(theta, 4.0)  # then lower sigma toward 0.05
    """
    vertices, faces = _check_mesh(vertices, faces)
    sigma = _check_sigma(sigma)
    cams, single, height, width, tile_size, max_pairs = _tiling(faces, camera, size, sigma, tile_size, max_pairs)
    out = _tiled(vertices, faces, cams, single, height, width, sigma, tile_size, int(max_pairs))
    return out.astype(vertices.dtype) if faces.shape[0] == 0 else out


def dense_soft_silhouette(
    vertices: Float[ArrayLike, "*batch V 3"],
    faces: Int[ArrayLike, "F 3"],
    camera: Camera | Sequence[Camera],
    size: int | tuple[int, int] | None = None,
    sigma: float | Float[ArrayLike, ""] = DEFAULT_SIGMA,
) -> Float[Array, "*batch *views H W"]:
    """The same soft silhouette as :func:`soft_silhouette`, all (pixel, face) pairs at once.

    The reference formulation (no culling, no tiling): memory ``O(H W F)`` per image, so use it
    for small meshes and images only. Arguments and returns as :func:`soft_silhouette`.
    """
    vertices, faces = _check_mesh(vertices, faces)
    sigma = _check_sigma(sigma)
    cams, single = _checked_views(camera)
    height, width = _image_size(cams, size)
    out = _dense(vertices, faces, cams, single, height, width, sigma)
    return out.astype(vertices.dtype) if faces.shape[0] == 0 else out


@cacheable_jit
def _jacobian(vertices, vertex_jacobian, faces, cams, height, width, sigma, tile_size, max_pairs, rtol, capacity):
    def one(k):
        return _jacobian_one(
            vertices, vertex_jacobian, faces, intr[k], w2c[k], sigma, height=height, width=width, near=cams.near,
            far=cams.far, tile_size=tile_size, max_pairs=max_pairs, rtol=rtol, capacity=capacity,
        )

    intr = _scaled_intrinsics(cams, height, width).reshape(-1, 4).astype(vertices.dtype)
    w2c = cams.world_to_camera.reshape(-1, 4, 4).astype(vertices.dtype)
    image, d_image, total = jax.lax.map(one, jnp.arange(intr.shape[0]))
    image = error_if(
        image,
        jnp.any(total > max_pairs),
        "silhouette_jacobian: the frame needs more (face, tile) pairs than max_pairs; pass a larger max_pairs "
        "(see silhouette_pairs_needed)",
    )
    return image, d_image


def silhouette_jacobian(
    vertices: Float[ArrayLike, "V 3"],
    vertex_jacobian: Float[ArrayLike, "V 3 P"],
    faces: Int[ArrayLike, "F 3"],
    camera: Camera | Sequence[Camera],
    size: int | tuple[int, int] | None = None,
    sigma: float | Float[ArrayLike, ""] = DEFAULT_SIGMA,
    *,
    tile_size: int = DEFAULT_TILE_SIZE,
    max_pairs: int | None = None,
    rtol: float = 1e-3,
    max_active: int | None = None,
) -> tuple[Float[Array, "*views H W"], Float[Array, "*views H W P"]]:
    """The soft silhouette and its Jacobian with respect to P parameters of the vertices.

    The same image as :func:`soft_silhouette` (one mesh) and ``d image / d params`` given
    ``d vertices / d params``, in one pass over the (face, tile) pairs: each pair's pixels
    weigh the six projected corner coordinates of its face (only the nearest edge moves a
    pixel's distance), and those weights meet the corners' projected Jacobian. That is the
    forward-mode Jacobian of :func:`soft_silhouette` without one pass per parameter (a
    Gauss-Newton fit needs it every step).

    **Arguments:**

    - ``vertices``: (V, 3) world positions [m] (one mesh).
    - ``vertex_jacobian``: (V, 3, P) their derivatives with respect to P parameters (e.g.
      ``jax.jacfwd(hand.posed_vertices)(theta)``) [m per parameter unit].
    - ``faces``, ``camera``, ``size``, ``sigma``, ``tile_size``, ``max_pairs``: as
      :func:`soft_silhouette` (``sigma`` a Python float, static, or a scalar array, traced:
      then pass ``max_pairs``).

    **Returns:** ``(image, jacobian)``: (*views, H, W) and (*views, H, W, P) [per parameter
    unit], in the dtype of the vertices and the camera promoted together. The kept pairs are
    summed in a loop whose length follows them (a traced bound), so the outputs can be
    differentiated in forward mode only (the image's reverse mode: `soft_silhouette`).
    """
    vertices, faces = _check_mesh(vertices, faces)
    if vertices.ndim != 2:
        raise ValueError(f"vertices must have shape (V, 3) (one mesh), got {vertices.shape}")
    vertex_jacobian = jnp.asarray(vertex_jacobian)
    if vertex_jacobian.ndim != 3 or vertex_jacobian.shape[:2] != vertices.shape:
        raise ValueError(f"vertex_jacobian must have shape (V, 3, P) = {vertices.shape} + (P,), got {vertex_jacobian.shape}")
    sigma = _check_sigma(sigma)
    if not isinstance(sigma, (int, float, np.floating, np.integer)):
        sigma = sigma.astype(vertices.dtype)  # traced: one program for every sigma
    else:
        sigma = float(sigma)
    cams, single, height, width, tile_size, max_pairs = _tiling(faces, camera, size, sigma, tile_size, max_pairs)
    dtype = jnp.result_type(vertices.dtype, vertex_jacobian.dtype, cams.intrinsics.dtype)
    if not (isinstance(rtol, (int, float)) and 0 < rtol < 1):
        raise ValueError(f"rtol must be a float in (0, 1), got {rtol!r}")
    if max_active is None:
        max_active = max(1, int(max_pairs) // 2)
    if not is_integer(max_active) or max_active < 1:
        raise ValueError(f"max_active must be a positive integer, got {max_active!r}")
    image, d_image = _jacobian(
        vertices.astype(dtype), vertex_jacobian.astype(dtype), faces, cams, height, width, sigma, tile_size, int(max_pairs),
        float(rtol), int(max_active),
    )
    return (image[0], d_image[0]) if single else (image, d_image)


@cacheable_jit
def _pairs_needed(vertices, faces, cams, single, height, width, sigma, tile_size):
    def kernel(v, f, i, w, s):
        tri, valid = _project_faces(v, f, i, w, cams.near, cams.far)
        _, _, nx, ny = _tile_ranges(tri, valid, s, height, width, tile_size)
        return jnp.sum(nx * ny)

    return _render(kernel, vertices, faces, cams, single, height, width, sigma)


def silhouette_pairs_needed(
    vertices: Float[ArrayLike, "*batch V 3"],
    faces: Int[ArrayLike, "F 3"],
    camera: Camera | Sequence[Camera],
    size: int | tuple[int, int] | None = None,
    sigma: float = DEFAULT_SIGMA,
    *,
    tile_size: int = DEFAULT_TILE_SIZE,
) -> int:
    """The ``max_pairs`` that :func:`soft_silhouette` needs for these frames (eager, not jittable).

    **Returns:** the largest number of (face, tile) pairs over the batch and the views (an int);
    pass at least this (with a margin for motion) as ``max_pairs``.
    """
    vertices, faces = _check_mesh(vertices, faces)
    sigma = _check_sigma(sigma)
    cams, single = _checked_views(camera)
    height, width = _image_size(cams, size)
    tile_size = int(min(tile_size, max(height, width)))
    if faces.shape[0] == 0:
        return 0

    totals = _pairs_needed(vertices, faces, cams, single, height, width, sigma, tile_size)
    return int(np.max(np.asarray(totals)))


def _check_target(target):
    """``target`` (a JAX array) checked to hold real values in [0, 1] (to 1e-6: an interpolated
    mask's rounding): a ``ValueError`` for host data, checked with NumPy, ``eqx.error_if`` under
    jit (and on an accelerator). A 0..255 mask, or one with NaN, gave a loss of another scale,
    or NaN, silently."""
    if target.dtype != jnp.bool_ and not (jnp.issubdtype(target.dtype, jnp.integer) or jnp.issubdtype(target.dtype, jnp.floating)):
        raise ValueError(f"target: expected bool or real masks, got dtype {target.dtype}")
    if array_module(target) is np:
        host = np.asarray(target)
        if host.size and not np.all((host >= -1e-6) & (host <= 1 + 1e-6)):  # NaN fails too
            raise ValueError(
                f"target: expected mask values in [0, 1] (or bool), got min {np.nanmin(host):g}, max {np.nanmax(host):g}"
                f"{' and NaN' if np.isnan(host).any() else ''}"
            )
        return target
    if target.dtype == jnp.bool_:
        return target
    outside = ~jnp.all((target >= -1e-6) & (target <= 1 + 1e-6))  # NaN too
    return error_if(target, outside, "target: expected mask values in [0, 1] (or bool), got NaN or a value outside")


def silhouette_loss(
    pred: Float[ArrayLike, "*batch H W"],
    target: Float[ArrayLike, "*batch H W"],
    *,
    kind: str = "mse",
) -> Float[Array, " *batch"]:
    """A differentiable mismatch between soft silhouettes and target masks, per image.

    **Arguments:**

    - ``pred``: (*batch, H, W) predicted silhouettes in [0, 1] (e.g. :func:`soft_silhouette`).
    - ``target``: (*batch, H, W) target masks (bool or float in [0, 1]; NaN or a value outside,
      such as a 0..255 image, is refused: ``ValueError``, or at run time under ``jit``); leading
      axes broadcast against ``pred``'s, the image size must match.
    - ``kind``: ``"mse"``: mean over pixels of ``(pred - target)^2``; ``"iou"``: the soft IoU
      loss ``1 - sum(p t) / sum(p + t - p t)`` (0 when both images are empty; NaN-safe).

    **Returns:** (*batch,) one loss per image (sum or average them for several views).
    """
    pred = jnp.asarray(pred)
    target = jnp.asarray(target)
    if pred.ndim < 2 or target.ndim < 2:
        raise ValueError(f"pred and target must be (*batch, H, W) images, got {pred.shape} and {target.shape}")
    if pred.shape[-2:] != target.shape[-2:]:
        raise ValueError(f"target mask of the wrong size: pred is {pred.shape[-2:]} (H, W), target {target.shape[-2:]}")
    try:
        np.broadcast_shapes(pred.shape, target.shape)
    except ValueError:
        raise ValueError(f"pred {pred.shape} and target {target.shape} batch axes do not broadcast") from None
    if not jnp.issubdtype(pred.dtype, jnp.floating):
        pred = pred.astype(float)
    target = _check_target(target).astype(pred.dtype)
    if kind == "mse":
        return jnp.mean(jnp.square(pred - target), axis=(-2, -1))
    if kind == "iou":
        inter = jnp.sum(pred * target, axis=(-2, -1))
        union = jnp.sum(pred + target - pred * target, axis=(-2, -1))
        nonempty = union > 0
        return jnp.where(nonempty, 1.0 - inter / jnp.where(nonempty, union, 1.0), 0.0)
    raise ValueError(f"kind must be 'mse' or 'iou', got {kind!r}")
