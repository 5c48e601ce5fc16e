"""Hand masks for the silhouette term: `hand_box`, `HandMasks`, `segment_hands` (MediaPipe's
selfie segmentation, the ``detect`` extra) and `track_landmarks(masks=)`."""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jaxhand as jh
from jaxhand import fitting
from jaxhand.fitting.hand_segmentation import MASK_SIZE
from jaxhand.fitting.keypoint_conventions import keypoint_convention
from jaxhand.fitting.landmark_detection import Landmarks

SIZE = 384


@pytest.fixture(scope="module")
def scene():
    """Four postures of the default hand, palm toward a 384 px camera, turned a little: their
    "mediapipe21" landmarks [px], renders on white and the renders' own masks."""
    pytest.importorskip("moderngl")
    from jaxhand.render import Renderer

    hand = jh.default_hand()
    cam = fitting.video_camera(SIZE, SIZE, fov_deg=50)
    rng = np.random.default_rng(2)
    theta = np.clip(np.asarray(hand.dynamics.rest) + np.radians(rng.uniform(-20, 20, (4, 25))), np.asarray(hand.limits.lower),
                    np.asarray(hand.limits.upper))
    rest = np.asarray(hand.kinematics(jnp.zeros(25)).keypoints)
    roots = np.tile(np.eye(4), (4, 1, 1))
    for b in range(4):
        rot = Rotation.from_euler("xyz", [15 + 5 * b, 10 - 5 * b, 3 * b], degrees=True).as_matrix() @ np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]])
        roots[b, :3, :3] = rot
        roots[b, :3, 3] = np.array([0.0, 0.0, 0.4]) - rot @ rest.mean(0)
    conv = keypoint_convention("mediapipe21")
    px = np.asarray(jh.project(cam, conv.landmarks(hand.kinematics(jnp.asarray(theta), jnp.asarray(roots)), hand.skeleton))[0])
    verts = np.asarray(hand.posed_vertices(jnp.asarray(theta), jnp.asarray(roots)))
    with Renderer(SIZE, SIZE, samples=4) as r:
        images = np.stack([r.render(v, np.asarray(hand.faces), cam, outputs=("rgb",)).rgb for v in verts])
        own = np.stack([r.silhouette(v, np.asarray(hand.faces), cam) for v in verts])
    return hand, cam, theta, roots, px, images, own


def _own_masks(scene) -> fitting.HandMasks:
    """The renders' own masks cut like `segment_hands` cuts its crops."""
    hand, cam, theta, roots, px, images, own = scene
    boxes = np.array([fitting.hand_box(p) for p in px])
    masks = np.stack([jh.camera.crop_image(m, *b, size=(MASK_SIZE, MASK_SIZE)) >= 0.5 for m, b in zip(own, boxes)])
    return fitting.HandMasks(masks, boxes, np.ones(len(px), bool))


def test_hand_box_is_the_square_about_the_landmarks():
    px = np.array([[10.0, 20.0], [50.0, 40.0], [np.nan, np.nan], [30.0, 100.0]])
    x0, y0, w, h = fitting.hand_box(px)
    assert w == h == pytest.approx(1.6 * 80.0)
    assert (x0 + w / 2, y0 + h / 2) == pytest.approx((30.0, 60.0))
    with pytest.raises(ValueError, match="pixels"):
        fitting.hand_box(np.full((21, 2), np.nan))
    with pytest.raises(ValueError, match="coincide"):
        fitting.hand_box(np.ones((21, 2)))
    # a margin of NaN, 0 or less was reported as landmarks that coincide, a string failed in NumPy
    for margin in (np.nan, 0.0, -0.8, "0.8", True):
        with pytest.raises(ValueError, match=r"^margin: expected a finite number > 0"):
            fitting.hand_box(px, margin)
    # a NaN fill became whatever NaN casts to in uint8, 300 was clipped to 255, silently
    for fill in (np.nan, 300.0, -1.0, "white"):
        with pytest.raises(ValueError, match=r"^fill: expected None or a value in \[0, 255\]"):
            fitting.segment_hands(np.zeros((1, 32, 32, 3), np.uint8), px[None, :2], fill=fill)


def test_hand_masks_name_an_image_index_out_of_range():
    """An index past the images, or not an integer, raised NumPy's IndexError."""
    cam = fitting.video_camera(SIZE, SIZE, fov_deg=50)
    masks = fitting.HandMasks(np.zeros((2, MASK_SIZE, MASK_SIZE), bool), np.tile([10.0, 10.0, 100.0, 100.0], (2, 1)), np.ones(2, bool))
    assert masks.camera(-1, cam).width == MASK_SIZE
    for k in (2, -3, 1.0, "0"):
        with pytest.raises(ValueError, match=rf"^k: expected the index of one of the 2 images, got {k!r}"):
            masks.observation(k, cam)


