"""Soft silhouette: the moderngl silhouette as sigma shrinks, the dense formula, gradients
against finite differences (degenerate triangles included), batching, the loss, bad input."""

from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jaxhand.camera import Camera, default_views, look_at
from jaxhand.compilation_cache import cacheable_jit
from jaxhand.silhouette import (
    _dense,
    dense_soft_silhouette,
    silhouette_loss,
    silhouette_pairs_needed,
    soft_silhouette,
)

GLB = Path(__file__).resolve().parents[1] / "jaxhand" / "data" / "right.glb"


def _small_mesh():
    """An icosphere (80 faces, 4 cm radius) plus two zero-area faces sticking out of it.

    The last three vertices ``p, q, m`` (``m`` the midpoint of ``p q``) make a collinear face
    ``[p, m, q]`` and a repeated-index face ``[i, p, p]`` (a segment with a zero-length edge).
    """
    ico = trimesh.creation.icosphere(subdivisions=1, radius=0.04)
    v = np.asarray(ico.vertices) + np.array([0.003, -0.002, 0.001])
    f = np.asarray(ico.faces)
    p = 0.5 * (v[f[0, 0]] + v[f[0, 1]]) + np.array([0.0, 0.0, 0.06])
    q = p + np.array([0.013, 0.017, 0.011])
    n = len(v)
    v = np.vstack([v, p, q, 0.5 * (p + q)])
    extra = np.array([[n, n + 2, n + 1], [f[3, 0], n, n]])
    return v, np.vstack([f, extra]).astype(np.int32)


def _cams(width=28, height=21, n=2):
    return [
        look_at((0.25 * np.cos(a), 0.25 * np.sin(a), 0.08), (0.0, 0.0, 0.0), width=width, height=height, fov_y=0.6)
        for a in np.linspace(0.3, 2.0, n)
    ]


# ------------------------------------------------------------------------------------------
# Agreement with the rasterizer and the dense formula


def test_matches_moderngl_as_sigma_shrinks():
    from jaxhand.render import Renderer

    mesh = trimesh.load(GLB, force="mesh")
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    cams = default_views(v, n=3, width=128, height=128)
    try:
        renderer = Renderer(128, 128)
    except RuntimeError as err:  # no EGL on this machine
        pytest.skip(f"moderngl/EGL unavailable: {err}")
    with renderer as r:
        hard = r.render(v, f, cams, outputs=("mask",)).mask
    ious = []
    for sigma in (0.5, 0.05, 0.01):
        soft = np.asarray(soft_silhouette(v, f, cams, sigma=sigma))
        assert soft.shape == (3, 128, 128) and soft.min() >= 0.0 and soft.max() <= 1.0
        mask = soft > 0.5
        ious.append((mask & hard).sum((1, 2)) / (mask | hard).sum((1, 2)))
    ious = np.array(ious)
    assert np.all(np.diff(ious, axis=0) > 0), ious  # agreement improves as sigma shrinks
    assert ious[-1].min() >= 0.97, ious


def test_equals_dense():
    v, f = _small_mesh()
    batch = np.stack([v, v + np.array([0.004, 0.0, -0.003])])
    cams = _cams()
    for sigma, tile_size in ((2.0, 8), (0.3, 4)):
        tiled = soft_silhouette(batch, f, cams, sigma=sigma, tile_size=tile_size)
        dense = dense_soft_silhouette(batch, f, cams, sigma=sigma)
        assert tiled.shape == dense.shape == (2, 2, 21, 28)
        assert 0.05 < float(tiled.mean()) < 0.9
        np.testing.assert_allclose(tiled, dense, atol=1e-6)
    # gradients, against plain autodiff of the dense formula (no hand-written derivative)
    w = jnp.asarray(np.random.default_rng(0).normal(size=tiled.shape))

    def dense_plain(x):
        return _dense(x, jnp.asarray(f), Camera.stack(cams), False, 21, 28, sigma, fast=False)

    # compiled (cacheable_jit: stored programs); eager gradients dispatch op by op
    g_tiled = cacheable_jit(jax.grad(lambda x: jnp.sum(w * soft_silhouette(x, f, cams, sigma=sigma))))(jnp.asarray(batch))
    g_dense = cacheable_jit(jax.grad(lambda x: jnp.sum(w * dense_plain(x))))(jnp.asarray(batch))
    # the degenerate faces' vertices have legitimately different (sub)gradients at ties
    keep = np.ones(len(v), bool)
    keep[-3:] = False
    np.testing.assert_allclose(g_tiled[:, keep], g_dense[:, keep], atol=1e-6 * float(jnp.abs(g_dense).max()))


