"""Real hand postures nobody here made: 110 poses of one person's hands tracked by an Oculus
Quest (Handy.js's pose library, MIT; `tests/data/handy_poses.json`, its README says where
from), read as our 25 angles.

`joints()` gives the tracked joint positions as a right hand (the left hand's poses mirrored
across the wrist frame's x = 0 plane: WebXR's joint spaces of the two hands are mirror images),
in metres in the wrist's frame. `fit_angles()` reads each pose as our angles, placement and
per-bone lengths: `fit_pose` on the 25 joints as 3-D keypoints (``"webxr25"``), root and bones
estimated, the noise level given as the source's 1 mm rounding, no energy prior. The Quest's
skeleton is not ours (its tips lie about twice as far beyond the last joint, its metacarpal
joints 40% farther from the wrist), so the bones' prior is widened to ``bone_sigma=0.3``; with
the default 0.1 the fit leaves 3.2 mm and 7 mm at the tips (see `real_observations.py`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "handy_poses.json"
BONE_SIGMA = 0.3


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


def fit_angles(hand, points: np.ndarray, *, bone_sigma: float = BONE_SIGMA, max_steps: int | None = None):
    """One batched `fit_pose` of (N, 25, 3) joint positions: angles, root and bones."""
    from jaxhand import fitting

    obs = fitting.Observations(keypoints_3d=fitting.Keypoints3DObs(points, noise=0.001))
    return fitting.fit_pose(hand, obs, root="estimate", shape="bones", prior=None, bone_sigma=bone_sigma, max_steps=max_steps)


def fitted_keypoints(fit) -> np.ndarray:
    """(N, 25, 3) keypoints of a batched fit (its skeleton is batched: one per pose)."""
    import jax

    import jaxhand as jh

    return np.asarray(jax.vmap(lambda s, t, r: jh.forward_kinematics(s, t, r).keypoints)(fit.skeleton, fit.theta, fit.root))
