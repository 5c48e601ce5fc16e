"""The rest surface from the merged range cloud: implicit (default) and paper (Fig. 4) methods."""

import numpy as np
import pytest

from jaxhand.scan import merge_scans, scan_replica
from jaxhand.skeleton import JOINT_NAMES, default_skeleton
from jaxhand.surface import Surface
from jaxhand.surface_build import (
    build_surface,
    link_weights,
    long_axis,
    skeleton_links,
    surface_error,
    surface_from_scans,
)


@pytest.fixture(scope="module")
def skeleton():
    return default_skeleton()


@pytest.fixture(scope="module")
def scans(replica):
    return scan_replica(replica, resolution=512, noise=2e-4, seed=1)


@pytest.fixture(scope="module")
def cloud(scans):
    """The merged cloud in the skeleton's (= the replica's) frame, with its normals."""
    palm, back = scans
    merged = merge_scans(palm, back)
    inv = np.linalg.inv(palm.scanner_from_object)
    return merged.points @ inv[:3, :3].T + inv[:3, 3], merged.normals @ inv[:3, :3].T


@pytest.fixture(scope="module")
def implicit(scans, skeleton):
    return surface_from_scans(*scans, skeleton)


@pytest.fixture(scope="module")
def paper(scans, skeleton):
    return surface_from_scans(*scans, skeleton, method="paper")


def _segment_distance(p, a, b):
    t = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * (b - a)), axis=1)


def test_long_axis_is_wrist_to_middle_tip(skeleton):
    axis = long_axis(skeleton)
    assert axis @ np.array([0.0, -1.0, 0.0]) > 0.99  # fingers point along about -y in the glb
    starts, ends = skeleton_links(skeleton)
    assert starts.shape == ends.shape == (20, 3)
    assert np.all(np.linalg.norm(ends - starts, axis=1) > 0.005)


def test_default_method_is_accurate_and_watertight(implicit, replica):
    r = implicit.report
    assert r["method"] == "implicit"
    err = surface_error(implicit.vertices, implicit.faces, replica, n_samples=10000)
    # Targets are mean <= 1.0 mm, p95 <= 3.0 mm; the tests hold looser bounds.
    assert err["chamfer_mean_mm"] < 1.5
    assert err["chamfer_p95_mm"] < 4.5
    assert err["share_far"] < 0.02
    mesh = implicit.to_trimesh()
    assert mesh.is_watertight and mesh.is_winding_consistent and r["watertight"]
    assert mesh.volume > 0  # outward-facing
    assert mesh.euler_number == 2  # one closed sheet, no handles
    assert 0.8 * 8000 < r["triangles"] < 1.2 * 8000
    assert implicit.faces.dtype == np.int32 and implicit.vertices.shape == (r["vertices"], 3)
    assert set(r["timings_s"]) >= {"polygonization", "weights"}
    assert r["merge"]["markers_palm"] == 9


