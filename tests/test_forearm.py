"""A forearm in the hand's mask: `forearm_cut` (the pixels that speak for the hand),
`SilhouetteObs.valid` (the fit ignores the rest) and `forearm_mesh` (a forearm for synthetic
masks)."""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jaxhand as jh
from jaxhand import fitting
from jaxhand.fitting.forearm import MIN_AXIS, _axis_landmarks, _joint_behind_landmark
from jaxhand.fitting.keypoint_conventions import keypoint_convention
from jaxhand.skeleton import default_skeleton


@pytest.fixture(scope="module")
def hand():
    return jh.default_hand()


@pytest.fixture(scope="module")
def cam():
    return fitting.video_camera(384, 384, fov_deg=50.0)  # at the origin, looking along +z


def _landmarks(n=21, wrist=(60.0, 100.0), knuckle=(60.0, 50.0)):
    """Landmarks of a hand pointing up the image: the wrist and the middle MCP where given, the
    others spread about them."""
    px = np.random.default_rng(0).uniform(30, 90, size=(n, 2))
    px[:, 1] = np.random.default_rng(1).uniform(20, 95, size=n)
    px[0], px[9] = wrist, knuckle
    return px


def _small_cam(size=128):
    return jh.Camera(np.array([100.0, 100.0, size / 2, size / 2]), np.eye(4), size, size)


def test_the_cut_is_the_line_through_the_models_wrist_across_the_palm():
    cam = _small_cam()
    px = _landmarks()
    rows = np.arange(128) + 0.5
    # joints21: the wrist landmark is the model's wrist joint: the line through it
    valid = fitting.forearm_cut(px, cam, convention="joints21")
    assert valid.shape == (1, 128, 128) and valid.dtype == bool
    np.testing.assert_array_equal(valid[0, :, 0], rows <= 100.0)
    assert np.all(valid[0] == valid[0, :, :1])  # at right angles to the (vertical) palm axis
    # a margin moves it toward the forearm by that share of the wrist-to-knuckle segment (50 px)
    np.testing.assert_array_equal(fitting.forearm_cut(px, cam, convention="joints21", margin=0.2)[0, :, 0], rows <= 110.0)
    # MediaPipe's wrist landmark lies nearer the fingers than the model's wrist joint: the line
    # lies behind it by the convention's calibrated offset
    conv = keypoint_convention("mediapipe21")
    shift = _joint_behind_landmark(conv, default_skeleton(), *_axis_landmarks(conv))
    assert 0.15 < shift < 0.4
    np.testing.assert_array_equal(fitting.forearm_cut(px, cam)[0, :, 0], rows <= 100.0 + 50.0 * shift)


def test_the_cut_turns_with_the_palm_and_follows_a_crop(cam):
    px = _landmarks(wrist=(200.0, 200.0), knuckle=(240.0, 160.0))  # the palm axis up and to the right
    px[:, 0] += 140.0
    px[:, 1] += 100.0
    px[0], px[9] = (200.0, 200.0), (240.0, 160.0)
    full = fitting.forearm_cut(px, cam, convention="joints21")[0]
    assert full[190, 190] and not full[215, 185] and full[185, 215]  # the line runs at 45 deg through (200, 200)
    # on a crop of the same camera (a square about the hand, half size), the same pixels
    crop = cam.crop(136.0, 136.0, 128.0, 128.0, size=(64, 64))
    small = fitting.forearm_cut(px, cam, crop, convention="joints21")[0]
    v, u = np.mgrid[0:64, 0:64]
    # crop pixel (u, v) is (137 + 2u, 137 + 2v) of the full image: the line x = y is u = v there
    np.testing.assert_array_equal(small[np.abs(u - v) >= 1], (u >= v)[np.abs(u - v) >= 1])


def test_a_view_whose_wrist_line_is_not_seen_keeps_every_pixel():
    cam = _small_cam()
    px = _landmarks()
    unseen = px.copy()
    unseen[0] = np.nan
    assert fitting.forearm_cut(unseen, cam).all()
    head_on = px.copy()
    head_on[9] = head_on[0] + 0.5 * MIN_AXIS * np.ptp(px, axis=0).max() * np.array([0.0, -1.0])  # foreshortened
    assert fitting.forearm_cut(head_on, cam).all()
    # two views: each its own
    both = fitting.forearm_cut(np.stack([px, unseen]), jh.camera.stack_views([cam, cam], "cams")[0])
    assert both.shape == (2, 128, 128) and not both[0].all() and both[1].all()