def test_hand_masks_give_each_frame_its_camera_and_observation(scene):
    hand, cam, theta, roots, px, images, own = scene
    masks = _own_masks(scene)
    crop = masks.camera(0, cam)
    assert (crop.width, crop.height) == (MASK_SIZE, MASK_SIZE)
    # the crop's camera sees the hand where its mask has it
    from jaxhand.render import Renderer

    with Renderer(MASK_SIZE, MASK_SIZE) as r:
        seen = np.asarray(r.silhouette(np.asarray(hand.posed_vertices(jnp.asarray(theta[0]), jnp.asarray(roots[0]))), np.asarray(hand.faces), crop))
    assert (seen & masks.masks[0]).sum() / (seen | masks.masks[0]).sum() > 0.95
    obs = masks.observation(0, cam, px[0])
    assert obs.valid is not None and obs.valid.shape == (1, MASK_SIZE, MASK_SIZE) and not bool(obs.valid.all())
    assert masks.observation(0, cam).valid is None
    none = fitting.HandMasks(masks.masks, masks.boxes, np.array([True, False, True, True]))
    with pytest.raises(ValueError, match="no mask"):
        none.camera(1, cam)


def test_segment_hands_finds_the_rendered_hand(scene):
    pytest.importorskip("mediapipe")
    hand, cam, theta, roots, px, images, own = scene
    px = px.copy()
    px[3] = np.nan  # no landmarks: no mask
    got = fitting.segment_hands(images, px, fill=255.0)
    assert got.masks.shape == (4, MASK_SIZE, MASK_SIZE) and got.masks.dtype == bool
    np.testing.assert_array_equal(got.found, [True, True, True, False])
    assert not got.masks[3].any() and np.all(np.isnan(got.boxes[3]))
    ref = _own_masks(scene)
    for k in range(3):
        iou = (got.masks[k] & ref.masks[k]).sum() / (got.masks[k] | ref.masks[k]).sum()
        assert iou > 0.9, (k, iou)  # MediaPipe's model segments people; on a render, the hand
    with pytest.raises(ValueError, match="images"):
        fitting.segment_hands(images[:2], px)
    with pytest.raises(ValueError, match="pixels"):
        fitting.segment_hands(images, px[0])


@pytest.mark.slow
def test_tracking_with_masks_refits_each_frame_with_its_own(scene):
    """Noisy landmarks (4% of their spread) of four frames, three with a mask: those three are
    fitted again with it (`Track.masked`) and their angles come nearer the truth; the frame
    without keeps the batched fit's."""
    hand, cam, theta, roots, px, images, own = scene
    rng = np.random.default_rng(0)
    spread = np.sqrt(np.mean(np.sum((px - px.mean(1, keepdims=True)) ** 2, -1), axis=1))
    noisy = px + rng.normal(size=px.shape) * 0.04 * spread[:, None, None]
    lm = Landmarks(pixels=noisy, confidence=np.full((4, 21), 0.9), score=np.full(4, 0.9), side=np.full(4, "right"),
                   world=np.full((4, 21, 3), np.nan), found=np.ones(4, bool), image_size=np.tile([SIZE, SIZE], (4, 1)))
    full = _own_masks(scene)
    masks = fitting.HandMasks(full.masks, full.boxes, np.array([True, True, True, False]))
    plain = fitting.track_landmarks(lm, hand, cam, motion_deg=None)
    both = fitting.track_landmarks(lm, hand, cam, motion_deg=None, masks=masks)
    np.testing.assert_array_equal(both.masked, [True, True, True, False])
    np.testing.assert_allclose(both.frame_theta[3], plain.frame_theta[3], atol=1e-9)
    err = lambda tr: np.degrees(np.abs(tr.frame_theta[:3] - theta[:3])).mean()
    assert err(both) < err(plain), (err(plain), err(both))


def test_tracking_with_masks_rejects_masks_of_other_frames(scene):
    hand, cam, theta, roots, px, images, own = scene
    lm = Landmarks(pixels=px, confidence=np.full((4, 21), 0.9), score=np.full(4, 0.9), side=np.full(4, "right"),
                   world=np.full((4, 21, 3), np.nan), found=np.ones(4, bool), image_size=np.tile([SIZE, SIZE], (4, 1)))
    full = _own_masks(scene)
    with pytest.raises(ValueError, match="masks"):
        fitting.track_landmarks(lm, hand, cam, masks=full.masks)
    with pytest.raises(ValueError, match="masks"):
        fitting.track_landmarks(lm, hand, cam, masks=fitting.HandMasks(full.masks[:2], full.boxes[:2], full.found[:2]))
    with pytest.raises(ValueError, match="sequence"):
        fitting.track(iter(images), hand, cam, segment=True)
