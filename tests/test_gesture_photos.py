"""MediaPipe's landmarks on photographs of a real hand (tests/data/mediapipe_gestures.json: its
own test images thumb up, pointing up, victory, fist, two of them also rotated) fitted with the
hand's placement and size unknown: the fit reads each gesture's fingers right."""

import json
from pathlib import Path

import numpy as np
import pytest

import jaxhand as jh
from jaxhand import fitting
from jaxhand.skeleton import DOF_NAMES

DATA = json.loads((Path(__file__).parent / "data" / "mediapipe_gestures.json").read_text())["gestures"]
NAMES = list(DATA)
SIZE = 1000  # the images are square (tests/data/README.md); pixels = normalized x, y times SIZE
# which of index, middle, ring, little each gesture flexes
FLEXED = {"thumb_up": "IMRL", "thumb_up_rotated": "IMRL", "pointing_up": "MRL", "pointing_up_rotated": "MRL", "victory": "RL", "fist": "IMRL"}


def flexion_sums_deg(theta) -> np.ndarray:
    """(N, 4) each finger's MCP + PIP + DIP flexion [deg] (index, middle, ring, little)."""
    t = np.degrees(np.asarray(theta))
    return np.stack([t[:, [DOF_NAMES.index(f + j) for j in ("2x", "3x", "4x")]].sum(1) for f in "IMRL"], axis=1)


@pytest.fixture(scope="module")
def fit():
    pixels = np.array([DATA[k]["normalized"] for k in NAMES])[:, None, :, :2] * SIZE
    camera = fitting.video_camera(SIZE, SIZE, fov_deg=50.0)
    obs = fitting.Observations(keypoints_2d=fitting.Keypoints2DObs(pixels, camera, convention="mediapipe21"))
    # pointing-up rotated takes 49 steps (its curled fingers lie between two basins of nearly
    # equal cost; 30 a round, the default, report max steps reached)
    return fitting.fit_pose(jh.default_hand(), obs, root="estimate", shape="scale", max_steps=100)


def test_every_finger_of_every_gesture_reads_right(fit):
    sums = flexion_sums_deg(fit.theta)
    for name, row in zip(NAMES, sums):
        for finger, total in zip("IMRL", row):
            if finger in FLEXED[name]:
                assert total > 100, (name, finger, row)
            else:
                assert total < 90, (name, finger, row)
    assert np.all(np.asarray(fit.converged))
    assert np.all(np.asarray(fit.keypoint_rms_px) < 25)  # of a hand about 400 px tall


def test_a_rotated_photograph_gives_the_same_thumb_up(fit):
    theta = np.degrees(np.asarray(fit.theta))
    a, b = NAMES.index("thumb_up"), NAMES.index("thumb_up_rotated")
    assert np.abs(theta[a] - theta[b]).mean() < 2.0