def test_forearm_cut_rejects_bad_input(cam):
    px = _landmarks()
    with pytest.raises(ValueError, match="pixels"):
        fitting.forearm_cut(px[:20], cam)
    with pytest.raises(ValueError, match="camera"):
        fitting.forearm_cut(px, "camera")
    with pytest.raises(ValueError, match="margin"):
        fitting.forearm_cut(px, cam, margin=float("nan"))
    # ragged or string landmarks failed in NumPy without a name, a Hand for its skeleton with an
    # AttributeError; True was a margin of 1, a float32 margin was refused
    for bad in ([[1.0, 2.0]] * 20 + [[1.0]], np.full(px.shape, "a")):
        with pytest.raises(ValueError, match=r"^pixels: expected \(C, 21, 2\) landmarks of 'mediapipe21'"):
            fitting.forearm_cut(bad, cam)
    with pytest.raises(ValueError, match=r"^margin: expected a finite number"):
        fitting.forearm_cut(px, cam, margin=True)
    with pytest.raises(ValueError, match=r"^skeleton: expected a jaxhand Skeleton or None, got Hand"):
        fitting.forearm_cut(px, cam, skeleton=jh.default_hand())
    np.testing.assert_array_equal(fitting.forearm_cut(px, cam, margin=np.float32(0.25)), fitting.forearm_cut(px, cam, margin=0.25))
    moved = jh.Camera(cam.intrinsics, np.diag([1.0, -1.0, -1.0, 1.0]), 384, 384)  # another pose
    with pytest.raises(ValueError, match="mask_camera"):
        fitting.forearm_cut(px, cam, moved)


def test_silhouette_obs_checks_its_valid_pixels(cam):
    masks = np.zeros((1, 384, 384), bool)
    ok = np.ones((1, 384, 384), bool)
    obs = fitting.SilhouetteObs(masks, cam, valid=ok)
    assert obs.valid.shape == (1, 384, 384)
    assert fitting.SilhouetteObs(masks, cam).valid is None
    with pytest.raises(ValueError, match="SilhouetteObs.valid"):
        fitting.SilhouetteObs(masks, cam, valid=ok[:, :10])
    with pytest.raises(ValueError, match="SilhouetteObs.valid"):
        fitting.SilhouetteObs(masks, cam, valid=np.full((1, 384, 384), 0.5))
    with pytest.raises(ValueError, match="no valid pixel"):
        fitting.SilhouetteObs(masks, cam, valid=~ok)


