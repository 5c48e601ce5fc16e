"""Camera convention, constructors, the OpenGL projection, gradients and input checks."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxhand.camera import Camera, camera_from_world, crop_image, default_views, look_at, opengl_projection, orbit, project


def _camera(dtype=jnp.float64):
    cam = look_at((0.3, -0.2, 0.25), (0.0, 0.01, 0.02), width=80, height=60, focal=(70.0, 65.0),
                  principal_point=(41.0, 29.5), near=0.05, far=2.0)
    return Camera(cam.intrinsics.astype(dtype), cam.world_to_camera.astype(dtype), 80, 60, 0.05, 2.0)


def test_project_formula_and_frame():
    cam = _camera()
    pts = np.random.default_rng(0).normal(scale=0.05, size=(7, 3))
    uv, depth = project(cam, pts)
    w2c = np.asarray(cam.world_to_camera)
    pc = pts @ w2c[:3, :3].T + w2c[:3, 3]
    np.testing.assert_allclose(camera_from_world(cam, pts), pc, atol=1e-14)
    fx, fy, cx, cy = np.asarray(cam.intrinsics)
    np.testing.assert_allclose(uv[:, 0], fx * pc[:, 0] / pc[:, 2] + cx, atol=1e-10)
    np.testing.assert_allclose(uv[:, 1], fy * pc[:, 1] / pc[:, 2] + cy, atol=1e-10)
    np.testing.assert_allclose(depth, pc[:, 2], atol=1e-14)
    assert uv.shape == (7, 2) and depth.shape == (7,)


def test_crop_projects_into_the_region():
    cam = _camera()
    pts = np.random.default_rng(1).normal(scale=0.05, size=(9, 3))
    uv = np.asarray(project(cam, pts)[0])
    same = cam.crop(10.0, 5.0, 40.0, 30.0)  # the region at its own resolution
    assert (same.width, same.height) == (40, 30)
    np.testing.assert_allclose(project(same, pts)[0], uv - [10.0, 5.0], atol=1e-10)
    big = cam.crop(10.0, 5.0, 40.0, 30.0, size=(120, 80))  # resampled: 2 x across, 4 x down
    np.testing.assert_allclose(project(big, pts)[0], (uv - [10.0, 5.0]) * [2.0, 4.0], atol=1e-10)
    np.testing.assert_allclose(project(big, pts)[1], project(cam, pts)[1])
    for bad in ((0.0, 0.0, 0.0, 10.0), (0.0, 0.0, 10.0, -1.0), (float("nan"), 0.0, 10.0, 10.0)):
        with pytest.raises(ValueError, match="crop"):
            cam.crop(*bad)
    with pytest.raises(ValueError, match="size"):
        cam.crop(0.0, 0.0, 10.0, 10.0, size=(0, 4))


def test_crop_image_samples_the_crop_cameras_pixels():
    """`crop_image` is `Camera.crop` for pixels: a linear ramp in (u, v) reads, at each output
    pixel, the ramp at the pixel-coordinate centre that the cropped camera gives it (bilinear
    samples and their means are exact on a linear function), enlarged or reduced."""
    h, w = 60, 80
    v, u = np.mgrid[0:h, 0:w] + 0.5  # pixel centres
    ramp = np.stack([3.0 * u - 2.0 * v, u + v], axis=-1)
    for region, size in (((10.0, 5.0, 40.0, 30.0), (120, 80)), ((12.5, 7.25, 42.0, 36.0), (9, 7)), ((20.0, 10.0, 30.0, 20.0), None)):
        out = crop_image(ramp, *region, size=size)
        oh, ow = size or (20, 30)
        assert out.shape == (oh, ow, 2)
        x0, y0, rw, rh = region
        jj, ii = np.meshgrid(np.arange(ow) + 0.5, np.arange(oh) + 0.5)
        uu, vv = x0 + jj * rw / ow, y0 + ii * rh / oh  # centre of each output pixel, in the input's pixels
        np.testing.assert_allclose(out, np.stack([3.0 * uu - 2.0 * vv, uu + vv], -1), atol=1e-9)
    # a reduction averages the area: a 4 x 4 block of a checkerboard is half covered
    board = (np.add.outer(np.arange(h), np.arange(w)) % 2).astype(bool)
    np.testing.assert_allclose(crop_image(board, 0.0, 0.0, 80.0, 60.0, size=(15, 20)), 0.5)
    # past the edges: fill
    assert np.all(crop_image(np.ones((h, w)), -40.0, 0.0, 20.0, 10.0, fill=0.25) == 0.25)
    for args, match in ((((h, w, 2, 1),), "image"), ((np.full((4, 4), np.nan),), "image"), (((h, w), 0.0, 0.0, 0.0, 5.0), "crop_image"),
                        (((h, w), 0.0, float("inf"), 5.0, 5.0), "crop_image")):
        image = np.zeros(args[0]) if isinstance(args[0], tuple) else args[0]
        with pytest.raises(ValueError, match=match):
            crop_image(image, *(args[1:] or (0.0, 0.0, 5.0, 5.0)))
    for size in ((0, 3), (4,), (2.5, 3), (4, 4, 1)):
        with pytest.raises(ValueError, match="size"):
            crop_image(np.zeros((h, w)), 0.0, 0.0, 5.0, 5.0, size=size)
    for fill in (np.nan, np.inf, "0", None, True):  # NaN was passed on to the samples past the edges
        with pytest.raises(ValueError, match="fill: expected a finite number"):
            crop_image(np.zeros((h, w)), -4.0, 0.0, 5.0, 5.0, fill=fill)
    assert crop_image(np.zeros((h, w)), -40.0, 0.0, 5.0, 5.0, fill=np.float32(0.5))[0, 0] == 0.5


def test_look_at_orientation():
    cam = look_at((1.0, 0.0, 0.0), (0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), width=64, height=48)
    rot = np.asarray(cam.world_to_camera[:3, :3])
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    np.testing.assert_allclose(cam.position, [1.0, 0.0, 0.0], atol=1e-12)
    uv, depth = project(cam, np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.1], [0.0, 0.1, 0.0]]))
    np.testing.assert_allclose(uv[0], [32.0, 24.0])  # target at the image centre
    assert depth[0] == pytest.approx(1.0)
    assert uv[1, 1] < 24.0  # world up appears toward row 0 (v grows downward)
    assert uv[2, 0] > 32.0  # looking along -x with z up, +y is to the right
    # default fov_y = 40 degrees
    assert float(cam.intrinsics[1]) == pytest.approx(24.0 / math.tan(math.radians(20.0)))


def test_camera_to_world_and_K():
    cam = _camera()
    np.testing.assert_allclose(cam.camera_to_world @ cam.world_to_camera, np.eye(4), atol=1e-12)
    K = np.asarray(cam.K)
    assert K[0, 0] == 70.0 and K[1, 1] == 65.0 and K[0, 2] == 41.0 and K[1, 2] == 29.5 and K[2, 2] == 1.0


@pytest.mark.parametrize("origin", ["top", "bottom"])
def test_opengl_projection_matches_project(origin):
    cam = _camera()
    pts = np.random.default_rng(1).normal(scale=0.05, size=(20, 3))
    pc = np.asarray(camera_from_world(cam, pts))
    clip = np.c_[pc, np.ones(len(pc))] @ opengl_projection(cam, origin=origin).T
    ndc = clip[:, :3] / clip[:, 3:]
    win_x = (ndc[:, 0] + 1) / 2 * cam.width
    win_y = (ndc[:, 1] + 1) / 2 * cam.height
    uv, depth = project(cam, pts)
    np.testing.assert_allclose(clip[:, 3], depth, atol=1e-12)
    np.testing.assert_allclose(win_x, uv[:, 0], atol=1e-9)
    np.testing.assert_allclose(win_y, uv[:, 1] if origin == "top" else cam.height - uv[:, 1], atol=1e-9)
    # near and far map to the ends of the NDC depth range
    P = opengl_projection(cam)
    np.testing.assert_array_equal(cam.opengl_projection(), P)
    for z, expect in ((cam.near, -1.0), (cam.far, 1.0)):
        c = P @ np.array([0.0, 0.0, z, 1.0])
        assert c[2] / c[3] == pytest.approx(expect)


def test_orbit_and_default_views():
    target = np.array([0.01, -0.02, 0.03])
    cams = orbit(target, 0.5, np.linspace(0, 2 * np.pi, 5, endpoint=False), math.radians(30), width=32, height=32)
    assert len(cams) == 5
    for c in cams:
        assert np.linalg.norm(np.asarray(c.position) - target) == pytest.approx(0.5)
        uv, depth = project(c, target)
        np.testing.assert_allclose(uv, [16.0, 16.0], atol=1e-9)
        assert float(depth) == pytest.approx(0.5)
        assert (np.asarray(c.position) - target)[2] == pytest.approx(0.5 * math.sin(math.radians(30)))
    pts = np.random.default_rng(2).uniform(-0.1, 0.1, size=(200, 3)) * [0.5, 1.0, 0.7]
    for c in default_views(pts, 4, 96, 64):
        uv, depth = project(c, pts)
        uv = np.asarray(uv)
        assert np.all((uv >= 0) & (uv <= [96, 64])) and np.all((depth > c.near) & (depth < c.far))


def test_stack_and_vmap():
    cams = orbit((0.0, 0.0, 0.0), 1.0, [0.0, 1.0, 2.0], width=16, height=16)
    stacked = Camera.stack(cams)
    assert stacked.batch_shape == (3,)
    pts = np.array([[0.1, 0.0, 0.05], [0.0, 0.02, 0.0]])
    uv, depth = jax.vmap(project, in_axes=(0, None))(stacked, pts)
    for i, c in enumerate(stacked.views()):
        u1, d1 = project(c, pts)
        np.testing.assert_allclose(uv[i], u1, atol=1e-12)
        np.testing.assert_allclose(depth[i], d1, atol=1e-12)
    uv_jit, _ = jax.jit(project)(cams[0], pts)
    np.testing.assert_allclose(uv_jit, project(cams[0], pts)[0], atol=1e-12)


def test_project_gradients():
    cam = _camera()
    pts = jnp.asarray(np.random.default_rng(3).normal(scale=0.05, size=(4, 3)))

    def f(intr, w2c, p):
        uv, d = project(Camera(intr, w2c, 80, 60, 0.05, 2.0), p)
        return jnp.concatenate([uv.reshape(-1), d])

    check_grads(f, (cam.intrinsics, cam.world_to_camera, pts), order=1, modes=["fwd", "rev"], atol=1e-5, rtol=1e-5)


def test_look_at_gradient():
    def f(eye, target):
        return project(look_at(eye, target, width=32, height=32), jnp.array([0.01, 0.02, -0.01]))[0]

    check_grads(f, (jnp.array([0.4, -0.3, 0.2]), jnp.array([0.0, 0.01, 0.0])), order=1, modes=["rev"], atol=1e-5, rtol=1e-5)


def test_look_at_checks_traced_inputs_under_jit():
    """eye == target, up parallel to the view or NaN, traced: raised under jit (NaN camera axes,
    silently, before); a well-posed traced call and its gradient are unchanged."""
    fun = jax.jit(lambda eye, up: look_at(eye, jnp.zeros(3), up, width=16, height=16).world_to_camera)
    for eye, up in (((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)), ((0.0, 0.0, 0.3), (0.0, 0.0, 1.0)), ((0.3, 0.0, 0.0), (0.0, 0.0, 0.0)),
                    ((np.nan, 0.0, 0.3), (0.0, 0.0, 1.0))):
        with pytest.raises(Exception, match="look_at: eye and target must differ, and up must be non-zero and not parallel"):
            fun(jnp.asarray(eye), jnp.asarray(up)).block_until_ready()
    eye, up = jnp.asarray([0.3, -0.2, 0.25]), jnp.asarray([0.0, 0.0, 1.0])
    np.testing.assert_allclose(fun(eye, up), look_at(np.asarray(eye), np.zeros(3), np.asarray(up), width=16, height=16).world_to_camera, atol=1e-15)


def test_camera_refuses_a_world_to_camera_that_is_not_finite():
    cam = _camera()
    with pytest.raises(ValueError, match="world_to_camera must be finite"):
        Camera(cam.intrinsics, cam.world_to_camera.at[0, 3].set(jnp.nan), 80, 60)


def test_camera_refuses_a_world_to_camera_whose_last_row_is_not_0001():
    """A (3, 4) extrinsic padded with a zero row: project() ignored the row and the rasterizer
    clipped every point away (an empty image, 'the camera looks away from it')."""
    cam = _camera()
    padded = jnp.concatenate([cam.world_to_camera[:3], jnp.zeros((1, 4))])
    with pytest.raises(ValueError, match=r"world_to_camera must be a rigid transform, its last row \(0, 0, 0, 1\), got \[0.0, 0.0, 0.0, 0.0\]"):
        Camera(cam.intrinsics, padded, 80, 60)
    stacked = jnp.stack([cam.world_to_camera, cam.world_to_camera.at[3, 0].set(0.5)])
    with pytest.raises(ValueError, match=r"last row \(0, 0, 0, 1\), got \[0.5, 0.0, 0.0, 1.0\]"):
        Camera(jnp.stack([cam.intrinsics] * 2), stacked, 80, 60)
    Camera(cam.intrinsics, cam.world_to_camera.at[3, 3].add(1e-4), 80, 60)  # rounding, or a finite-difference step, is no reason


def test_project_at_camera_plane_is_finite():
    cam = look_at((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), width=16, height=16)
    on_plane = jnp.array([0.3, 0.1, 1.0])  # z_camera == 0
    uv, depth = project(cam, on_plane)
    assert np.all(np.isfinite(uv)) and float(depth) == pytest.approx(0.0)
    g = jax.grad(lambda p: project(cam, p)[0].sum())(on_plane)
    assert np.all(np.isfinite(g))


def test_float32():
    cam = _camera(jnp.float32)
    pts = np.random.default_rng(4).normal(scale=0.05, size=(5, 3)).astype(np.float32)
    uv, depth = project(cam, jnp.asarray(pts))
    assert uv.dtype == jnp.float32
    uv64, _ = project(_camera(), pts.astype(np.float64))
    np.testing.assert_allclose(uv, uv64, atol=1e-3)


def test_bad_inputs():
    eye, tgt = (1.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="focal lengths .* must be positive"):
        Camera([0.0, 10.0, 5.0, 5.0], np.eye(4), 10, 10)
    with pytest.raises(ValueError, match="focal must be positive"):
        look_at(eye, tgt, width=10, height=10, focal=-3.0)
    with pytest.raises(ValueError, match="zero-size image"):
        Camera([10.0, 10.0, 5.0, 5.0], np.eye(4), 0, 10)
    with pytest.raises(ValueError, match="zero-size image"):
        look_at(eye, tgt, width=10, height=0)
    with pytest.raises(ValueError, match="near < far"):
        Camera([10.0, 10.0, 5.0, 5.0], np.eye(4), 10, 10, near=1.0, far=1.0)
    with pytest.raises(ValueError, match="near < far"):
        look_at(eye, tgt, width=10, height=10, near=0.0)
    with pytest.raises(ValueError, match="eye and target must differ"):
        look_at(tgt, tgt, width=10, height=10)
    with pytest.raises(ValueError, match="up must not be parallel"):
        look_at((0.0, 0.0, 1.0), tgt, up=(0.0, 0.0, 1.0), width=10, height=10)
    with pytest.raises(ValueError, match="either fov_y or focal"):
        look_at(eye, tgt, width=10, height=10, fov_y=0.5, focal=10.0)
    with pytest.raises(ValueError, match="fov_y must be in"):
        look_at(eye, tgt, width=10, height=10, fov_y=4.0)
    with pytest.raises(ValueError, match="intrinsics must have shape"):
        Camera([1.0, 1.0, 1.0], np.eye(4), 10, 10)
    with pytest.raises(ValueError, match="world_to_camera must have shape"):
        Camera([1.0, 1.0, 1.0, 1.0], np.eye(3), 10, 10)
    with pytest.raises(ValueError, match="points must have shape"):
        project(_camera(), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="radius must be positive"):
        orbit(tgt, 0.0, [0.0], width=10, height=10)
    with pytest.raises(ValueError, match="elevation must be in"):
        orbit(tgt, 1.0, [0.0], math.pi / 2, width=10, height=10)
    with pytest.raises(ValueError, match="vertices contain NaN"):
        default_views(np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="share width, height"):
        Camera.stack([look_at(eye, tgt, width=10, height=10), look_at(eye, tgt, width=12, height=10)])
    with pytest.raises(ValueError, match=r"^intrinsics and world_to_camera must share their batch axes, got \(2,\) and \(\)"):
        Camera(np.ones((2, 4)), np.eye(4), 10, 10)
    with pytest.raises(ValueError, match=r"^width and height must be integers, got width=10.5"):
        Camera([10.0, 10.0, 5.0, 5.0], np.eye(4), 10.5, 10)
    with pytest.raises(ValueError, match=r"^width and height must be integers, got width=True"):
        look_at(eye, tgt, width=True, height=10)
    with pytest.raises(ValueError, match=r"^focal must be a scalar or \(fx, fy\), got shape \(3,\)"):
        look_at(eye, tgt, width=10, height=10, focal=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match=r"^azimuths must be a non-empty 1-D sequence of angles, got shape \(0,\)"):
        orbit(tgt, 1.0, [], width=10, height=10)
    with pytest.raises(ValueError, match=r"^up must be a non-zero \(3,\) vector"):
        orbit(tgt, 1.0, [0.0], width=10, height=10, up=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match=r"^target must have shape \(3,\), got \(2,\)"):
        orbit((0.0, 0.0), 1.0, [0.0], width=10, height=10)
    two = Camera.stack([look_at(eye, tgt, width=10, height=10)] * 2)
    with pytest.raises(ValueError, match=r"^camera must be a single camera, got batch shape \(2,\)"):
        opengl_projection(two)
    with pytest.raises(ValueError, match=r"^camera must be a single camera, got batch shape \(2,\); vmap over cameras"):
        camera_from_world(two, np.zeros(3))
    with pytest.raises(ValueError, match=r"^origin must be 'top' or 'bottom', got 'left'"):
        opengl_projection(_camera(), origin="left")
    with pytest.raises(ValueError, match=r"^n must be a positive integer, got 0"):
        default_views(np.zeros((2, 3)) + [[0.0, 0.0, 0.0], [0.1, 0.1, 0.1]], n=0)
    with pytest.raises(ValueError, match=r"^margin must be >= 1, got 0.5"):
        default_views(np.array([[0.0, 0.0, 0.0], [0.1, 0.1, 0.1]]), margin=0.5)


def test_look_at_names_a_principal_point_that_is_not_two_finite_numbers():
    """(1, 2, 3) failed in Python's 'too many values to unpack', a NaN centre made a NaN camera
    later; numbers of any real kind, and a NumPy pair, still pass."""
    for bad in ((1.0, 2.0, 3.0), (1.0,), (np.nan, 2.0), ("1", 2.0), (True, 2.0), 5.0):
        with pytest.raises(ValueError, match="principal_point must be two finite numbers"):
            look_at((0.0, 0.5, 0.0), (0.0, 0.0, 0.0), width=16, height=16, principal_point=bad)
    for good in ((7, 9.5), np.array([7.0, 9.5]), (np.float32(7.0), np.int64(9))):
        cam = look_at((0.0, 0.5, 0.0), (0.0, 0.0, 0.0), width=16, height=16, principal_point=good)
        np.testing.assert_allclose(np.asarray(cam.intrinsics)[2:], [7.0, float(good[1])])