def test_weights_are_blended_per_link(implicit, skeleton):
    w = implicit.weights
    assert w.shape == (len(implicit.vertices), 20)
    assert np.all(w >= 0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    assert np.max(np.count_nonzero(w, axis=1)) <= 4
    starts, ends = skeleton_links(skeleton)
    v = implicit.vertices
    i4 = JOINT_NAMES.index("I4")
    i3 = JOINT_NAMES.index("I3")
    # A vertex clearly nearer one link than any other is rigid with it (the paper's per-link
    # assignment), the more so the clearer.
    d = np.stack([_segment_distance(v, a, b) for a, b in zip(starts, ends)], axis=1)
    order = np.sort(d, axis=1)
    for margin, bound in ((0.009, 0.9), (0.012, 0.98)):
        clear = order[:, 1] - order[:, 0] > margin
        assert clear.mean() > 0.1
        assert np.all(w[clear, np.argmin(d[clear], axis=1)] > bound)
    # At the fingertip: mostly the distal link.
    near_tip = np.linalg.norm(v - ends[i4], axis=1) < 0.008
    assert near_tip.any() and np.all(w[near_tip, i4] > 0.8)
    # At the index DIP joint: blended between the middle and the distal phalanx.
    at_dip = np.linalg.norm(v - starts[i4], axis=1) < 0.010
    both = w[at_dip][:, [i3, i4]].sum(axis=1)
    assert np.any((w[at_dip, i4] > 0.2) & (w[at_dip, i3] > 0.2)) and np.all(both > 0.5)
    # Continuous: neighbouring vertices do not jump between links.
    e = implicit.to_trimesh().edges_unique
    assert np.max(np.abs(w[e[:, 0]] - w[e[:, 1]]).sum(axis=1)) < 1.0
    # The skinning engineer's Surface accepts it as is.
    s = Surface(implicit.vertices, implicit.faces, implicit.weights)
    assert s.num_vertices == len(v)
    np.testing.assert_allclose(link_weights(v, skeleton, faces=implicit.faces), w, atol=1e-12)


def test_paper_method_counts_and_accuracy(paper, replica):
    r = paper.report
    assert r["method"] == "paper" and r["n_sections"] == 50 and r["n_angles"] == 10
    assert len(r["sections"]) == 50 and max(r["sections"]) <= 6
    assert r["fill_ins"] == []
    # 10 vertices per link and plane (plus one apex per closed end), 20 triangles per ring pair.
    rings = sum(np.count_nonzero(np.array(c) >= 10) for c in r["section_points"].values())
    assert r["vertices"] - 10 * rings in range(0, 7)
    assert 1500 < r["triangles"] < 5000
    assert not r["watertight"]
    err = surface_error(paper.vertices, paper.faces, replica, n_samples=10000)
    assert err["chamfer_mean_mm"] < 4.0  # coarse: 10 points around a palm section
    # More angles per section reach the paper's ~8000 triangles.


def test_paper_method_more_angles_reaches_8000(cloud, skeleton):
    pts, nrm = cloud
    b = build_surface(pts, skeleton, method="paper", n_angles=32)
    assert 6500 < b.report["triangles"] < 9500


def test_sparse_section_is_filled_and_reported(cloud, skeleton):
    pts, _ = cloud
    s = pts @ long_axis(skeleton)
    lo, hi = s.min(), s.max()
    step = (hi - lo) / 50
    k = 40  # a plane across the four fingers
    keep = ~((s >= lo + k * step) & (s < lo + (k + 1) * step))
    with pytest.warns(UserWarning, match="filled from their neighbours"):
        b = build_surface(pts[keep], skeleton, method="paper")
    filled = b.report["fill_ins"]
    assert ("M", k) in filled and all(kk == k for _, kk in filled)
    assert np.isfinite(b.vertices).all()


def test_array_cloud_and_user_transform(cloud, skeleton, replica):
    pts, _ = cloud
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    cloud_from_skel = np.eye(4)
    cloud_from_skel[:3, :3], cloud_from_skel[:3, 3] = q, [0.1, -0.2, 0.3]
    moved = pts[::2] @ q.T + cloud_from_skel[:3, 3]
    # No normals: estimated, oriented away from the nearest link.
    b = build_surface(moved, skeleton, transform=np.linalg.inv(cloud_from_skel))
    assert b.report["watertight"]
    err = surface_error(b.vertices, b.faces, replica, n_samples=5000)
    assert err["chamfer_mean_mm"] < 1.5


def test_bad_input(cloud, skeleton):
    pts, _ = cloud
    with pytest.raises(ValueError, match="`method` must be 'implicit' or 'paper'"):
        build_surface(pts, skeleton, method="poisson")
    with pytest.raises(ValueError, match=r"`cloud` must be a MergedScan or an \(N, 3\) array"):
        build_surface(pts[:, :2], skeleton)
    bad = pts.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="`cloud` contains NaN"):
        build_surface(bad, skeleton)
    with pytest.raises(ValueError, match="`transform` must be rigid"):
        build_surface(pts, skeleton, transform=np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="`normals` must have shape"):
        build_surface(pts, skeleton, normals=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="`skeleton` must be a jaxhand Skeleton"):
        build_surface(pts, "hand")
    with pytest.raises(ValueError, match="`n_angles` must be >= 3"):
        build_surface(pts, skeleton, method="paper", n_angles=2)


def test_bad_options_and_normals_are_named_before_the_meshing(cloud, skeleton):
    """A NaN `blend` gave NaN weights and a NaN normal or all-zero normals a mesh, silently;
    a fractional count, an infinite voxel size, a NaN triangle budget or a negative
    `min_points` failed inside NumPy without naming the argument."""
    pts, nrm = cloud
    bad_normals = nrm.copy()
    bad_normals[5] = np.nan
    cases = [
        (dict(normals=bad_normals), r"`normals` contains NaN or infinite values"),
        (dict(normals=np.zeros_like(nrm)), r"`normals` has \d+ zero vectors"),
        (dict(blend=float("nan")), r"`blend` must be a finite number > 0 \[m\], got nan"),
        (dict(blend=float("inf")), r"`blend` must be a finite number > 0 \[m\], got inf"),
        (dict(max_influences=2.5), r"`max_influences` must be an integer in \[1, 20\], got 2.5"),
        (dict(smooth_weights=-1), r"`smooth_weights` must be >= 0, got -1"),
        (dict(voxel_size=float("inf")), r"`voxel_size` must be a finite number > 0 \[m\], got inf"),
        (dict(target_triangles=float("nan")), r"`target_triangles` must be a finite number >= 100, got nan"),
        (dict(method="paper", n_sections=10.5), r"`n_sections` must be an integer, got 10.5"),
        (dict(method="paper", n_angles=10.5), r"`n_angles` must be an integer, got 10.5"),
        (dict(method="paper", min_points=-1), r"`min_points` must be >= 1, got -1"),
    ]
    for kwargs, match in cases:
        with pytest.raises(ValueError, match=match):
            build_surface(pts, skeleton, **kwargs)
    for kwargs, match in [
        (dict(vertices=pts[:10, :2]), r"`vertices` must have shape \(V, 3\), got \(10, 2\)"),
        (dict(vertices=np.full((3, 3), np.nan)), r"`vertices` contains NaN or infinite values"),
        (dict(faces=np.array([[0, 1, 20]])), r"`faces` index vertices out of range \[0, 10\): min 0, max 20"),
        (dict(blend=float("nan")), r"`blend` must be a finite number > 0 \[m\], got nan"),
    ]:
        with pytest.raises(ValueError, match=match):
            link_weights(**{"vertices": pts[:10], "skeleton": skeleton, **kwargs})


