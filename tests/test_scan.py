"""Range data: the scanner simulator, the paper's processing (platform, markers, alignment)."""

import numpy as np
import pytest
import trimesh

from jaxhand.scan import (
    RangeScan,
    find_markers,
    match_markers,
    merge_scans,
    place_markers,
    remove_platform,
    rigid_align,
    scan_replica,
    simulate_scan,
)


@pytest.fixture(scope="module")
def scans(replica):
    return scan_replica(replica, resolution=512, noise=0.0, seed=0)


@pytest.fixture(scope="module")
def merged(scans):
    return merge_scans(*scans)


def _truth(palm, back):
    """The true back -> palm transform (what the markers must recover)."""
    return palm.scanner_from_object @ np.linalg.inv(back.scanner_from_object)


def _random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


# ------------------------------------------------------------------ the container


def test_save_load_roundtrip_and_ply(scans, tmp_path):
    palm = scans[0]
    path = palm.save(tmp_path / "palm.npz")
    again = RangeScan.load(path)
    np.testing.assert_array_equal(again.points, palm.points)
    np.testing.assert_array_equal(again.mask, palm.mask)
    np.testing.assert_array_equal(again.intensity, palm.intensity)
    np.testing.assert_array_equal(again.scanner_from_object, palm.scanner_from_object)
    assert again.side == "palm"
    assert not list(tmp_path.glob("*.tmp*"))  # the temporary file was renamed
    ply = palm.to_ply(tmp_path / "palm.ply")
    cloud = trimesh.load(ply)
    assert len(cloud.vertices) == int(palm.mask.sum())


def test_load_names_the_missing_field(scans, tmp_path):
    palm = scans[0]
    np.savez(tmp_path / "bad.npz", points=palm.points, mask=palm.mask)
    with pytest.raises(ValueError, match="lacks the field.*intensity"):
        RangeScan.load(tmp_path / "bad.npz")


def test_load_names_a_file_that_is_not_a_scan(tmp_path):
    """A .npy file failed with "'numpy.ndarray' object does not support the context manager
    protocol", text with NumPy's advice to unpickle it, an object array likewise."""
    np.save(tmp_path / "one.npy", np.zeros(3))
    (tmp_path / "text.npz").write_text("not a scan")
    np.savez(tmp_path / "objects.npz", points=np.array([None]), mask=np.zeros(1), intensity=np.zeros(1))
    for name, match in (("one.npy", "is a single array, not a scan"), ("text.npz", "is not a scan written by RangeScan.save"),
                        ("objects.npz", "is not a scan written by RangeScan.save")):
        with pytest.raises(ValueError, match=rf"^RangeScan.load: '.*{name}' {match}"):
            RangeScan.load(tmp_path / name)
    with pytest.raises(FileNotFoundError):
        RangeScan.load(tmp_path / "absent.npz")


def test_container_shapes_checked():
    with pytest.raises(ValueError, match=r"`points` must have shape \(H, W, 3\)"):
        RangeScan(np.zeros((4, 4)), np.ones((4, 4), bool), np.zeros((4, 4)))
    with pytest.raises(ValueError, match="`mask` must have shape"):
        RangeScan(np.zeros((4, 4, 3)), np.ones((4, 5), bool), np.zeros((4, 4)))
    # a mask of 0.5 was read as a return, a NaN intensity of a return written as an undefined grey
    with pytest.raises(ValueError, match="`mask` must be boolean"):
        RangeScan(np.zeros((4, 4, 3)), np.full((4, 4), 0.5), np.zeros((4, 4)))
    with pytest.raises(ValueError, match="`intensity` must be finite where `mask` is True"):
        RangeScan(np.zeros((4, 4, 3)), np.ones((4, 4), bool), np.full((4, 4), np.nan))
    ok = RangeScan(np.zeros((4, 4, 3)), np.eye(4), np.where(np.eye(4) > 0, 0.5, np.nan))  # 0/1 masks, no return: any value
    assert ok.mask.dtype == np.bool_ and ok.mask.sum() == 4


# ------------------------------------------------------------------ the simulator


