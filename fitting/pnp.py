"""Perspective-n-point: a rigid pose from 2-D pixels of known, nearly planar 3-D points.

`fit_pose` with ``root="estimate"`` and 2-D keypoints starts the hand's rigid transform from
the palm keypoints (wrist, thumb CMC, finger CMCs and MCPs), which lie close to one plane. A
general DLT needs non-coplanar points and is ill-conditioned here, so `solve_pnp` follows
the planar route:

1. fit the points' plane (weighted PCA) and their 2-D coordinates in it;
2. the plane-to-image map to first order at the plane's centre (a weighted affine fit from 4
   or more points: over a palm's few centimetres a full homography's perspective terms are
   not determined, see `_first_order_map`);
3. the two rotations consistent with that first-order map, in closed form (IPPE: Collins and Bartoli 2014, "Infinitesimal Plane-Based Pose
   Estimation", IJCV 109): a planar target seen under weak perspective has a two-fold
   ambiguity (the plane tilted one way or the other), and both candidates are kept;
4. each candidate's translation by linear least squares, then a few Gauss-Newton steps of
   the reprojection error [px] over all six degrees of freedom, with the points' true 3-D
   positions (the plane was only a device for the start);
5. the candidate with the smaller reprojection error wins (both errors are returned, so a
   caller can see when the two are close).

Pure JAX, batched over any leading axes, differentiable (the start is not meant to be
differentiated; `fit_pose` stops gradients there). Agreement with OpenCV's ``solvePnP`` is
tested where OpenCV is installed; it is not a dependency.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .rigid import hat, so3_exp

__all__ = ["solve_pnp", "reprojection_rms"]


def _normalised(p: Float[ArrayLike, "*batch n 3"], intrinsics: Float[ArrayLike, "*batch 4"]):
    fx, fy, cx, cy = (intrinsics[..., i, None] for i in range(4))
    return jnp.stack([(p[..., 0] - cx) / fx, (p[..., 1] - cy) / fy], axis=-1)


def _inv2(a):
    """Inverses of 2x2 matrices (*batch, 2, 2), written out."""
    det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    adj = jnp.stack([jnp.stack([a[..., 1, 1], -a[..., 0, 1]], -1), jnp.stack([-a[..., 1, 0], a[..., 0, 0]], -1)], -2)
    return adj / det[..., None, None]


def _spd_solve(a, b):
    """``a⁻¹ b`` for symmetric positive definite `a` (*batch, n, n), b (*batch, n)."""
    return jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(a), True), b[..., None])[..., 0]


def _first_order_map(xy, m, w):
    """The plane-to-image map to first order at the plane's (weighted) centre, as a homography
    ``[[J, v], [0, 0, 1]]`` (*batch, 3, 3): the weighted affine fit ``m ≈ J xy + v``.

    A palm spans a few centimetres at tens of centimetres: the homography's perspective terms
    are then poorly determined by a handful of not quite coplanar points (a full DLT fits
    them to the out-of-plane scatter and tilts J by tens of degrees), while IPPE needs only the
    first-order map at the centre, which the affine fit determines well."""
    dtype = xy.dtype
    ws = w / jnp.maximum(jnp.sum(w, -1, keepdims=True), jnp.finfo(dtype).tiny)
    mu_x = jnp.sum(ws[..., None] * xy, -2)
    mu_m = jnp.sum(ws[..., None] * m, -2)
    dx = xy - mu_x[..., None, :]
    dm = m - mu_m[..., None, :]
    sxx = jnp.einsum("...n,...ni,...nj->...ij", ws, dx, dx)
    smx = jnp.einsum("...n,...ni,...nj->...ij", ws, dm, dx)
    sxx = sxx + 1e-12 * jnp.trace(sxx, axis1=-2, axis2=-1)[..., None, None] * jnp.eye(2, dtype=dtype)
    jac = smx @ _inv2(sxx)
    v = mu_m - jnp.einsum("...ij,...j->...i", jac, mu_x)
    top = jnp.concatenate([jac, v[..., :, None]], -1)
    bottom = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], dtype), top.shape[:-2] + (1, 3))
    return jnp.concatenate([top, bottom], -2)


def _ippe_rotations(h):
    """The two plane-to-camera rotations (*batch, 2, 3, 3) of IPPE at the plane origin, from
    the first-order map ``h = [[J, v], [0, 0, 1]]`` (normalised image coordinates)."""
    v = h[..., :2, 2] / h[..., 2:3, 2]
    jac = (h[..., :2, :2] - v[..., :, None] * h[..., 2:3, :2]) / h[..., 2:3, 2:3]
    dtype = h.dtype
    # Rv: the rotation that takes e_z onto the unit ray d through v (finite for every v:
    # d_z > 0), written out from I + [a]x + [a]x^2 / (1 + d_z), a = e_z x d
    d = jnp.concatenate([v, jnp.ones_like(v[..., :1])], -1)
    d = d / jnp.sqrt(jnp.sum(d * d, -1, keepdims=True))
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    k = 1.0 / (1.0 + dz)
    rv = jnp.stack(
        [jnp.stack([1 - k * dx * dx, -k * dx * dy, dx], -1), jnp.stack([-k * dx * dy, 1 - k * dy * dy, dy], -1), jnp.stack([-dx, -dy, dz], -1)], -2
    )
    b = rv[..., :2, :2] - v[..., :, None] * rv[..., 2:3, :2]  # ([I | -v] Rv)[:, :2]
    amat = _inv2(b) @ jac
    # the largest singular value of the 2x2 A (1 / depth), then its top-left 2x2 of a rotation
    ata = amat @ jnp.swapaxes(amat, -1, -2)
    tr, det = ata[..., 0, 0] + ata[..., 1, 1], ata[..., 0, 0] * ata[..., 1, 1] - ata[..., 0, 1] ** 2
    gamma = jnp.sqrt(jnp.maximum(0.5 * (tr + jnp.sqrt(jnp.maximum(tr * tr - 4.0 * det, 0.0))), jnp.finfo(dtype).tiny))
    r2 = amat / gamma[..., None, None]
    b0 = jnp.sqrt(jnp.maximum(1.0 - r2[..., 0, 0] ** 2 - r2[..., 1, 0] ** 2, 0.0))
    b1 = jnp.sqrt(jnp.maximum(1.0 - r2[..., 0, 1] ** 2 - r2[..., 1, 1] ** 2, 0.0))
    dot = r2[..., 0, 0] * r2[..., 0, 1] + r2[..., 1, 0] * r2[..., 1, 1]
    b1 = jnp.where(dot > 0, -b1, b1)
    sign = jnp.asarray([1.0, -1.0], dtype)  # the two candidates
    c0 = jnp.stack(jnp.broadcast_arrays(r2[..., None, 0, 0], r2[..., None, 1, 0], sign * b0[..., None]), -1)
    c1 = jnp.stack(jnp.broadcast_arrays(r2[..., None, 0, 1], r2[..., None, 1, 1], sign * b1[..., None]), -1)
    rot = jnp.stack([c0, c1, jnp.cross(c0, c1)], -1)  # (*batch, 2, 3, 3), columns
    return rv[..., None, :, :] @ rot


def _translation(rot, p, m, w):
    """Least-squares t with ``[m; 1] × (R p + t) = 0`` for every weighted point."""
    mh = jnp.concatenate([m, jnp.ones_like(m[..., :1])], -1)
    k = hat(mh)  # (*b, n, 3, 3)
    rp = jnp.einsum("...ij,...nj->...ni", rot, p)
    rhs = -jnp.einsum("...nij,...nj->...ni", k, rp)
    ktk = jnp.einsum("...n,...nki,...nkj->...ij", w, k, k)
    ktb = jnp.einsum("...n,...nki,...nk->...i", w, k, rhs)
    eye = jnp.eye(3, dtype=p.dtype)
    return _spd_solve(ktk + 1e-12 * jnp.trace(ktk, axis1=-2, axis2=-1)[..., None, None] * eye + 1e-30 * eye, ktb)


def _project(rot, t, p, intrinsics):
    x = jnp.einsum("...ij,...nj->...ni", rot, p) + t[..., None, :]
    z = x[..., 2]
    zs = jnp.where(jnp.abs(z) > 1e-9, z, 1e-9)
    fx, fy, cx, cy = (intrinsics[..., i, None] for i in range(4))
    uv = jnp.stack([fx * x[..., 0] / zs + cx, fy * x[..., 1] / zs + cy], -1)
    return uv, x, zs


def reprojection_rms(rot, t, points, pixels, weights, intrinsics) -> Float[Array, " *batch"]:
    """Weighted RMS reprojection error [px] of ``R p + t``; inf when a weighted point lies
    behind the camera."""
    uv, _, z = _project(rot, t, points, intrinsics)
    e2 = jnp.sum((uv - pixels) ** 2, -1)
    wsum = jnp.maximum(jnp.sum(weights, -1), jnp.finfo(points.dtype).tiny)
    rms = jnp.sqrt(jnp.sum(weights * e2, -1) / wsum)
    behind = jnp.any((weights > 0) & (z <= 0), axis=-1)
    return jnp.where(behind, jnp.inf, rms)


def _refine(rot, t, p, uv_obs, w, intrinsics, steps):
    """Gauss-Newton (lightly damped) on the reprojection error over (ω, t), analytic Jacobian."""
    dtype = p.dtype
    fx, fy = intrinsics[..., 0, None], intrinsics[..., 1, None]

    def body(_, state):
        rot, t = state
        uv, x, z = _project(rot, t, p, intrinsics)
        r = (uv - uv_obs) * jnp.sqrt(w)[..., None]
        zero = jnp.zeros_like(z)
        dpi = jnp.stack(
            [jnp.stack([fx / z, zero, -fx * x[..., 0] / z**2], -1), jnp.stack([zero, fy / z, -fy * x[..., 1] / z**2], -1)], -2
        )  # (*b, n, 2, 3)
        rp = x - t[..., None, :]
        dx = jnp.concatenate([-hat(rp), jnp.broadcast_to(jnp.eye(3, dtype=dtype), rp.shape + (3,))], -1)  # (*b, n, 3, 6)
        jac = (dpi @ dx) * jnp.sqrt(w)[..., None, None]
        jac = jac.reshape(jac.shape[:-3] + (-1, 6))
        res = r.reshape(r.shape[:-2] + (-1,))
        h = jnp.swapaxes(jac, -1, -2) @ jac
        g = jnp.einsum("...ri,...r->...i", jac, res)
        damp = 1e-6 * jnp.trace(h, axis1=-2, axis2=-1)[..., None, None] * jnp.eye(6, dtype=dtype) + 1e-12 * jnp.eye(6, dtype=dtype)
        step = -_spd_solve(h + damp, g)
        ok = jnp.all(jnp.isfinite(step), -1, keepdims=True)
        step = jnp.where(ok, step, 0.0)
        return so3_exp(step[..., :3]) @ rot, t + step[..., 3:]

    return jax.lax.fori_loop(0, steps, body, (rot, t))


def solve_pnp(
    points: Float[ArrayLike, "*batch n 3"],
    pixels: Float[ArrayLike, "*batch n 2"],
    intrinsics: Float[ArrayLike, "*batch 4"],
    weights: Float[ArrayLike, "*batch n"] | None = None,
    *,
    refine_steps: int = 8,
    plane: tuple | None = None,
) -> tuple[Float[Array, "*batch 3 3"], Float[Array, "*batch 3"], Float[Array, "*batch 2"]]:
    """The rigid transform ``p_cam = R p + t`` that projects `points` onto `pixels`.

    **Arguments:**

    - `points`: (*batch, n, 3) the points in their own (object) frame [m], n >= 4 weighted,
      close to a plane (they need not lie in it exactly).
    - `pixels`: (*batch, n, 2) their observed pixel coordinates (`jaxhand.camera` convention).
    - `intrinsics`: (*batch, 4) ``(fx, fy, cx, cy)`` [px] of the camera.
    - `weights`: (*batch, n) non-negative weights (0 drops a point; default all 1).
    - `refine_steps`: Gauss-Newton steps per candidate (static; 0 keeps the closed form).
    - `plane`: optionally the points' plane ``(centre (*batch, 3), basis (*batch, 3, 3))``
      (columns: two in-plane axes, then the normal), when the caller knows it (the same model
      points every call); default: the weighted PCA of the points.

    **Returns:** ``(R, t, rms)``: the object-to-camera rotation (*batch, 3, 3), translation
    (*batch, 3) [m], and the RMS reprojection error [px] of the chosen and of the other IPPE
    candidate (*batch, 2) (inf for a candidate that puts a point behind the camera).
    """
    dtype = jnp.result_type(points.dtype, pixels.dtype, float)
    points, pixels = points.astype(dtype), pixels.astype(dtype)
    intrinsics = jnp.asarray(intrinsics, dtype)
    w = jnp.ones(points.shape[:-1], dtype) if weights is None else jnp.asarray(weights, dtype)
    m = _normalised(pixels, intrinsics)
    if plane is None:
        # the points' plane: weighted PCA
        ws = w / jnp.maximum(jnp.sum(w, -1, keepdims=True), jnp.finfo(dtype).tiny)
        centre = jnp.sum(ws[..., None] * points, -2)
        cov = jnp.einsum("...n,...ni,...nj->...ij", ws, points - centre[..., None, :], points - centre[..., None, :])
        _, axes = jnp.linalg.eigh(cov)  # ascending: the normal first
        basis = jnp.stack([axes[..., :, 2], axes[..., :, 1], jnp.cross(axes[..., :, 2], axes[..., :, 1])], -1)
    else:
        centre = jnp.broadcast_to(jnp.asarray(plane[0], dtype), points.shape[:-2] + (3,))
        basis = jnp.broadcast_to(jnp.asarray(plane[1], dtype), points.shape[:-2] + (3, 3))
    q = points - centre[..., None, :]
    xy = jnp.einsum("...ni,...ij->...nj", q, basis)[..., :2]
    rots = _ippe_rotations(_first_order_map(xy, m, w)) @ jnp.swapaxes(basis, -1, -2)[..., None, :, :]  # object -> camera
    # both candidates through translation and refinement (the candidate axis is -3 of rots)
    pc = q[..., None, :, :]
    mc, wc = m[..., None, :, :], w[..., None, :]
    intr = intrinsics[..., None, :]
    t = _translation(rots, pc, mc, wc)
    if refine_steps:
        rots, t = _refine(rots, t, pc, pixels[..., None, :, :], wc, intr, refine_steps)
    rms = reprojection_rms(rots, t, pc, pixels[..., None, :, :], wc, intr)
    rms = jnp.where(jnp.isfinite(rms), rms, jnp.inf)
    best = jnp.argmin(rms, axis=-1)
    rot = jnp.take_along_axis(rots, best[..., None, None, None], axis=-3)[..., 0, :, :]
    tt = jnp.take_along_axis(t, best[..., None, None], axis=-2)[..., 0, :]
    order = jnp.stack([jnp.take_along_axis(rms, best[..., None], -1)[..., 0], jnp.take_along_axis(rms, 1 - best[..., None], -1)[..., 0]], -1)
    # back to the points' own frame: p_cam = R (p - centre) + t
    tt = tt - jnp.einsum("...ij,...j->...i", rot, centre)
    return rot, tt, order