def test_single_camera_batched_camera_and_size():
    v, f = _small_mesh()
    cams = _cams(n=2)
    single = soft_silhouette(v, f, cams[0])
    assert single.shape == (21, 28)
    stacked = soft_silhouette(v, f, Camera.stack(cams))
    np.testing.assert_allclose(stacked[0], single, atol=1e-12)
    np.testing.assert_allclose(stacked, soft_silhouette(v, f, cams), atol=1e-12)
    # another size renders the same field of view
    big = soft_silhouette(v, f, cams[0], size=(42, 56), sigma=2.0)
    assert big.shape == (42, 56)
    small = soft_silhouette(v, f, cams[0], sigma=0.5)
    assert abs(float(big.mean()) - float(small.mean())) < 0.05


def test_pairs_needed_and_overflow():
    v, f = _small_mesh()
    cam = _cams(n=1)[0]
    need = silhouette_pairs_needed(v, f, cam, sigma=0.5)
    assert 0 < need < len(f) * 12
    exact = soft_silhouette(v, f, cam, sigma=0.5, max_pairs=need)
    np.testing.assert_allclose(exact, soft_silhouette(v, f, cam, sigma=0.5), atol=1e-12)
    with pytest.raises(Exception, match="max_pairs"):
        jax.block_until_ready(soft_silhouette(v, f, cam, sigma=0.5, max_pairs=need - 1))


# ------------------------------------------------------------------------------------------
# Gradients (float64, finite differences)


def _fd(fun, x, direction, h=1e-6):
    return (fun(x + h * direction) - fun(x - h * direction)) / (2 * h)


def test_gradients_against_finite_differences():
    v, f = _small_mesh()
    cams = _cams(n=2)
    w = jnp.asarray(np.random.default_rng(1).normal(size=(2, 21, 28)))
    target = jnp.asarray(np.random.default_rng(2).uniform(size=(2, 21, 28)))

    def loss(x, t, sigma):
        return jnp.sum(w * soft_silhouette(x + t, f, cams, sigma=sigma)) + jnp.sum(
            silhouette_loss(soft_silhouette(x + t, f, cams, sigma=sigma), target)
        )

    x, t, sigma = jnp.asarray(v), jnp.zeros(3), jnp.asarray(0.7)
    gx, gt, gs = cacheable_jit(jax.grad(loss, argnums=(0, 1, 2)))(x, t, sigma)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in (gx, gt, gs))
    rng = np.random.default_rng(3)
    dx = jnp.asarray(rng.normal(size=v.shape))
    # Moving p, q or m makes the collinear face non-degenerate, on one side or the other: a kink
    # (one-sided derivatives differ), so those three stay; the segment [i, p, p] moves with i.
    dx = dx.at[-3:].set(0.0)
    for _ in range(2):
        fd = _fd(lambda a: loss(a, t, sigma), x, dx)
        assert float(jnp.sum(gx * dx)) == pytest.approx(float(fd), rel=1e-5, abs=1e-6)
        jvp = jax.jvp(lambda a: loss(a, t, sigma), (x,), (dx,))[1]  # forward mode works too
        assert float(jvp) == pytest.approx(float(fd), rel=1e-5, abs=1e-6)
        dx = jnp.asarray(rng.normal(size=v.shape)).at[-3:].set(0.0)
    for k in range(3):  # a pose parameter: a translation of the whole mesh
        e = jnp.zeros(3).at[k].set(1.0)
        assert float(gt[k]) == pytest.approx(float(_fd(lambda a: loss(x, a, sigma), t, e)), rel=1e-5, abs=1e-6)
    assert float(gs) == pytest.approx(float(_fd(lambda s: loss(x, t, s), sigma, 1.0)), rel=1e-5, abs=1e-6)


def test_degenerate_triangles_are_nan_safe():
    cam = _cams(n=1)[0]
    a, b = np.array([0.0, -0.01, 0.0]), np.array([0.0, 0.02, 0.01])
    v = np.stack([a, b, 0.5 * (a + b), a])  # collinear, and a repeated point
    f = np.array([[0, 1, 2], [0, 1, 1], [0, 3, 3], [3, 0, 0]], np.int32)  # incl. a single point
    out, grad = jax.value_and_grad(lambda x: jnp.sum(soft_silhouette(x, f, cam) ** 2))(jnp.asarray(v))
    assert np.isfinite(float(out)) and bool(jnp.all(jnp.isfinite(grad)))
    for face in f:  # a segment (or a point) is never "inside": D <= 1/2 on it
        assert 0.0 < float(soft_silhouette(v, face[None], cam).max()) <= 0.5