def test_scan_sees_platform_hand_and_markers(replica, scans):
    for scan in scans:
        assert scan.shape == (512, 512)
        z = scan.points[..., 2][scan.mask]
        assert np.mean(np.abs(z) < 1e-12) > 0.5  # the platform is in the data
        hand = remove_platform(scan)
        # Every hand point lies on the replica (or on a marker sphere) in the object frame.
        inv = np.linalg.inv(scan.scanner_from_object)
        pts = scan.points[hand & (scan.intensity < 0.8)]
        pts = pts @ inv[:3, :3].T + inv[:3, 3]
        _, d, _ = trimesh.proximity.closest_point(replica, pts[::40])
        assert d.max() < 1e-9
        assert len(find_markers(scan)) == 9


def test_back_scan_is_turned_over_under_an_unknown_motion(scans):
    palm, back = scans
    t = _truth(palm, back)
    # Turned over: the palm normal (scanner up in the palm scan) points down in the back scan.
    up_palm_in_back = np.linalg.inv(t)[:3, :3] @ np.array([0.0, 0.0, 1.0])
    assert up_palm_in_back[2] < -0.99
    assert np.linalg.norm(t[:3, 3]) > 1e-3  # and moved
    other = simulate_scan(trimesh.creation.box((0.05, 0.03, 0.02)), "back", resolution=64, seed=1)
    assert other.mask.any()  # any trimesh mesh scans


def test_markers_are_on_the_outline(replica):
    m = place_markers(replica)
    assert m.shape == (9, 3)
    assert len(np.unique(np.round(m, 6), axis=0)) == 9


def test_simulator_bad_options(replica):
    with pytest.raises(ValueError, match="`side` must be 'palm' or 'back'"):
        simulate_scan(replica, "top", resolution=16)
    for noise in (-1.0, float("nan"), float("inf"), "0.1"):
        with pytest.raises(ValueError, match="`noise` must be a finite number >= 0"):
            simulate_scan(replica, "palm", resolution=16, noise=noise)
    for resolution in (1, 16.5, True):
        with pytest.raises(ValueError, match="`resolution` must be an integer >= 2"):
            simulate_scan(replica, "palm", resolution=resolution)


def test_subpackage_layout():
    """One idea per module: the container, the simulator, the processing; the public names
    stay reachable as jaxhand.scan.X."""
    import jaxhand.scan as scan
    from jaxhand.scan import range_scan, registration, simulator

    assert scan.RangeScan is range_scan.RangeScan
    assert scan.simulate_scan is simulator.simulate_scan and scan.scan_replica is simulator.scan_replica
    assert scan.merge_scans is registration.merge_scans and scan.RigidTransform is registration.RigidTransform


# ------------------------------------------------------------------ alignment


def test_markers_recover_the_rigid_motion_exactly(scans, merged):
    t = _truth(*scans)
    np.testing.assert_allclose(merged.back_to_palm.rotation, t[:3, :3], atol=1e-6)
    np.testing.assert_allclose(merged.back_to_palm.translation, t[:3, 3], atol=1e-6)
    assert merged.back_to_palm.rms < 1e-6
    assert merged.report["markers_palm"] == merged.report["markers_back"] == 9
    assert np.linalg.det(merged.back_to_palm.rotation) == pytest.approx(1.0)


def test_markers_recover_the_rigid_motion_within_the_noise(replica):
    sigma = 2e-4
    palm, back = scan_replica(replica, resolution=512, noise=sigma, seed=5)
    xf = merge_scans(palm, back).back_to_palm
    t = _truth(palm, back)
    assert np.linalg.norm(xf.translation - t[:3, 3]) < sigma
    angle = np.arccos(np.clip((np.trace(xf.rotation.T @ t[:3, :3]) - 1) / 2, -1, 1))
    assert angle < sigma / 0.05  # sigma over a 5 cm lever arm
    assert xf.rms < 3 * sigma


def test_merged_cloud_lies_on_the_replica(replica, scans, merged):
    inv = np.linalg.inv(scans[0].scanner_from_object)
    pts = merged.points @ inv[:3, :3].T + inv[:3, 3]
    _, d, tri = trimesh.proximity.closest_point(replica, pts[::50])
    assert d.max() < 1e-8
    nrm = merged.normals[::50] @ inv[:3, :3].T
    assert np.mean(np.sum(nrm * replica.face_normals[tri], axis=1) > 0) > 0.98
    assert set(np.unique(merged.side)) == {0, 1}


def test_rigid_align_known_motion():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(9, 3)) * 0.05
    rot = _random_rotation(rng)
    trans = rng.normal(size=3)
    xf = rigid_align(src, src @ rot.T + trans)
    np.testing.assert_allclose(xf.rotation, rot, atol=1e-12)
    np.testing.assert_allclose(xf.translation, trans, atol=1e-12)
    np.testing.assert_allclose(xf.apply(src), src @ rot.T + trans, atol=1e-12)


