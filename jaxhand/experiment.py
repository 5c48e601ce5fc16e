"""The paper's experiment (§4): animate the hand from key angles of the thumb and the middle
finger only, every other angle supplied by the dynamic model.

Two ways to drive the same experiment, both from the paper:

- ``mode="angles"``: the key angles of the thumb and middle-finger DOF are interpolated between
  keyframes and held; the other 15 DOF come from `complete_posture` (minimum energy with the
  driven angles known). This is what the paper's GUI did.
- ``mode="inputs"``: sparse direct inputs τ̂ on the thumb and middle-finger DOF (ramped between
  keyframes); the whole posture is `natural_posture` (eq. 7).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .dynamics import Dynamics, default_dynamics
from .equilibrium import complete_posture, natural_posture
from .files import atomic_path
from .kinematics import forward_kinematics
from .limits import JointLimits, default_limits
from .skeleton import DOF_NAMES, KEYPOINT_NAMES, N_DOF, Skeleton, default_skeleton, dof_index

DRIVEN_DOF: tuple[str, ...] = tuple(n for n in DOF_NAMES if n[0] in "TM")
"""The DOF the paper's experiment assigns: the thumb's and the middle finger's."""

# Keyframes of the driven angles [deg]: the middle finger curls fully while the thumb opposes,
# then both open again. (The paper shows two frames of such an animation, Figs. 6-7.)
KEY_ANGLES_DEG: tuple[dict[str, float], ...] = (
    {},
    {"M2x": 45.0, "M3x": 50.0, "M4x": 30.0, "T1x": 20.0, "T1z": 10.0, "T2x": 20.0, "T3x": 25.0},
    {"M2x": 80.0, "M3x": 95.0, "M4x": 60.0, "T1x": 40.0, "T1z": 20.0, "T2x": 40.0, "T3x": 50.0},
    {"M2x": 20.0, "M3x": 30.0, "M4x": 15.0, "T1x": 10.0, "T2x": 10.0, "T3x": 20.0},
    {},
)
# Direct inputs [N·m] for the "inputs" mode: the same motion expressed as forces.
KEY_INPUTS: tuple[dict[str, float], ...] = (
    {},
    {"M2x": 0.6, "M3x": 0.6, "T1x": 0.3, "T2x": 0.3, "T3x": 0.2},
    {"M2x": 1.3, "M3x": 1.4, "T1x": 0.6, "T1z": 0.3, "T2x": 0.6, "T3x": 0.4},
    {"M2x": 0.3, "M3x": 0.4, "T1x": 0.1, "T2x": 0.1},
    {},
)


class Experiment(eqx.Module):
    """Frames of the paper's experiment.

    **Fields:** `theta` (F, 25) [rad]; `driven` (25,) bool, the assigned DOF; `key_values`
    (F, 25) the interpolated key angles [rad] (mode "angles") or inputs [N·m] (mode "inputs");
    `keypoints` (F, 25, 3) joint and tip positions [m] in WebXR order; `mode` (static).
    """

    theta: jax.Array
    driven: jax.Array
    key_values: jax.Array
    keypoints: jax.Array
    mode: str = eqx.field(static=True)


def interpolate_keys(keys: tuple[dict[str, float], ...], n_frames: int, names=DRIVEN_DOF) -> np.ndarray:
    """(n_frames, len(names)) values eased (cosine) between consecutive keyframes, which are
    evenly spaced over the sequence; a DOF missing from a key is 0 there."""
    if n_frames < 2:
        raise ValueError(f"n_frames: expected at least 2, got {n_frames}")
    table = np.array([[k.get(n, 0.0) for n in names] for k in keys], float)
    s = np.linspace(0.0, len(keys) - 1, n_frames)
    i = np.minimum(np.floor(s).astype(int), len(keys) - 2)
    u = s - i
    ease = 0.5 - 0.5 * np.cos(np.pi * u)
    return table[i] * (1 - ease[:, None]) + table[i + 1] * ease[:, None]