def test_float32():
    v, f = _small_mesh()
    cams = [Camera(c.intrinsics.astype(jnp.float32), c.world_to_camera.astype(jnp.float32), c.width, c.height) for c in _cams()]
    out32, g32 = jax.value_and_grad(lambda x: jnp.sum(soft_silhouette(x, f, cams)))(jnp.asarray(v, jnp.float32))
    out64, g64 = jax.value_and_grad(lambda x: jnp.sum(soft_silhouette(x, f, _cams())))(jnp.asarray(v))
    assert out32.dtype == jnp.float32 and g32.dtype == jnp.float32
    assert float(out32) == pytest.approx(float(out64), rel=1e-4)
    # (the zero-area faces' vertices, the last three, have tie-dependent subgradients)
    np.testing.assert_allclose(g32[:-3], g64[:-3], atol=2e-3 * float(jnp.abs(g64).max()))


# ------------------------------------------------------------------------------------------
# Views that see nothing, geometry behind the camera


def test_camera_that_does_not_see_the_mesh():
    v, f = _small_mesh()
    away = look_at((0.25, 0.0, 0.0), (0.6, 0.0, 0.0), width=28, height=21)  # looks away
    inside = look_at((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), width=28, height=21)  # at the centre
    for cam in (away, inside):
        out, grad = jax.value_and_grad(lambda x: jnp.sum(soft_silhouette(x, f, cam)))(jnp.asarray(v))
        assert bool(jnp.all(jnp.isfinite(grad)))
        if cam is away:
            assert float(out) == 0.0 and float(jnp.abs(grad).max()) == 0.0
    # a vertex exactly on the camera plane (z = 0) and one behind: dropped faces, finite gradients
    cam = _cams(n=1)[0]
    eye = np.asarray(cam.position)
    v2 = v.copy()
    v2[0] = eye
    v2[1] = eye + (eye - v[1])
    out, grad = jax.value_and_grad(lambda x: jnp.sum(soft_silhouette(x, f, cam)))(jnp.asarray(v2))
    assert np.isfinite(float(out)) and bool(jnp.all(jnp.isfinite(grad)))


# ------------------------------------------------------------------------------------------
# The loss


def test_silhouette_loss():
    rng = np.random.default_rng(4)
    pred = jnp.asarray(rng.uniform(size=(3, 5, 6)))
    target = rng.uniform(size=(5, 6)) > 0.5
    mse = silhouette_loss(pred, target)
    assert mse.shape == (3,)
    np.testing.assert_allclose(mse, np.mean((np.asarray(pred) - target) ** 2, axis=(1, 2)))
    iou = silhouette_loss(pred, target, kind="iou")
    p = np.asarray(pred)
    np.testing.assert_allclose(iou, 1 - (p * target).sum((1, 2)) / (p + target - p * target).sum((1, 2)))
    assert float(silhouette_loss(jnp.ones((4, 4)), jnp.ones((4, 4)), kind="iou")) == 0.0
    # both empty: 0, with a finite gradient
    val, g = jax.value_and_grad(lambda q: silhouette_loss(q, jnp.zeros((4, 4)), kind="iou"))(jnp.zeros((4, 4)))
    assert float(val) == 0.0 and bool(jnp.all(jnp.isfinite(g)))
    d = jnp.asarray(rng.normal(size=pred.shape))
    for kind in ("mse", "iou"):
        fun = lambda q: jnp.sum(silhouette_loss(q, target, kind=kind))  # noqa: E731
        assert float(jnp.sum(jax.grad(fun)(pred) * d)) == pytest.approx(float(_fd(fun, pred, d)), rel=1e-6)


# ------------------------------------------------------------------------------------------
# Bad input