def test_the_forearm_mesh_joins_the_wrist_and_runs_down_the_arm(hand, cam):
    from jaxhand.render import Renderer

    root = np.eye(4)
    root[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix()
    root[:3, 3] = [0.01, -0.02, 0.05]
    verts, faces = fitting.forearm_mesh(hand, root, length=0.2)
    assert faces.dtype == np.int32 and faces.max() < len(verts)
    # closed and wound outward: a positive volume about that of an elliptic cone frustum
    a, b, c = (verts[faces[:, k]] for k in range(3))
    volume = np.sum(np.einsum("ij,ij->i", a, np.cross(b, c))) / 6
    assert 1e-4 < volume < 1e-3, volume  # 0.2 m of a wrist about 6 x 4 cm
    kp = np.asarray(hand.kinematics(jnp.zeros(25), jnp.asarray(root)).keypoints)
    down = (kp[0] - kp[11]) / np.linalg.norm(kp[0] - kp[11])
    along = (verts - kp[0]) @ down
    assert along.min() > -0.01 and 0.19 < along.max() < 0.21
    # in a view of the palm, the forearm's mask continues the hand's past the wrist
    theta = jnp.zeros(25)
    rot = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    root = np.eye(4)
    root[:3, :3] = rot
    root[:3, 3] = np.array([0.0, 0.0, 0.5]) - rot @ kp.mean(0)
    with Renderer(384, 384) as r:
        m = np.asarray(r.silhouette(np.asarray(hand.posed_vertices(theta, jnp.asarray(root))), np.asarray(hand.faces), cam))
        fv, ff = fitting.forearm_mesh(hand, root)
        f = np.asarray(r.silhouette(fv.astype(np.float32), ff, cam))
    assert (f & m).sum() > 0.03 * m.sum()  # they overlap at the wrist
    assert (f & ~m).sum() > 0.2 * m.sum()  # and the arm goes on, out of the image


def test_forearm_mesh_rejects_bad_input(hand):
    with pytest.raises(ValueError, match="length"):
        fitting.forearm_mesh(hand, length=-1.0)
    with pytest.raises(ValueError, match="segments"):
        fitting.forearm_mesh(hand, segments=2)
    # a NaN root gave a NaN mesh and a scaled one a scaled forearm, silently; a (3, 3) root, a
    # string segment count or length and a hand that is not a Hand failed without a name, 3.7
    # segments were 3
    for root, match in ((np.full((4, 4), np.nan), r"root contains NaN or inf"), (2 * np.eye(4), r"root: expected rigid"),
                        (np.eye(3), r"root: expected shape \(\*batch, 4, 4\)"), (np.tile(np.eye(4), (2, 1, 1)), r"root: expected one")):
        with pytest.raises(ValueError, match=rf"^{match}"):
            fitting.forearm_mesh(hand, root)
    for kw, match in (({"segments": "a"}, "segments: expected an integer >= 3"), ({"segments": 3.7}, "segments"),
                      ({"length": "1"}, "length, taper: expected positive numbers")):
        with pytest.raises(ValueError, match=rf"^{match}"):
            fitting.forearm_mesh(hand, **kw)
    with pytest.raises(ValueError, match=r"^hand: expected a jaxhand Hand, got Skeleton"):
        fitting.forearm_mesh(hand.skeleton)



def _rot_deg(a, b):
    r = np.swapaxes(np.asarray(a)[..., :3, :3], -1, -2) @ np.asarray(b)[..., :3, :3]
    return np.degrees(np.arccos(np.clip((np.trace(r, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


def test_a_mask_with_a_forearm_fits_like_the_hands_own_once_cut_at_the_wrist(hand, cam, monkeypatch):
    """One view of noisy landmarks (4% of their spread) and a 128 px mask about them that goes
    on up the forearm (10% more area, as a segmentation model's would): fitted as it is, the
    mask drags the hand down the arm; cut at the wrist (`forearm_cut`), it fits as the hand's
    own mask does."""
    from jaxhand.render import Renderer

    rng = np.random.default_rng(0)
    theta = np.clip(np.asarray(hand.dynamics.rest) + np.radians(rng.uniform(-15, 15, 25)), np.asarray(hand.limits.lower),
                    np.asarray(hand.limits.upper))
    palm = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # palm toward the camera, fingers up
    rot = Rotation.from_rotvec(np.radians(30.0) * Rotation.random(random_state=0).as_rotvec() / np.pi).as_matrix() @ palm
    root = np.eye(4)
    root[:3, :3] = rot
    root[:3, 3] = np.array([0.0, 0.0, 0.4]) - rot @ np.asarray(hand.kinematics(jnp.zeros(25)).keypoints).mean(0)
    conv = keypoint_convention("joints21")
    px = np.asarray(jh.project(cam, conv.landmarks(hand.kinematics(theta, root), hand.skeleton))[0])
    noisy = px + rng.normal(size=px.shape) * 0.04 * np.sqrt(np.mean(np.sum((px - px.mean(0)) ** 2, -1)))
    lo, hi = noisy.min(0), noisy.max(0)
    half = 0.8 * (hi - lo).max()
    crop = cam.crop(*((lo + hi) / 2 - half), 2 * half, 2 * half, size=(128, 128))
    with Renderer(128, 128) as r:
        own = np.asarray(r.silhouette(np.asarray(hand.posed_vertices(theta, root)), np.asarray(hand.faces), crop))
        fv, ff = fitting.forearm_mesh(hand, root)
        arm = own | np.asarray(r.silhouette(fv.astype(np.float32), ff, crop))
    assert 0.05 < arm.sum() / own.sum() - 1 < 0.2
    kp = fitting.Keypoints2DObs(noisy, cam, convention="joints21")
    valid = fitting.forearm_cut(noisy, cam, crop, convention="joints21")
    assert valid[0][arm & ~own].mean() < 0.2  # the cut leaves out most of the forearm

    from jaxhand.fitting import pose_stages

    stage, stage_valid = pose_stages._solve_stage, []

    def spy(y, hand_s, obs, *args):
        stage_valid.append(obs.silhouettes.valid)
        return stage(y, hand_s, obs, *args)

    monkeypatch.setattr(pose_stages, "_solve_stage", spy)

    def fit(mask, valid=None):
        obs = fitting.Observations(keypoints_2d=kp, silhouettes=fitting.SilhouetteObs(mask[None], crop, valid=valid))
        return fitting.fit_pose(hand, obs, root="estimate")

    reference, dragged, cut = fit(own), fit(arm), fit(arm, valid)
    errors = [float(_rot_deg(f.root, root)) for f in (reference, dragged, cut)]
    assert errors[1] > 10.0, errors  # 1.0, 26.9, 2.3 deg
    assert errors[2] < errors[0] + 2.0, errors
    angle = lambda f: float(np.degrees(np.abs(np.asarray(f.theta) - theta)).mean())
    assert angle(cut) < angle(reference) + 1.0 < angle(dragged), (angle(reference), angle(dragged), angle(cut))
    # the IoU report counts the valid pixels only: the forearm's are not held against the fit
    assert bool(cut.consistent) and float(cut.iou[0]) > 0.97
    # the silhouette stages moved the answer off the keypoint fit: no keypoint spread reported
    assert cut.theta_sd is None and cut.root_rotation_cov is None and cut.root_rotation_sd_deg is None
    # every pixel valid is no cut at all
    same = fit(own, np.ones((1, 128, 128), bool))
    np.testing.assert_allclose(np.asarray(same.theta), np.asarray(reference.theta), atol=1e-9)
    np.testing.assert_allclose(np.asarray(same.root), np.asarray(reference.root), atol=1e-9)
    # the valid pixels reach the stages through their target weights only: the stages with and
    # without a valid region run one compiled program (its observations' structure is the same)
    assert len(stage_valid) == 4 and all(v is None for v in stage_valid)