def test_rigid_align_never_returns_a_reflection():
    rng = np.random.default_rng(1)
    for _ in range(10):
        src = rng.normal(size=(9, 3))
        mirrored = src * np.array([-1.0, 1.0, 1.0]) @ _random_rotation(rng).T
        xf = rigid_align(src, mirrored)
        assert np.linalg.det(xf.rotation) == pytest.approx(1.0)
        assert xf.rms > 0.1
    # Planar markers: a reflection would fit exactly, a rotation must be returned anyway.
    flat = np.c_[rng.normal(size=(6, 2)), np.zeros(6)]
    xf = rigid_align(flat, flat * np.array([1.0, 1.0, -1.0]))
    assert np.linalg.det(xf.rotation) == pytest.approx(1.0)


def test_match_markers_under_permutation_and_motion():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(9, 3)) * 0.05
    perm = rng.permutation(9)
    b = np.empty_like(a)
    b[perm] = a @ _random_rotation(rng).T + 0.1  # a[i] <-> b[perm[i]]
    b += rng.normal(size=b.shape) * 1e-5
    np.testing.assert_array_equal(match_markers(a, b), perm)


# ------------------------------------------------------------------ bad input


def test_fewer_than_three_markers(replica):
    two = place_markers(replica)[:2]
    palm, back = scan_replica(replica, resolution=512, markers=two)
    with pytest.raises(ValueError, match="found only 2 markers in the palm scan; need at least 3"):
        merge_scans(palm, back)
    with pytest.raises(ValueError, match="need at least 3 markers"):
        rigid_align(np.zeros((2, 3)), np.zeros((2, 3)))


def test_collinear_markers(replica):
    with pytest.raises(ValueError, match="collinear"):
        rigid_align(np.outer(np.arange(4.0), [1.0, 2.0, 3.0]), np.outer(np.arange(4.0), [3.0, 2.0, 1.0]))
    # Three spheres in a row beside the hand, seen by both scans.
    v = np.asarray(replica.vertices)
    wrist_end = v[v[:, 1] > v[:, 1].max() - 0.005].mean(axis=0) + np.array([0.0, 0.008, 0.0])
    line = wrist_end + np.outer([-1.0, 0.0, 1.0], [0.0, 0.0, 0.01])  # across the wrist, beyond it
    palm, back = scan_replica(replica, resolution=512, markers=line)
    with pytest.raises(ValueError, match="markers are collinear"):
        merge_scans(palm, back)


def test_marker_counts_differ(replica):
    markers = place_markers(replica)
    palm = simulate_scan(replica, "palm", markers=markers)
    back = simulate_scan(replica, "back", markers=markers[:8])
    with pytest.raises(ValueError, match="marker counts differ between scans: 9 in the palm scan, 8 in the back scan"):
        merge_scans(palm, back)
    with pytest.raises(ValueError, match="marker counts differ"):
        match_markers(markers, markers[:8])


def test_all_platform_scan(scans):
    flat = RangeScan(np.zeros((32, 32, 3)), np.ones((32, 32), bool), np.full((32, 32), 0.35))
    with pytest.raises(ValueError, match="is all platform"):
        remove_platform(flat)
    with pytest.raises(ValueError, match="`back` is all platform"):
        merge_scans(scans[0], flat)


def test_nan_in_a_scan(scans):
    palm = scans[0]
    pts = palm.points.copy()
    pts[256, 256] = np.nan
    bad = RangeScan(pts, palm.mask, palm.intensity, palm.scanner_from_object, "palm")
    with pytest.raises(ValueError, match="`palm` has NaN or infinite points at 1 valid pixels"):
        merge_scans(bad, scans[1])
    with pytest.raises(ValueError, match="NaN"):
        find_markers(bad)


def test_centroid_markers_are_biased_but_found(scans):
    m = find_markers(scans[0], fit="centroid")
    s = find_markers(scans[0])
    assert len(m) == len(s) == 9
    assert 1e-5 < np.abs(m - s).max() < 2e-3  # the visible cap's centroid is off the centre