def test_bad_input():
    v, f = _small_mesh()
    cam = _cams(n=1)[0]
    with pytest.raises(ValueError, match="vertices must have shape"):
        soft_silhouette(v[:, :2], f, cam)
    with pytest.raises(ValueError, match="vertices must have shape"):
        soft_silhouette(np.zeros((0, 3)), np.zeros((0, 3), int), cam)
    with pytest.raises(ValueError, match="faces must have shape"):
        soft_silhouette(v, f[:, :2], cam)
    with pytest.raises(ValueError, match="out of range"):
        soft_silhouette(v, f + len(v), cam)
    with pytest.raises(ValueError, match="integer"):
        soft_silhouette(v, f.astype(float), cam)
    with pytest.raises(ValueError, match="zero-size image"):
        soft_silhouette(v, f, cam, size=(0, 16))
    with pytest.raises(ValueError, match="size must be"):
        soft_silhouette(v, f, cam, size=(8, 8, 3))
    with pytest.raises(ValueError, match="sigma must be positive"):
        soft_silhouette(v, f, cam, sigma=0.0)
    with pytest.raises(ValueError, match="sigma must be positive"):
        dense_soft_silhouette(v, f, cam, sigma=-1.0)
    with pytest.raises(ValueError, match="tile_size"):
        soft_silhouette(v, f, cam, tile_size=0)
    with pytest.raises(ValueError, match="max_pairs"):
        soft_silhouette(v, f, cam, max_pairs=0)
    with pytest.raises(ValueError, match="camera: expected a jaxhand.Camera"):
        soft_silhouette(v, f, "camera")
    with pytest.raises(ValueError, match="non-empty list"):
        soft_silhouette(v, f, [])
    with pytest.raises(Exception, match="sigma must be positive"):
        jax.jit(lambda s: soft_silhouette(v, f, cam, sigma=s))(jnp.asarray(-1.0)).block_until_ready()
    with pytest.raises(ValueError, match="wrong size"):
        silhouette_loss(jnp.zeros((4, 4)), jnp.zeros((4, 5)))
    with pytest.raises(ValueError, match="kind"):
        silhouette_loss(jnp.zeros((4, 4)), jnp.zeros((4, 4)), kind="l1")
    with pytest.raises(ValueError, match="images"):
        silhouette_loss(jnp.zeros(4), jnp.zeros(4))
    # a 0..255 mask gave a loss of another scale, a NaN pixel a NaN loss, a complex mask lost its
    # imaginary part: refused, under jit too
    for value, match in ((255, r"min 0, max 255$"), (np.nan, r"min 0, max 0 and NaN$"), (-0.5, r"min -0.5, max 0$")):
        bad = np.zeros((4, 4), np.uint8 if value == 255 else float)
        bad[1, 2] = value
        with pytest.raises(ValueError, match=r"^target: expected mask values in \[0, 1\] \(or bool\), got " + match):
            silhouette_loss(jnp.zeros((4, 4)), bad)
        with pytest.raises(Exception, match=r"target: expected mask values in \[0, 1\]"):
            jax.block_until_ready(jax.jit(silhouette_loss)(jnp.zeros((4, 4)), jnp.asarray(bad, float)))
    with pytest.raises(ValueError, match="target: expected bool or real masks, got dtype complex"):
        silhouette_loss(jnp.zeros((4, 4)), np.zeros((4, 4), complex))
    assert float(silhouette_loss(jnp.zeros((4, 4)), np.full((4, 4), 1 + 1e-9))) == pytest.approx(1.0)
    # no faces at all: an empty silhouette
    assert float(jnp.abs(soft_silhouette(v, np.zeros((0, 3), np.int32), cam)).max()) == 0.0


def test_a_camera_that_is_not_finite_raises_under_jit():
    """A traced NaN camera (a camera fit's step, say) gave a silhouette partly NaN, partly
    empty; now each of the silhouettes names it."""
    v, f = _small_mesh()
    cam = _cams(n=1)[0]
    for name, leaves in (("world_to_camera", (cam.intrinsics, cam.world_to_camera.at[1, 3].set(jnp.nan))),
                         ("intrinsics", (cam.intrinsics.at[2].set(jnp.inf), cam.world_to_camera))):
        for render in (soft_silhouette, dense_soft_silhouette):
            fun = jax.jit(lambda i, w: render(v, f, eqx.tree_at(lambda c: (c.intrinsics, c.world_to_camera), cam, (i, w))))
            with pytest.raises(Exception, match=f"camera.{name} contains NaN or inf"):
                fun(*leaves).block_until_ready()


def test_jit_and_traced_sigma():
    v, f = _small_mesh()
    cam = _cams(n=1)[0]
    fun = eqx.filter_jit(lambda x, s: soft_silhouette(x, f, cam, sigma=s))
    np.testing.assert_allclose(fun(jnp.asarray(v), jnp.asarray(0.5)), soft_silhouette(v, f, cam, sigma=0.5), atol=1e-12)