def test_a_cloud_the_skeleton_does_not_sit_in_is_refused(cloud, skeleton, scans):
    """A cloud 10 cm off the skeleton (across the palm), in millimetres, or carried by the
    inverse of the right transform was meshed and weighted against links far away, without a
    word. (A shift along the fingers by one finger's length is not caught: the joints still lie
    in the hand's cloud.)"""
    pts, nrm = cloud
    with pytest.raises(ValueError, match=r"`skeleton` does not lie in the cloud: its joints are \d+ mm from the nearest cloud point"):
        build_surface(pts + np.array([0.1, 0.0, 0.0]), skeleton, normals=nrm)
    with pytest.raises(ValueError, match=r"`cloud` is 1\.\d+e\+03 times the size of the skeleton: are both in metres"):
        build_surface(pts * 1000.0, skeleton, normals=nrm)
    palm, back = scans
    with pytest.raises(ValueError, match=r"`skeleton` does not lie in the cloud"):
        surface_from_scans(palm, back, skeleton, transform=palm.scanner_from_object)
    stray = np.concatenate([pts, [[5.0, 5.0, 5.0]] * 3])  # three points 8 m off do not make it a giant's hand
    from jaxhand.surface_build import _check_skeleton_in_cloud, _rest_geometry

    _check_skeleton_in_cloud(stray, *_rest_geometry(skeleton))


def test_paper_method_strips_are_oriented_as_a_whole(paper):
    """Each triangle was turned outward alone, away from its nearest link: where that was
    another link than its own (the palm's triangles near the thumb, a finger's in a crotch) it
    was turned inward, against its neighbours (105 pairs of neighbours wound apart)."""
    import trimesh

    mesh = trimesh.Trimesh(paper.vertices, paper.faces, process=False)
    assert mesh.is_winding_consistent
    assert mesh.volume > 0  # outward


def test_a_voxel_grid_past_memory_is_refused_by_name(cloud, skeleton):
    """A tiny voxel size, or a few stray points metres away, asked NumPy for terabytes: a
    MemoryError (or, below the machine's memory, a swapping machine), never naming the cause."""
    pts, nrm = cloud
    with pytest.raises(ValueError, match=r"`cloud` spans \[.*\] m: a grid of .* voxels of 0.01 mm, more than 5e\+07"):
        build_surface(pts, skeleton, normals=nrm, voxel_size=1e-5)
    with pytest.raises(ValueError, match=r"choose a larger `voxel_size` \(or fewer `target_triangles`\)"):
        build_surface(pts, skeleton, normals=nrm, target_triangles=1e9)  # the budget sets the voxel size
    stray = np.concatenate([pts, [[5.0, 5.0, 5.0]] * 3])
    with pytest.raises(ValueError, match=r"remove stray points or choose a larger `voxel_size` \(or fewer `target_triangles`\)"):
        build_surface(stray, skeleton, normals=np.concatenate([nrm, [[0.0, 0.0, 1.0]] * 3]))


def test_surface_error_names_what_it_cannot_measure(implicit, replica):
    """far=NaN reported share_far 0.0, as for a perfect surface; a fractional n_samples or
    faces past the vertices failed inside trimesh."""
    v, f = implicit.vertices, implicit.faces
    for kwargs, match in [
        (dict(far=float("nan")), r"`far` must be a finite number > 0 \[m\], got nan"),
        (dict(n_samples=10.5), r"`n_samples` must be an integer, got 10.5"),
        (dict(faces=f + len(v)), r"`faces` must be a non-empty \(F, 3\) integer array indexing the \d+ vertices"),
        (dict(vertices=v[:, :2]), r"`vertices` must be a finite \(V, 3\) array, got shape \(\d+, 2\)"),
    ]:
        with pytest.raises(ValueError, match=match):
            surface_error(**{"vertices": v, "faces": f, "reference": replica, "n_samples": 100, **kwargs})
