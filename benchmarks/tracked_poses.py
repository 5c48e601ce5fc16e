"""Real hand postures nobody here made: 110 poses of one person's hands tracked by an Oculus
Quest (Handy.js's pose library, MIT; `tests/data/handy_poses.json`, its README says where
from), read as our 25 angles.

`joints()` gives the tracked joint positions as a right hand (the left hand's poses mirrored
across the wrist frame's x = 0 plane: WebXR's joint spaces of the two hands are mirror images),
in metres in the wrist's frame. `fit_angles()` reads each pose as our angles and placement the
way a user with position-only tracker joints would: the person's skeleton measured once from all
the poses (`jaxhand.webxr.measured_skeleton`: the mean length of every bone; both hands of one
person), then `fit_pose` on the 25 joints as 3-D keypoints (``"webxr25"``) with that skeleton
held, root estimated, the noise level given as the source's 1 mm rounding, no energy prior, and
the plain least-squares loss (a tracker's joints hold no outliers; a robust loss at 1 mm gives up
on a folded finger our joints cannot bend exactly like the Quest's, see `real_observations.py`).
The Quest's skeleton is not ours: its metacarpal joints lie 40% farther from the wrist. Its
tips, like ours, are the ends of the fingers, 21-25 mm beyond the last joint (within 8% of ours).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "handy_poses.json"
FIT_OPTIONS = dict(root="estimate", shape="known", prior=0.0, loss="l2")  # prior=0: no energy prior (None is the default one)


def joints() -> tuple[np.ndarray, list[str]]:
    """(110, 25, 3) tracked joint positions [m] as a right hand, and each pose's name
    (``"right:asl a"``, ``"left:asl a"``, ...)."""
    data = json.loads(DATA.read_text(encoding="utf-8"))
    points, names = [], []
    for pose in data["poses"]:
        x = np.asarray(pose["joints_mm"], np.float64) / 1000.0
        if pose["hand"] == "left":
            x[:, 0] = -x[:, 0]
        points.append(x)
        names.append(f"{pose['hand']}:{pose['names'][0]}")
    return np.stack(points), names


def subject_hand(hand, points: np.ndarray):
    """`hand` with the skeleton measured from (N, 25, 3) joint positions (for keypoint fits: its
    surface is not reshaped)."""
    import equinox as eqx

    from jaxhand.webxr import measured_skeleton

    return eqx.tree_at(lambda h: h.skeleton, hand, measured_skeleton(points, hand.skeleton.side, skeleton=hand.skeleton))


def fit_angles(hand, points: np.ndarray, **options):
    """One batched `fit_pose` of (N, 25, 3) joint positions with the measured skeleton; returns
    the fit and the subject's hand."""
    from jaxhand import fitting

    subject = subject_hand(hand, points)
    obs = fitting.Observations(keypoints_3d=fitting.Keypoints3DObs(points, noise=0.001))
    return fitting.fit_pose(subject, obs, **{**FIT_OPTIONS, **options}), subject


def fitted_keypoints(fit) -> np.ndarray:
    """(N, 25, 3) keypoints of a batched fit (its skeleton one per pose, or one for all)."""
    import jax

    import jaxhand as jh

    fk = lambda s, t, r: jh.forward_kinematics(s, t, r).keypoints  # noqa: E731
    batched = fit.skeleton.offsets.ndim == 3
    return np.asarray(jax.vmap(fk, in_axes=(0 if batched else None, 0, 0))(fit.skeleton, fit.theta, fit.root))