def test_any_mesh_scans_and_aligns():
    body = trimesh.creation.capsule(height=0.08, radius=0.015)
    body.apply_scale([1.0, 0.7, 1.0])  # flattened: a clear thinnest axis to lay it down on
    palm, back = scan_replica(body, resolution=256, seed=4)
    merged = merge_scans(palm, back)
    assert merged.report["markers_palm"] == 9
    t = _truth(palm, back)
    np.testing.assert_allclose(merged.back_to_palm.matrix, t, atol=1e-6)


def test_simulator_and_processing_name_options_they_cannot_use(replica, scans):
    """(9, 2) markers were reshaped into six made-up ones, NaN markers, a negative or NaN marker
    radius, field of view (a negative one scans the mirror image), lift or incidence were
    scanned as given; a NaN intensity threshold found no marker and a NaN collinear_tol let any
    marker set through; a fractional n_markers and a hand mask of another shape failed inside
    Python or NumPy."""
    box = trimesh.creation.box((0.05, 0.03, 0.02))
    for kwargs, match in [
        (dict(markers=np.zeros((9, 2))), r"`markers` must have shape \(M, 3\), got \(9, 2\)"),
        (dict(markers=np.full((3, 3), np.nan)), r"`markers` contains NaN or infinite values"),
        (dict(marker_radius=-0.002), r"`marker_radius` must be a finite number > 0 \[m\], got -0.002"),
        (dict(marker_radius=float("nan")), r"`marker_radius` must be a finite number > 0 \[m\], got nan"),
        (dict(field_of_view=-0.3), r"`field_of_view` must be a finite number > 0 \[m\], got -0.3"),
        (dict(lift=float("nan")), r"`lift` must be a finite number >= 0 \[m\], got nan"),
        (dict(max_incidence=float("nan")), r"`max_incidence` must be a finite number > 0 \[rad\], got nan"),
        (dict(max_yaw=float("inf")), r"`max_yaw` must be a finite number >= 0, got inf"),
    ]:
        with pytest.raises(ValueError, match=match):
            simulate_scan(box, "back", resolution=16, **kwargs)
    with pytest.raises(ValueError, match=r"`n_markers` must be an integer >= 1, got 2.5"):
        place_markers(box, n_markers=2.5)
    with pytest.raises(ValueError, match=r"`radius` must be a finite number > 0 \[m\], got nan"):
        place_markers(box, radius=float("nan"))
    assert simulate_scan(box, "palm", resolution=16, markers=np.empty(0)).mask.any()  # no markers
    palm, back = scans
    with pytest.raises(ValueError, match=r"`intensity_threshold` must be a finite number, got nan"):
        find_markers(palm, intensity_threshold=float("nan"))
    with pytest.raises(ValueError, match=r"`hand` must be a boolean mask of the scan's shape \(512, 512\)"):
        find_markers(palm, hand=np.ones((3, 3), bool))
    with pytest.raises(ValueError, match=r"`threshold` must be a finite number \[m\], got nan"):
        merge_scans(palm, back, threshold=float("nan"))
    with pytest.raises(ValueError, match=r"`collinear_tol` must be a number in \[0, 1\), got nan"):
        rigid_align(np.eye(3), np.eye(3), collinear_tol=float("nan"))


def test_hand_normals_at_the_image_border_see_no_wrapped_neighbour():
    """A hand that reaches the right edge of the scan, the platform at its left edge: the
    neighbour filled in for the left column's platform pixel was the right edge's hand point
    (np.roll), which tilted the normals of the hand's first column by 35 degrees on a curved
    surface; now every normal is within a few degrees of the surface's own."""
    from jaxhand.scan.registration import _hand_points

    h, w, pitch = 16, 16, 1e-3
    yy, xx = np.mgrid[0:h, 0:w] * pitch
    z = np.where(xx >= pitch, 0.01 + 50.0 * xx**2, 0.0)  # a parabolic cylinder on columns 1..15; column 0 platform
    scan = RangeScan(np.stack([xx, yy, z], -1), np.ones((h, w), bool), np.full((h, w), 0.35))
    _, normals, keep = _hand_points(scan, 0.002, 0.9, 64, "scan")
    assert keep[:, 1:].all() and not keep[:, 0].any()
    slope = 100.0 * xx[keep]
    want = np.stack([-slope, np.zeros_like(slope), np.ones_like(slope)], -1) / np.sqrt(1 + slope**2)[:, None]
    angle = np.degrees(np.arccos(np.clip(np.sum(normals * want, -1), -1, 1)))
    assert angle.max() < 4.0, angle.max()
