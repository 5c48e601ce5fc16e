"""Pinhole cameras shared by the rasterizer and the differentiable (JAX) renderers.

Convention (the one every part of jaxhand uses):

- **Camera frame**: OpenCV style. x points right, y points *down*, z points forward: the
  camera looks along its own +z axis. A point is in front of the camera when its camera-frame
  z is positive.
- **Extrinsics**: ``world_to_camera`` is a (4, 4) rigid transform, ``p_cam = R p_world + t``.
- **Intrinsics**: ``(fx, fy, cx, cy)`` in pixels. A camera-frame point ``(x, y, z)`` lands at
  pixel coordinates ``u = fx * x / z + cx``, ``v = fy * y / z + cy``.
- **Pixel coordinates**: ``(u, v) = (0, 0)`` is the top-left *corner* of the top-left pixel;
  u grows to the right, v grows *downward*. The pixel in row ``i``, column ``j`` covers
  ``[j, j + 1) x [i, i + 1)`` and has its centre at ``(u, v) = (j + 0.5, i + 0.5)``. Row 0 is
  the top of every image the renderer returns (``image[i, j]`` is the pixel of row i, col j).
- **Depth** is the metric camera-frame z [m], not the distance along the ray and not the
  OpenGL depth-buffer value.
- ``near`` / ``far`` [m] bound the depth range the rasterizer keeps (clipping planes).

:func:`opengl_projection` gives the OpenGL projection matrix that reproduces exactly this
mapping, so the rasterizer and :func:`project` agree to floating-point precision.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from . import compilation_cache  # noqa: F401  (jaxhand's first JAX module turns the persistent cache on)
from ._checks import array_module, error_if, is_concrete
from ._numbers import is_integer, is_real_number
from .compilation_cache import on_device

__all__ = [
    "Camera",
    "camera_from_world",
    "project",
    "look_at",
    "orbit",
    "opengl_projection",
    "default_views",
    "stack_views",
    "crop_image",
]




class Camera(eqx.Module):
    """A pinhole camera (see the module docstring for the convention).

    **Fields:**

    - ``intrinsics``: (*batch, 4) ``(fx, fy, cx, cy)`` [px]; ``fx, fy > 0``.
    - ``world_to_camera``: (*batch, 4, 4) rigid transform from world to the OpenCV camera frame.
    - ``width``, ``height`` (static): image size [px].
    - ``near``, ``far`` (static): clipping depths [m], ``0 < near < far``.

    A Camera with leading batch axes stands for several views of the same size; the renderer
    accepts it like a list of cameras (see :meth:`views`).
    """

    intrinsics: Float[Array, "*batch 4"]
    world_to_camera: Float[Array, "*batch 4 4"]
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    near: float = eqx.field(static=True, default=0.01)
    far: float = eqx.field(static=True, default=10.0)

    def __init__(
        self,
        intrinsics: ArrayLike,
        world_to_camera: ArrayLike,
        width: int,
        height: int,
        near: float = 0.01,
        far: float = 10.0,
    ):
        intrinsics = jnp.asarray(intrinsics)
        world_to_camera = jnp.asarray(world_to_camera)
        if not jnp.issubdtype(intrinsics.dtype, jnp.floating):
            intrinsics = intrinsics.astype(float)
        if not jnp.issubdtype(world_to_camera.dtype, jnp.floating):
            world_to_camera = world_to_camera.astype(float)
        if intrinsics.ndim < 1 or intrinsics.shape[-1] != 4:
            raise ValueError(f"intrinsics must have shape (*batch, 4) = (fx, fy, cx, cy), got {intrinsics.shape}")
        if world_to_camera.ndim < 2 or world_to_camera.shape[-2:] != (4, 4):
            raise ValueError(f"world_to_camera must have shape (*batch, 4, 4), got {world_to_camera.shape}")
        if intrinsics.shape[:-1] != world_to_camera.shape[:-2]:
            raise ValueError(
                "intrinsics and world_to_camera must share their batch axes, got "
                f"{intrinsics.shape[:-1]} and {world_to_camera.shape[:-2]}"
            )
        if isinstance(width, bool) or int(width) != width or isinstance(height, bool) or int(height) != height:
            raise ValueError(f"width and height must be integers, got width={width!r}, height={height!r}")
        if width <= 0 or height <= 0:
            raise ValueError(f"image size must be positive: got width={width}, height={height} (zero-size image)")
        near, far = float(near), float(far)
        if not (near > 0 and math.isfinite(far) and near < far):
            raise ValueError(f"need 0 < near < far < inf, got near={near}, far={far}")
        if is_concrete(intrinsics):
            focal = np.asarray(intrinsics)[..., :2]
            if not np.all(np.isfinite(np.asarray(intrinsics))):
                raise ValueError("intrinsics must be finite")
            if np.any(focal <= 0):
                raise ValueError(f"focal lengths (fx, fy) must be positive, got {focal.tolist()}")
        if is_concrete(world_to_camera):
            w2c = np.asarray(world_to_camera)
            if not np.all(np.isfinite(w2c)):
                raise ValueError("world_to_camera must be finite")
            # project() reads only the top three rows; the rasterizer uploads all four, and a (3, 4)
            # extrinsic padded with a zero row clipped every point away (an empty image)
            if not np.allclose(w2c[..., 3, :], (0.0, 0.0, 0.0, 1.0), rtol=0.0, atol=1e-3):
                bad = w2c[..., 3, :].reshape(-1, 4)
                bad = bad[np.argmax(np.abs(bad - (0.0, 0.0, 0.0, 1.0)).max(axis=1))]
                raise ValueError(
                    f"world_to_camera must be a rigid transform, its last row (0, 0, 0, 1), got {bad.tolist()}"
                )
        self.intrinsics = intrinsics
        self.world_to_camera = world_to_camera
        self.width = int(width)
        self.height = int(height)
        self.near = near
        self.far = far

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.intrinsics.shape[:-1])

    @property
    def camera_to_world(self) -> Float[Array, "*batch 4 4"]:
        """The inverse rigid transform (camera pose in the world)."""
        rot = self.world_to_camera[..., :3, :3]
        t = self.world_to_camera[..., :3, 3]
        rot_t = jnp.swapaxes(rot, -1, -2)
        top = jnp.concatenate([rot_t, -(rot_t @ t[..., None])], axis=-1)
        bottom = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 0.0, 1.0], dtype=top.dtype), top.shape[:-2] + (1, 4))
        return jnp.concatenate([top, bottom], axis=-2)

    @property
    def position(self) -> Float[Array, "*batch 3"]:
        """Camera centre in world coordinates [m]."""
        return self.camera_to_world[..., :3, 3]

    @property
    def K(self) -> Float[Array, "*batch 3 3"]:
        """The 3x3 intrinsic matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``."""
        fx, fy, cx, cy = (self.intrinsics[..., i] for i in range(4))
        zero, one = jnp.zeros_like(fx), jnp.ones_like(fx)
        rows = [jnp.stack([fx, zero, cx], -1), jnp.stack([zero, fy, cy], -1), jnp.stack([zero, zero, one], -1)]
        return jnp.stack(rows, -2)

    def opengl_projection(self, *, origin: str = "top") -> np.ndarray:
        """The (4, 4) OpenGL projection matching these intrinsics (see :func:`opengl_projection`)."""
        return opengl_projection(self, origin=origin)

    def views(self) -> list[Camera]:
        """The cameras of a batched Camera as a flat list (a single camera gives ``[self]``)."""
        if not self.batch_shape:
            return [self]
        intr = self.intrinsics.reshape(-1, 4)
        w2c = self.world_to_camera.reshape(-1, 4, 4)
        return [Camera(intr[i], w2c[i], self.width, self.height, self.near, self.far) for i in range(intr.shape[0])]

    def crop(self, x0: float, y0: float, width: float, height: float, *, size: tuple[int, int] | None = None) -> Camera:
        """The camera of a region of this one's image: ``x0 <= u < x0 + width``,
        ``y0 <= v < y0 + height`` [px], resampled to `size` (height, width) pixels (default: the
        region's own, rounded). A mask or image cropped (and resized) to that region is then
        its image. The region may reach past the image's edges.

        **Raises:** `ValueError` for a region or size that is not positive and finite."""
        out_h, out_w = _crop_size("crop", x0, y0, width, height, size)
        sx, sy = out_w / width, out_h / height
        scale = jnp.asarray([sx, sy, sx, sy], self.intrinsics.dtype)
        shift = jnp.asarray([0.0, 0.0, x0, y0], self.intrinsics.dtype)
        return Camera((self.intrinsics - shift) * scale, self.world_to_camera, out_w, out_h, self.near, self.far)

    @staticmethod
    def stack(cameras: Sequence[Camera]) -> Camera:
        """Stack cameras of one image size and depth range into a batched Camera (C,)."""
        cameras = list(cameras)
        if not cameras:
            raise ValueError("cameras must be a non-empty sequence")
        c0 = cameras[0]
        for c in cameras[1:]:
            if (c.width, c.height, c.near, c.far) != (c0.width, c0.height, c0.near, c0.far):
                raise ValueError("cameras must share width, height, near and far to be stacked")
        parts = [c.intrinsics for c in cameras] + [c.world_to_camera for c in cameras]
        if array_module(*parts) is jnp:
            stack = jnp.stack
        else:  # on the host: an eager stack compiles a program per new count of views
            stack = lambda xs: on_device(np.stack([np.asarray(x) for x in xs]))
        return Camera(
            stack([c.intrinsics for c in cameras]),
            stack([c.world_to_camera for c in cameras]),
            c0.width,
            c0.height,
            c0.near,
            c0.far,
        )


def _crop_size(name: str, x0, y0, width, height, size) -> tuple[int, int]:
    """The checked output size (height, width) of a crop of the region ``(x0, y0, width, height)``
    [px] (`Camera.crop`, `crop_image`): `size`, or the region's own, rounded."""
    region = (x0, y0, width, height)
    if not all(isinstance(x, (int, float, np.integer, np.floating)) and math.isfinite(x) for x in region):
        raise ValueError(f"{name}: expected finite numbers x0, y0, width, height [px], got {region!r}")
    if width <= 0 or height <= 0:
        raise ValueError(f"{name}: width and height must be positive, got {width!r}, {height!r}")
    if size is None:
        return max(1, round(height)), max(1, round(width))
    if not (len(size) == 2 and all(is_integer(n) and n >= 1 for n in size)):
        raise ValueError(f"size: expected two positive integers (height, width), got {size!r}")
    return int(size[0]), int(size[1])


def crop_image(
    image: ArrayLike, x0: float, y0: float, width: float, height: float, *, size: tuple[int, int] | None = None, fill: float = 0.0
) -> np.ndarray:
    """The region ``x0 <= u < x0 + width``, ``y0 <= v < y0 + height`` [px] of `image`, resampled
    to `size` (height, width): the image of `Camera.crop` with the same arguments, pixel for pixel.

    Each output pixel is the mean of bilinear samples on a regular grid inside it, as many per
    axis as input pixels it spans (at least one), so a reduction averages areas (a mask's result
    is its coverage; threshold it at 0.5) and an enlargement interpolates. The region may reach
    past the image's edges: samples there read `fill`.

    **Arguments:** `image` (H, W) or (H, W, channels), any real dtype; the region [px]; `size`
    (default: the region's own, rounded); `fill` the value outside the image.

    **Returns:** float64 array (h, w) or (h, w, channels).

    **Raises:** `ValueError` naming the argument for an image that is not 2-D or 3-D or not
    finite, a region or size that is not positive and finite, a `fill` that is not a finite number.
    """
    from scipy.ndimage import map_coordinates

    img = np.asarray(image)
    if img.ndim not in (2, 3) or min(img.shape[:2], default=0) < 1:
        raise ValueError(f"image: expected an array (H, W) or (H, W, channels), got shape {img.shape}")
    img = img.astype(np.float64)
    if not np.all(np.isfinite(img)):
        raise ValueError("image: expected finite values")
    if not is_real_number(fill) or not math.isfinite(fill):
        raise ValueError(f"fill: expected a finite number (the value outside the image), got {fill!r}")
    out_h, out_w = _crop_size("crop_image", x0, y0, width, height, size)
    step_u, step_v = width / out_w, height / out_h  # input pixels per output pixel
    ku, kv = max(1, math.ceil(step_u - 1e-9)), max(1, math.ceil(step_v - 1e-9))
    # sample centres [px]: output pixel j covers [x0 + j step, x0 + (j + 1) step); the array
    # coordinate of pixel coordinate u is u - 0.5 (pixel centres at j + 0.5)
    u = x0 + (np.arange(out_w)[:, None] + (np.arange(ku) + 0.5) / ku) * step_u - 0.5
    v = y0 + (np.arange(out_h)[:, None] + (np.arange(kv) + 0.5) / kv) * step_v - 0.5
    rows = np.broadcast_to(v.reshape(out_h, kv, 1, 1), (out_h, kv, out_w, ku))
    cols = np.broadcast_to(u.reshape(1, 1, out_w, ku), (out_h, kv, out_w, ku))
    channels = img.reshape(img.shape[:2] + (-1,))
    out = np.stack([map_coordinates(channels[..., c], [rows, cols], order=1, mode="constant", cval=fill).mean(axis=(1, 3))
                    for c in range(channels.shape[-1])], axis=-1)
    return out[..., 0] if img.ndim == 2 else out


def stack_views(cameras, name: str = "cameras") -> tuple[Camera, bool]:
    """One (C,)-batched `Camera` from any of the forms the API accepts, and whether the caller
    gave a single unbatched camera (so that results can drop the view axis again).

    **Arguments:**

    - `cameras`: an unbatched `Camera`, a `Camera` with one batch (view) axis, or a non-empty
      list of unbatched `Camera` s of one image size and depth range.
    - `name`: the argument's name, for error messages.

    **Raises:** `ValueError` naming `name` for anything else.
    """
    if isinstance(cameras, Camera):
        if not cameras.batch_shape:
            return Camera.stack([cameras]), True
        if len(cameras.batch_shape) != 1:
            raise ValueError(f"{name}: a batched Camera must have one view axis, got batch shape {cameras.batch_shape}")
        return cameras, False
    if isinstance(cameras, Sequence) and not isinstance(cameras, (str, bytes)):
        if len(cameras) == 0:
            raise ValueError(f"{name}: expected a Camera or a non-empty list of Cameras, got an empty list")
        if not all(isinstance(c, Camera) for c in cameras):
            raise ValueError(f"{name}: expected a Camera or a list of Cameras")
        if any(c.batch_shape for c in cameras):
            raise ValueError(f"{name}: a list of cameras must hold unbatched Cameras (or pass one batched Camera)")
        return Camera.stack(list(cameras)), False
    raise ValueError(f"{name}: expected a jaxhand.Camera or a list of them, got {type(cameras).__name__}")


def camera_from_world(camera: Camera, points: Float[ArrayLike, "*points 3"]) -> Float[Array, "*points 3"]:
    """World points to the camera frame (OpenCV: x right, y down, z forward).

    **Arguments:**

    - ``camera``: an unbatched :class:`Camera`.
    - ``points``: (..., 3) world points [m].

    **Returns:** (..., 3) camera-frame points [m].
    """
    _, p, dtype = _camera_frame(camera, points)
    return on_device(p, dtype)  # the host's result copied, or the traced one as it is


def _camera_frame(camera: Camera, points):
    """``(xp, p, dtype)``: the camera-frame points `p` (..., 3) and the module that computed them.
    Concrete inputs are computed on the host in float64 (`p` then a NumPy array, to be cast to
    `dtype`, JAX's dtype of the result): each eager JAX op would compile a program per shape."""
    if not isinstance(camera, Camera):
        raise ValueError(f"camera: expected a jaxhand.Camera, got {type(camera).__name__}")
    xp = array_module(points, camera.world_to_camera)
    points = xp.asarray(points)
    dtype = jnp.result_type(points, camera.world_to_camera)
    if xp is np:
        points = points.astype(np.float64)
    if points.ndim < 1 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {points.shape}")
    if camera.batch_shape:
        raise ValueError(f"camera must be a single camera, got batch shape {camera.batch_shape}; vmap over cameras")
    w2c = camera.world_to_camera if xp is jnp else np.asarray(camera.world_to_camera, np.float64)
    return xp, points @ w2c[:3, :3].T + w2c[:3, 3], dtype


def project(
    camera: Camera, points: Float[ArrayLike, "*points 3"]
) -> tuple[Float[Array, "*points 2"], Float[Array, " *points"]]:
    """Project world points to pixel coordinates.

    ``u = fx x / z + cx``, ``v = fy y / z + cy`` with ``(x, y, z)`` the camera-frame point; pixel
    (row i, col j) has its centre at ``(j + 0.5, i + 0.5)``, v grows downward.

    Points at (or extremely near) the camera plane ``z = 0`` get a finite but meaningless ``uv``
    and finite gradients (the division is guarded with a double ``where``); check ``depth > 0``
    (or ``depth > camera.near``) to know a point is in front of the camera.

    **Arguments:**

    - ``camera``: an unbatched :class:`Camera` (vmap for several).
    - ``points``: (..., 3) world points [m].

    **Returns:** ``(uv, depth)``: (..., 2) pixel coordinates [px] and (...,) camera-frame z [m].
    """
    xp, p, dtype = _camera_frame(camera, points)
    if xp is not jnp and not is_concrete(camera.intrinsics):
        xp, p = jnp, jnp.asarray(p, dtype)
    z = p[..., 2]
    tiny = jnp.finfo(dtype).tiny ** 0.5
    ok = xp.abs(z) > tiny
    z_safe = xp.where(ok, z, 1.0)
    intr = camera.intrinsics if xp is jnp else np.asarray(camera.intrinsics, np.float64)
    fx, fy, cx, cy = (intr[i] for i in range(4))
    u = xp.where(ok, fx * p[..., 0] / z_safe, 0.0) + cx
    v = xp.where(ok, fy * p[..., 1] / z_safe, 0.0) + cy
    return on_device(xp.stack([u, v], axis=-1), dtype), on_device(z, dtype)  # copied from the host, or as traced


def _focal_from(width: int, height: int, fov_y, focal) -> tuple[float, float]:
    if fov_y is not None and focal is not None:
        raise ValueError("give either fov_y or focal, not both")
    if focal is None:
        fov_y = math.radians(40.0) if fov_y is None else float(fov_y)
        if not (0.0 < fov_y < math.pi):
            raise ValueError(f"fov_y must be in (0, pi) radians, got {fov_y}")
        f = 0.5 * height / math.tan(0.5 * fov_y)
        return f, f
    if np.shape(focal) not in ((), (1,), (2,)):
        raise ValueError(f"focal must be a scalar or (fx, fy), got shape {np.shape(focal)}")
    f = np.broadcast_to(np.asarray(focal, dtype=float), (2,))
    if not np.all(f > 0) or not np.all(np.isfinite(f)):
        raise ValueError(f"focal must be positive and finite [px], got {f.tolist()}")
    return float(f[0]), float(f[1])


def _check_size(width, height) -> None:
    if isinstance(width, bool) or isinstance(height, bool) or int(width) != width or int(height) != height:
        raise ValueError(f"width and height must be integers, got width={width!r}, height={height!r}")
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive: got width={width}, height={height} (zero-size image)")


def look_at(
    eye: Float[ArrayLike, 3],
    target: Float[ArrayLike, 3],
    up: Float[ArrayLike, 3] = (0.0, 0.0, 1.0),
    *,
    width: int,
    height: int,
    fov_y: float | None = None,
    focal: float | tuple[float, float] | None = None,
    principal_point: tuple[float, float] | None = None,
    near: float = 0.01,
    far: float = 10.0,
) -> Camera:
    """A camera at ``eye`` looking at ``target``, with ``up`` pointing up in the image.

    **Arguments:**

    - ``eye``, ``target``: (3,) world points [m]; must differ.
    - ``up``: (3,) world direction that appears upward (toward row 0) in the image; must not be
      parallel to ``target - eye``.
    - ``width``, ``height``: image size [px].
    - ``fov_y``: vertical field of view [rad] (default 40 degrees), or ``focal``: focal length
      [px], a scalar or ``(fx, fy)``; not both.
    - ``principal_point``: ``(cx, cy)`` [px], default the image centre ``(width / 2, height / 2)``.
    - ``near``, ``far``: clipping depths [m].

    **Returns:** a :class:`Camera`. Differentiable in ``eye``, ``target`` and ``up`` (traced,
    they are checked under jit, ``eqx.error_if``: eye and target differ, up not parallel).
    """
    _check_size(width, height)
    fx, fy = _focal_from(width, height, fov_y, focal)
    if principal_point is None:
        cx, cy = 0.5 * width, 0.5 * height
    else:
        pp = np.asarray(principal_point, dtype=object)
        if pp.shape != (2,) or not all(is_real_number(v) and math.isfinite(v) for v in pp):
            raise ValueError(f"principal_point must be two finite numbers (cx, cy) [px], got {principal_point!r}")
        cx, cy = float(pp[0]), float(pp[1])
    xp = array_module(eye, target, up)  # NumPy for concrete inputs: no eager op compiles
    eye, target, up = xp.asarray(eye), xp.asarray(target), xp.asarray(up)
    for name, x in (("eye", eye), ("target", target), ("up", up)):
        if x.shape != (3,):
            raise ValueError(f"{name} must have shape (3,), got {x.shape}")
    dtype = jnp.result_type(eye, target, up, float)
    work = dtype if xp is jnp else np.float64  # the host computes in float64, then casts
    eye, target, up = eye.astype(work), target.astype(work), up.astype(work)
    forward = target - eye
    if xp is np:
        if not np.all(np.isfinite(forward)) or not np.all(np.isfinite(up)):
            raise ValueError("eye, target and up must be finite")
        n = np.linalg.norm(forward)
        if n <= 1e-12:
            raise ValueError(f"eye and target must differ (eye == target == {eye.tolist()})")
        upn = np.linalg.norm(up)
        if upn <= 1e-12:
            raise ValueError("up must be a non-zero vector")
        if np.linalg.norm(np.cross(forward / n, up / upn)) < 1e-6:
            raise ValueError("up must not be parallel to the viewing direction target - eye")
    else:  # traced: the same conditions, checked under jit (NaN axes, and a NaN camera, before)
        n, upn = jnp.linalg.norm(forward), jnp.linalg.norm(up)
        side = jnp.linalg.norm(jnp.cross(forward, up))
        bad = ~(n > 1e-12) | ~(upn > 1e-12) | ~(side >= 1e-6 * n * upn)
        forward = error_if(
            forward, bad, "look_at: eye and target must differ, and up must be non-zero and not parallel to target - eye (all finite)"
        )
    z_axis = forward / xp.linalg.norm(forward)
    x_axis = xp.cross(z_axis, up)
    x_axis = x_axis / xp.linalg.norm(x_axis)
    y_axis = xp.cross(z_axis, x_axis)  # points down in the image
    rot = xp.stack([x_axis, y_axis, z_axis])
    t = -rot @ eye
    w2c = xp.concatenate([xp.concatenate([rot, t[:, None]], axis=1), xp.asarray([[0.0, 0.0, 0.0, 1.0]], dtype=work)], axis=0)
    intr = xp.asarray([fx, fy, cx, cy], dtype=work)
    if xp is np:
        w2c, intr = on_device(w2c, dtype), on_device(intr, dtype)
    return Camera(intr, w2c, width, height, near, far)


def _orbit_basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    u = up / np.linalg.norm(up)
    a = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = a - (a @ u) * u
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    return e1, e2, u


def orbit(
    target: Float[ArrayLike, 3],
    radius: float,
    azimuths: Sequence[float] | Float[ArrayLike, " n"],
    elevation: float = 0.0,
    *,
    width: int,
    height: int,
    up: Float[ArrayLike, 3] = (0.0, 0.0, 1.0),
    fov_y: float | None = None,
    focal: float | tuple[float, float] | None = None,
    near: float = 0.01,
    far: float = 10.0,
) -> list[Camera]:
    """Cameras on a circle around ``target``, all looking at it.

    The eye of view k is ``target + radius (cos(el) cos(az_k) e1 + cos(el) sin(az_k) e2 +
    sin(el) up)`` where ``(e1, e2, up)`` is a right-handed basis (for ``up = +z``: ``e1 = +x``,
    ``e2 = +y``).

    **Arguments:**

    - ``target``: (3,) world point [m]; ``radius`` > 0 [m].
    - ``azimuths``: (n,) angles [rad] around ``up``; ``elevation`` [rad] in (-pi/2, pi/2).
    - the rest as in :func:`look_at`.

    **Returns:** a list of n :class:`Camera`.
    """
    radius = float(radius)
    if not (radius > 0 and math.isfinite(radius)):
        raise ValueError(f"radius must be positive and finite [m], got {radius}")
    elevation = float(elevation)
    if not (-math.pi / 2 < elevation < math.pi / 2):
        raise ValueError(f"elevation must be in (-pi/2, pi/2) radians, got {elevation}")
    az = np.atleast_1d(np.asarray(azimuths, dtype=float))
    if az.ndim != 1 or az.size == 0:
        raise ValueError(f"azimuths must be a non-empty 1-D sequence of angles, got shape {az.shape}")
    up_np = np.asarray(up, dtype=float)
    if up_np.shape != (3,) or np.linalg.norm(up_np) <= 1e-12:
        raise ValueError(f"up must be a non-zero (3,) vector, got {up_np.tolist()}")
    target_np = np.asarray(target, dtype=float)
    if target_np.shape != (3,):
        raise ValueError(f"target must have shape (3,), got {target_np.shape}")
    e1, e2, u = _orbit_basis(up_np)
    cams = []
    for a in az:
        d = math.cos(elevation) * (math.cos(a) * e1 + math.sin(a) * e2) + math.sin(elevation) * u
        cams.append(
            look_at(
                target_np + radius * d,
                target_np,
                u,
                width=width,
                height=height,
                fov_y=fov_y,
                focal=focal,
                near=near,
                far=far,
            )
        )
    return cams


def opengl_projection(camera: Camera, *, origin: str = "top") -> np.ndarray:
    """The OpenGL projection matrix reproducing :func:`project` for this camera.

    It maps a camera-frame point (OpenCV axes, *not* OpenGL's -z forward) to clip space, with
    ``w_clip = z``. Window coordinates then equal the pixel coordinates ``(u, v)`` of
    :func:`project`, and depths ``near`` and ``far`` map to NDC z = -1 and +1.

    **Arguments:**

    - ``camera``: an unbatched :class:`Camera`.
    - ``origin``: ``"top"`` (default): window y = v, so framebuffer row 0 (the first row
      ``glReadPixels`` returns) is the image top and read-backs need no flip; the image is
      upside down in GL's usual sense and triangle winding is mirrored. ``"bottom"``: window
      y = height - v, the usual GL orientation for on-screen display.

    **Returns:** (4, 4) float64 NumPy array, row-major (transpose it for a column-major GL
    upload, e.g. ``uniform.write(P.T.astype('f4').tobytes())``).
    """
    if camera.batch_shape:
        raise ValueError(f"camera must be a single camera, got batch shape {camera.batch_shape}")
    if origin not in ("top", "bottom"):
        raise ValueError(f"origin must be 'top' or 'bottom', got {origin!r}")
    fx, fy, cx, cy = (float(x) for x in np.asarray(camera.intrinsics))
    w, h, n, f = camera.width, camera.height, camera.near, camera.far
    proj = np.zeros((4, 4))
    proj[0, 0] = 2.0 * fx / w
    proj[0, 2] = 2.0 * cx / w - 1.0
    if origin == "top":
        proj[1, 1] = 2.0 * fy / h
        proj[1, 2] = 2.0 * cy / h - 1.0
    else:
        proj[1, 1] = -2.0 * fy / h
        proj[1, 2] = 1.0 - 2.0 * cy / h
    proj[2, 2] = (f + n) / (f - n)
    proj[2, 3] = -2.0 * f * n / (f - n)
    proj[3, 2] = 1.0
    return proj


def default_views(
    vertices: Float[ArrayLike, "*batch V 3"] | Float[ArrayLike, "2 3"],
    n: int = 2,
    width: int = 512,
    height: int = 512,
    *,
    up: Float[ArrayLike, 3] | None = None,
    elevation: float = math.radians(20.0),
    fov_y: float = math.radians(30.0),
    margin: float = 1.1,
    azimuth0: float = 0.0,
) -> list[Camera]:
    """``n`` orbit cameras that frame a mesh (or an axis-aligned box) completely.

    The cameras orbit the centre of the bounding box at evenly spaced azimuths starting at
    ``azimuth0``; the radius is chosen so that the bounding sphere (times ``margin``) fits in
    the narrower field of view. ``up`` defaults to world -y: the WebXR hand of
    ``jaxhand/data/right.glb`` (and the default skeleton) has its fingers along world -y, so the
    default views show the hand upright, fingers toward the top of the image, orbiting about the
    finger axis (azimuth 0 looks from world +x).

    **Arguments:**

    - ``vertices``: (..., V, 3) points [m] (all batch entries are framed together), or a
      (2, 3) ``[lower, upper]`` box.
    - ``n``: number of views (>= 1); ``width``, ``height``: image size [px].
    - ``up``: (3,) orbit axis and image up direction (default -y, see above).
    - ``elevation``: orbit elevation [rad]; ``fov_y``: vertical field of view [rad];
      ``margin`` >= 1: padding factor around the bounding sphere.

    **Returns:** a list of ``n`` :class:`Camera`.
    """
    pts = np.asarray(vertices, dtype=float)
    if pts.ndim < 2 or pts.shape[-1] != 3 or pts.size == 0:
        raise ValueError(f"vertices must have shape (..., V, 3) with V >= 1 (or a (2, 3) box), got {pts.shape}")
    pts = pts.reshape(-1, 3)
    if not np.all(np.isfinite(pts)):
        raise ValueError("vertices contain NaN or inf")
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    _check_size(width, height)
    if margin < 1.0:
        raise ValueError(f"margin must be >= 1, got {margin}")
    lo, hi = pts.min(0), pts.max(0)
    centre = 0.5 * (lo + hi)
    r = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-6) * margin
    fx, fy = _focal_from(width, height, fov_y, None)
    half = min(math.atan(0.5 * width / fx), math.atan(0.5 * height / fy))
    dist = r / math.sin(half)
    near = max(dist - 2.0 * r, 1e-3)
    far = dist + 2.0 * r
    azimuths = azimuth0 + 2.0 * math.pi * np.arange(n) / n
    return orbit(
        centre,
        dist,
        azimuths,
        elevation,
        width=width,
        height=height,
        up=(0.0, -1.0, 0.0) if up is None else up,
        fov_y=fov_y,
        near=near,
        far=far,
    )