def paper_experiment(
    n_frames: int = 48,
    *,
    mode: Literal["angles", "inputs"] = "angles",
    skeleton: Skeleton | None = None,
    dynamics: Dynamics | None = None,
    limits: JointLimits | None = None,
) -> Experiment:
    """Run the paper's experiment on a skeleton: thumb and middle finger driven, the rest
    from the model (see the module docstring). Uses the default hand's parts unless given."""
    skeleton = skeleton or default_skeleton()
    dynamics = dynamics or default_dynamics()
    limits = limits or default_limits()
    driven = np.zeros(N_DOF, bool)
    idx = [dof_index(n) for n in DRIVEN_DOF]
    driven[idx] = True
    values = np.zeros((n_frames, N_DOF))
    if mode == "angles":
        values[:, idx] = np.deg2rad(interpolate_keys(KEY_ANGLES_DEG, n_frames))
        theta = complete_posture(dynamics, jnp.broadcast_to(jnp.asarray(driven), values.shape), jnp.asarray(values), limits=limits)
    elif mode == "inputs":
        values[:, idx] = interpolate_keys(KEY_INPUTS, n_frames)
        theta = natural_posture(dynamics, jnp.asarray(values), limits=limits)
    else:
        raise ValueError(f"mode: expected 'angles' or 'inputs', got {mode!r}")
    keypoints = forward_kinematics(skeleton, theta).keypoints
    return Experiment(theta, jnp.asarray(driven), jnp.asarray(values), keypoints, mode)


def _atomic(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        write(tmp)


def experiment_files(stem: str = "skeleton") -> dict[str, str]:
    """The names of the files `save_experiment` writes, by kind (``json``, ``npz``, ``plot``)."""
    return {"json": f"{stem}_angles.json", "npz": f"{stem}_postures.npz", "plot": f"{stem}_sticks.png"}


def save_experiment(exp: Experiment, out_dir: str | os.PathLike, stem: str = "skeleton") -> dict[str, Path]:
    """Write ``<stem>_angles.json`` (degrees, by DOF name, per frame), ``<stem>_postures.npz``
    (theta [rad], keypoints [m]) and ``<stem>_sticks.png`` (a stick figure of a few frames)."""
    out = Path(out_dir)
    theta = np.asarray(exp.theta)
    keypoints = np.asarray(exp.keypoints)
    payload = {
        "mode": exp.mode,
        "units": {"angles": "degrees", "keypoints": "metres"},
        "dof_names": list(DOF_NAMES),
        "driven": [n for n, d in zip(DOF_NAMES, np.asarray(exp.driven)) if d],
        "keypoint_names": list(KEYPOINT_NAMES),
        "frames": [
            {"angles_deg": dict(zip(DOF_NAMES, np.round(np.rad2deg(t), 4).tolist())), "keypoints": np.round(k, 6).tolist()}
            for t, k in zip(theta, keypoints)
        ],
    }
    paths = {kind: out / name for kind, name in experiment_files(stem).items()}

    def write_json(tmp):
        with open(tmp, "w") as f:
            json.dump(payload, f, indent=1)

    def write_npz(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, theta=theta, keypoints=keypoints, driven=np.asarray(exp.driven), dof_names=np.array(DOF_NAMES))

    _atomic(paths["json"], write_json)
    _atomic(paths["npz"], write_npz)
    _atomic(paths["plot"], lambda tmp: plot_sticks(keypoints, tmp, driven=np.asarray(exp.driven)))
    return paths


def plot_sticks(keypoints: np.ndarray, path, *, n_panels: int = 6, driven=None) -> None:
    """A matplotlib stick figure of `n_panels` frames of (F, 25, 3) keypoints, saved to `path`."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    frames = np.linspace(0, len(keypoints) - 1, min(n_panels, len(keypoints))).round().astype(int)
    fig = plt.figure(figsize=(3.2 * len(frames), 3.6))
    chains = [[0, 1, 2, 3, 4]] + [[0] + list(range(5 + 5 * f, 10 + 5 * f)) for f in range(4)]
    colors = ["tab:red", "tab:gray", "tab:blue", "tab:gray", "tab:gray"]
    lo, hi = keypoints.reshape(-1, 3).min(0), keypoints.reshape(-1, 3).max(0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2
    for p, f in enumerate(frames):
        ax = fig.add_subplot(1, len(frames), p + 1, projection="3d")
        for chain, c in zip(chains, colors):
            pts = keypoints[f, chain]
            ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], "-o", color=c, ms=2.5, lw=2)
        for i, a in enumerate("xyz"):
            getattr(ax, f"set_{a}lim")(centre[i] - half, centre[i] + half)
        ax.view_init(elev=20, azim=-60)
        ax.set_title(f"frame {f}", fontsize=9)
        ax.set(xticks=[], yticks=[], zticks=[])
    fig.suptitle("Thumb (red) and middle (blue) driven; the rest from the model", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90, format="png")
    plt.close(fig)
