"""The range-finder simulator: a replica on the motion platform, scanned from above (paper §3.1).

The replica (any `trimesh.Trimesh`) lies on the platform and is seen from above as a height
field (orthographic vertical rays cast with `trimesh.ray`, the embree backend when installed).
The platform (the plane z = 0 of the scanner frame) is in the data wherever the hand is not.
For the back scan the replica is turned over (a half turn about its long axis) and put down
again under a random, seeded rigid motion that the processing never reads. `place_markers`
attaches nine small spheres on the replica's outline, so that both scans see them; they are
retro-reflective and show up as bright spots in the intensity channel.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from jaxtyping import Float

from .._numbers import is_integer, is_real_number
from .range_scan import RangeScan

__all__ = ["principal_frame", "place_markers", "simulate_scan", "scan_replica"]

# Reflectances of the simulated materials (intensity = albedo * cos(incidence) for diffuse
# surfaces; the retro-reflective markers return `_MARKER_INTENSITY` at any angle).
_HAND_ALBEDO = 0.6
_PLATFORM_ALBEDO = 0.35
_MARKER_INTENSITY = 1.0


def _check_number(name, value, minimum=0.0, *, above=False, unit=""):
    """`value` as a finite float >= `minimum` (> with `above`), or a ValueError naming it."""
    ok = is_real_number(value) and math.isfinite(value)
    if not (ok and (value > minimum if above else value >= minimum)):
        raise ValueError(f"`{name}` must be a finite number {'>' if above else '>='} {minimum:g}{unit}, got {value!r}")
    return float(value)


def _as_mesh(mesh):
    import trimesh

    if isinstance(mesh, trimesh.Scene):
        mesh = mesh.to_mesh()
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"`mesh` must be a trimesh.Trimesh (or Scene), got {type(mesh).__name__}")
    if len(mesh.faces) == 0:
        raise ValueError("`mesh` has no faces")
    return mesh


def principal_frame(mesh, palm_normal=None) -> Float[np.ndarray, "3 3"]:
    """The orientation the scanner gives the replica: rows are the object-frame directions that
    become the scanner's x (long axis), y and z (up, the palm normal for the palm scan).

    **Arguments:**

    - `mesh`: the replica.
    - `palm_normal`: (3,) object-frame direction out of the palm. `None` takes the mesh's axis
      of least extent (smallest principal axis of its vertices), signed so that its largest
      component is negative (for the default right hand this is the palm normal, about −x).

    **Returns:** (3, 3) rotation whose rows are (long axis, cross axis, palm normal).
    """
    mesh = _as_mesh(mesh)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    x = v - v.mean(axis=0)
    _, vecs = np.linalg.eigh(x.T @ x)  # ascending eigenvalues
    if palm_normal is None:
        n = vecs[:, 0]
        if n[np.argmax(np.abs(n))] > 0:
            n = -n
    else:
        n = np.asarray(palm_normal, dtype=np.float64).reshape(3)
        nn = np.linalg.norm(n)
        if not np.isfinite(nn) or nn == 0:
            raise ValueError(f"`palm_normal` must be a finite non-zero 3-vector, got {palm_normal}")
        n = n / nn
    long_axis = vecs[:, 2] - n * (vecs[:, 2] @ n)
    if np.linalg.norm(long_axis) < 1e-9:
        long_axis = vecs[:, 1] - n * (vecs[:, 1] @ n)
    long_axis /= np.linalg.norm(long_axis)
    cross = np.cross(n, long_axis)
    return np.stack([long_axis, cross, n])


def place_markers(
    mesh, *, n_markers: int = 9, radius: float = 0.002, palm_normal=None
) -> Float[np.ndarray, "M 3"]:
    """Marker centres on the replica's outline, in its object frame [m].

    The mesh is projected along the palm normal; the markers go on the vertices of the 2-D
    convex hull of that outline, chosen by farthest-point sampling (well spread, deterministic),
    each pushed outward by half a radius so the sphere protrudes beyond the silhouette: no part
    of the hand can cover it from above or from below, so both scans see all of them.

    **Arguments:** `mesh` the replica; `n_markers` how many (the paper used 9); `radius` of the
    marker spheres [m]; `palm_normal` as in `principal_frame`.

    **Returns:** (n_markers, 3) centres in the object frame [m].
    """
    from scipy.spatial import ConvexHull

    mesh = _as_mesh(mesh)
    if not is_integer(n_markers) or n_markers < 1:
        raise ValueError(f"`n_markers` must be an integer >= 1, got {n_markers!r}")
    radius = _check_number("radius", radius, above=True, unit=" [m]")
    frame = principal_frame(mesh, palm_normal)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    local = v @ frame.T
    hull = ConvexHull(local[:, :2])
    cand = local[hull.vertices]  # counter-clockwise
    if len(cand) < 2 * n_markers:
        # A coarse outline (a box): also use points along the hull's edges (on the surface of
        # a convex replica), four per edge.
        nxt = np.roll(cand, -1, axis=0)
        t = np.arange(4)[None, :, None] / 4.0
        cand = (cand[:, None] + t * (nxt - cand)[:, None]).reshape(-1, 3)
    p2 = cand[:, :2]
    # Outward 2-D normal at each hull vertex: bisector of the two adjacent edge normals.
    prev_e = p2 - np.roll(p2, 1, axis=0)
    next_e = np.roll(p2, -1, axis=0) - p2
    en_prev = np.stack([prev_e[:, 1], -prev_e[:, 0]], -1)
    en_next = np.stack([next_e[:, 1], -next_e[:, 0]], -1)
    en_prev /= np.linalg.norm(en_prev, axis=1, keepdims=True)
    en_next /= np.linalg.norm(en_next, axis=1, keepdims=True)
    outward = en_prev + en_next
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    # Farthest-point sampling along the hull, starting at the point farthest from the centroid.
    chosen = [int(np.argmax(np.linalg.norm(p2 - p2.mean(0), axis=1)))]
    dist = np.linalg.norm(p2 - p2[chosen[0]], axis=1)
    for _ in range(n_markers - 1):
        k = int(np.argmax(dist))
        chosen.append(k)
        dist = np.minimum(dist, np.linalg.norm(p2 - p2[k], axis=1))
    chosen = np.array(sorted(chosen))
    centres_local = cand[chosen].copy()
    centres_local[:, :2] += 0.5 * radius * outward[chosen]
    return centres_local @ frame  # back to the object frame


def _rotation_about(axis, angle):
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def _placement(mesh, side, palm_normal, lift, seed, max_yaw, max_tilt, max_shift):
    """scanner_from_object for one side (the back under a random seeded motion)."""
    frame = principal_frame(mesh, palm_normal)
    rot = frame.copy()  # object -> scanner axes: palm normal up
    if side == "back":
        rng = np.random.default_rng(seed)
        flip = _rotation_about([1.0, 0.0, 0.0], np.pi)  # turned over about the long axis
        yaw = _rotation_about([0.0, 0.0, 1.0], rng.uniform(-max_yaw, max_yaw))
        tilt_axis = np.array([*rng.normal(size=2), 0.0])
        tilt = _rotation_about(tilt_axis, rng.uniform(0.0, max_tilt))
        rot = tilt @ yaw @ flip @ rot
        shift = np.array([*rng.uniform(-max_shift, max_shift, size=2), 0.0])
    else:
        shift = np.zeros(3)
    v = np.asarray(mesh.vertices, dtype=np.float64) @ rot.T
    centre = 0.5 * (v.min(0) + v.max(0))
    t = -centre + shift
    t[2] = lift - v[:, 2].min()  # rest on the platform's pins, `lift` above its top
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = t
    return m


def _field_of_view(mesh, palm_normal, margin):
    """Side of the square field of view [m]: room for the replica under any yaw."""
    frame = principal_frame(mesh, palm_normal)
    p = np.asarray(mesh.vertices, dtype=np.float64) @ frame.T
    centre = 0.5 * (p.min(0) + p.max(0))
    r = np.max(np.linalg.norm(p[:, :2] - centre[:2], axis=1))
    return 2.0 * r + 2.0 * margin


def simulate_scan(
    mesh,
    side: Literal["palm", "back"] = "palm",
    resolution: int = 512,
    noise: float = 0.0,
    seed: int = 0,
    markers: Float[np.ndarray, "M 3"] | None = None,
    *,
    marker_radius: float = 0.002,
    palm_normal=None,
    lift: float = 0.004,
    field_of_view: float | None = None,
    max_incidence: float = np.deg2rad(88.0),
    max_yaw: float = np.deg2rad(25.0),
    max_tilt: float = np.deg2rad(3.0),
    max_shift: float = 0.01,
) -> RangeScan:
    """Scan one side of a replica on the motion platform, as the paper's laser range-finder did.

    The replica's palm normal is turned up (palm scan) or down (back scan: turned over about its
    long axis, then put down under a random yaw of up to `max_yaw`, a tilt of up to `max_tilt`
    and a shift of up to `max_shift`, all drawn from `seed`), rests on thin pins `lift` above
    the platform top (z = 0), and is sampled by vertical rays on a `resolution` x `resolution`
    grid over a square field of view centred on the platform. Each pixel keeps the highest hit
    among the replica, the marker spheres and the platform; returns steeper than
    `max_incidence` are dropped (mask False), as a triangulating scanner loses them.

    **Arguments:**

    - `mesh`: the replica, any `trimesh.Trimesh` in its object frame [m].
    - `side`: `"palm"` or `"back"`.
    - `resolution`: grid size (the paper's scanner: 512).
    - `noise`: standard deviation of the Gaussian range (height) noise [m].
    - `seed`: seeds the back scan's placement and the noise.
    - `markers`: (M, 3) marker-sphere centres in the object frame [m]; `None` places nine with
      `place_markers`; an empty array scans without markers.
    - `marker_radius`: [m]. `palm_normal`: see `principal_frame`. `lift`: [m].
    - `field_of_view`: side of the square grid [m]; `None` fits the replica under any yaw
      with a 1 cm margin (the same for both sides of the same replica).

    **Returns:** a `RangeScan` (points in its scanner frame, `scanner_from_object` the truth).
    """
    import trimesh

    mesh = _as_mesh(mesh)
    if side not in ("palm", "back"):
        raise ValueError(f"`side` must be 'palm' or 'back', got {side!r}")
    if not is_integer(resolution) or resolution < 2:
        raise ValueError(f"`resolution` must be an integer >= 2, got {resolution!r}")
    if not (isinstance(noise, (int, float, np.number)) and math.isfinite(noise) and noise >= 0):
        raise ValueError(f"`noise` must be a finite number >= 0 [m], got {noise!r}")
    # Each of these was taken as it came: a NaN marker radius or lift scanned nothing or NaN
    # points, a negative field of view the mirror image, (9, 2) markers six made-up ones.
    marker_radius = _check_number("marker_radius", marker_radius, above=True, unit=" [m]")
    lift = _check_number("lift", lift, unit=" [m]")
    for name, value in (("max_yaw", max_yaw), ("max_tilt", max_tilt), ("max_shift", max_shift)):
        _check_number(name, value)
    max_incidence = _check_number("max_incidence", max_incidence, above=True, unit=" [rad]")
    if markers is None:
        markers = place_markers(mesh, radius=marker_radius, palm_normal=palm_normal)
    markers = np.asarray(markers, dtype=np.float64)
    if markers.size == 0:
        markers = markers.reshape(0, 3)
    if markers.ndim != 2 or markers.shape[1] != 3:
        raise ValueError(f"`markers` must have shape (M, 3), got {markers.shape}")
    if not np.isfinite(markers).all():
        raise ValueError("`markers` contains NaN or infinite values")
    if field_of_view is None:
        field_of_view = _field_of_view(mesh, palm_normal, 0.01)
    else:
        field_of_view = _check_number("field_of_view", field_of_view, above=True, unit=" [m]")

    sfo = _placement(mesh, side, palm_normal, lift, seed, max_yaw, max_tilt, max_shift)
    placed = trimesh.Trimesh(
        vertices=np.asarray(mesh.vertices) @ sfo[:3, :3].T + sfo[:3, 3], faces=mesh.faces, process=False
    )
    marker_c = markers @ sfo[:3, :3].T + sfo[:3, 3]

    # Pixel centres: columns along x, rows along y.
    coords = (np.arange(resolution) + 0.5) / resolution * field_of_view - 0.5 * field_of_view
    gx, gy = np.meshgrid(coords, coords, indexing="xy")  # (H, W), rows = y
    n = resolution * resolution
    top = placed.vertices[:, 2].max() + 1.0
    origins = np.stack([gx.ravel(), gy.ravel(), np.full(n, top)], axis=-1)
    dirs = np.broadcast_to(np.array([0.0, 0.0, -1.0]), origins.shape)

    height = np.zeros(n)  # the platform everywhere ...
    normal_z = np.ones(n)
    kind = np.zeros(n, dtype=np.int8)  # 0 platform, 1 hand, 2 marker
    # ... unless the replica is hit (first hit along each ray).
    locs, ray_idx, tri_idx = placed.ray.intersects_location(origins, dirs, multiple_hits=False)
    if len(ray_idx):
        zh = locs[:, 2]
        better = zh > height[ray_idx]
        ri = ray_idx[better]
        height[ri] = zh[better]
        nz = placed.face_normals[tri_idx[better], 2]
        normal_z[ri] = np.abs(nz)
        kind[ri] = 1
    # Marker spheres, analytically (vertical rays: z = cz + sqrt(r^2 - rho^2)).
    for c in marker_c:
        d2 = (gx.ravel() - c[0]) ** 2 + (gy.ravel() - c[1]) ** 2
        inside = d2 < marker_radius**2
        if not inside.any():
            continue
        zc = c[2] + np.sqrt(marker_radius**2 - d2[inside])
        ii = np.flatnonzero(inside)
        better = zc > height[ii]
        ii = ii[better]
        height[ii] = zc[better]
        normal_z[ii] = (zc[better] - c[2]) / marker_radius
        kind[ii] = 2

    rng = np.random.default_rng(None if seed is None else seed + (0 if side == "palm" else 1_000_003))
    if noise > 0:
        height = height + rng.normal(scale=noise, size=n)
    intensity = np.where(
        kind == 2, _MARKER_INTENSITY, np.where(kind == 1, _HAND_ALBEDO * normal_z, _PLATFORM_ALBEDO)
    )
    mask = (kind == 2) | (normal_z >= np.cos(max_incidence))
    points = np.stack([gx.ravel(), gy.ravel(), height], axis=-1)
    points[~mask] = 0.0
    intensity = np.where(mask, intensity, 0.0)
    shape = (resolution, resolution)
    return RangeScan(points.reshape(*shape, 3), mask.reshape(shape), intensity.reshape(shape), sfo, side)


def scan_replica(
    mesh, *, resolution: int = 512, noise: float = 0.0, seed: int = 0, **kwargs
) -> tuple[RangeScan, RangeScan]:
    """Scan both sides of the replica with the same markers. **Returns:** `(palm, back)`.

    `kwargs` go to `simulate_scan` (e.g. `marker_radius`, `palm_normal`, `lift`).
    """
    mesh = _as_mesh(mesh)
    if kwargs.get("markers") is None:
        kwargs["markers"] = place_markers(
            mesh, radius=kwargs.get("marker_radius", 0.002), palm_normal=kwargs.get("palm_normal")
        )
    palm = simulate_scan(mesh, "palm", resolution, noise, seed, **kwargs)
    back = simulate_scan(mesh, "back", resolution, noise, seed, **kwargs)
    return palm, back
