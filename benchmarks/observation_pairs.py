"""Paired data for detector studies: renders of the default hand with MediaPipe's landmarks and
the ground truth that made them.

Each posture is a few known angles (20-90 degree flexions of one finger, of all of them, fists,
pinches, pointing, spreads, mixtures) completed by the model (`complete_posture` with the joint
limits). Each is seen from the palm side and from the back, turned about the hand's centre by a
random rotation of up to 60 degrees, at a random distance of 0.3-0.6 m, by one pinhole camera
(384 x 384 px, 50 degrees field of view) that sits at the world origin looking along +z (the
world frame *is* the OpenCV camera frame). Rendered with the moderngl `Renderer` (4x MSAA),
detected by MediaPipe Hands (`jaxhand.fitting.detect_landmarks`, static images).

Two splits with different postures (drawn from different seeds): ``"calibration"`` (for a
landmark-offset calibration) and ``"evaluation"`` (for `benchmarks/real_observations.py`). The
arrays are regenerated on demand (about 0.1 s a frame) and cached under
``jaxhand.hand.cache_dir() / "observation_pairs"``; nothing generated is kept in git.

Fields of `paired_data` (N frames, MediaPipe's 21-landmark order for the detections, WebXR's
25-keypoint order for the truth):

- ``theta`` (N, 25) [rad], ``root`` (N, 4, 4): the posture and the hand's rigid transform
  (`forward_kinematics`' ``root``); ``posture_id`` (N,), ``posture_name`` (N,), ``view`` (N,)
  ``"palm"`` / ``"back"``, ``distance`` (N,) [m], ``tilt_deg`` (N,) the random rotation;
- ``intrinsics`` (4,) ``(fx, fy, cx, cy)`` [px], ``world_to_camera`` (4, 4) (identity),
  ``size`` (2,) ``(width, height)``;
- ``keypoints_3d`` (N, 25, 3) [m] and ``keypoints_2d`` (N, 25, 2) [px]: the true joints and
  tips, and their projections;
- ``landmarks`` (N, 21, 2) [px], ``landmarks_world`` (N, 21, 3) [m], ``score`` (N,),
  ``side`` (N,), ``found`` (N,): MediaPipe's detections (NaN where none).

Run ``python benchmarks/observation_pairs.py [--split evaluation] [--postures 48]`` to build
(or load) a split and print its detection rate.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402

SIZE = 384
FOV_Y_DEG = 50.0
MAX_TILT_DEG = 60.0
DISTANCE = (0.3, 0.6)
CATEGORIES = ("flex_one", "flex_all", "fist", "pinch", "point", "spread", "thumb", "mixed")
SEEDS = {"calibration": 1, "evaluation": 2}
VERSION = 1  # bump when the recipe changes (the cache key includes it)


def _u(rng, lo, hi):
    return float(rng.uniform(lo, hi))


def _known(category: str, rng) -> dict[str, float]:
    """Known angles [deg] of one posture of `category` (the rest completed by the model)."""
    fingers = "IMRL"
    k: dict[str, float] = {}
    if category == "flex_one":
        f = fingers[rng.integers(4)]
        mcp, pip = _u(rng, 20, 90), _u(rng, 20, 90)
        k.update({f"{f}2x": mcp, f"{f}3x": pip, f"{f}4x": 0.6 * pip})
    elif category == "flex_all":
        mcp, pip = _u(rng, 20, 90), _u(rng, 20, 90)
        for f in fingers:
            k.update({f"{f}2x": mcp + _u(rng, -5, 5), f"{f}3x": pip + _u(rng, -5, 5), f"{f}4x": 0.6 * pip})
    elif category == "fist":
        for f in fingers:
            k.update({f"{f}2x": _u(rng, 70, 90), f"{f}3x": _u(rng, 80, 100), f"{f}4x": _u(rng, 45, 70)})
        k.update({"T1x": _u(rng, 20, 40), "T2x": _u(rng, 30, 55), "T3x": _u(rng, 20, 60)})
    elif category == "pinch":
        k.update({"T1x": _u(rng, 15, 40), "T1z": _u(rng, 0, 30), "T2x": _u(rng, 20, 45), "T3x": _u(rng, 20, 50)})
        k.update({"I2x": _u(rng, 30, 65), "I3x": _u(rng, 30, 70), "I4x": _u(rng, 20, 45)})
    elif category == "point":
        k.update({"I2x": _u(rng, 0, 15), "I3x": _u(rng, 0, 15), "I4x": _u(rng, 0, 10)})
        for f in "MRL":
            k.update({f"{f}2x": _u(rng, 60, 90), f"{f}3x": _u(rng, 70, 100), f"{f}4x": _u(rng, 40, 70)})
        k.update({"T2x": _u(rng, 20, 50), "T3x": _u(rng, 20, 50)})
    elif category == "spread":
        k.update({"I2z": -_u(rng, 8, 20), "R2z": _u(rng, 5, 15), "L2z": _u(rng, 10, 20), "T1z": -_u(rng, 10, 30)})
        for f in fingers:
            k[f"{f}2x"] = _u(rng, 0, 30)
    elif category == "thumb":
        k.update({"T1x": _u(rng, 20, 50), "T1z": _u(rng, -20, 40), "T2x": _u(rng, 20, 60), "T3x": _u(rng, 20, 80)})
    elif category == "mixed":
        for f in fingers:
            k.update({f"{f}2x": _u(rng, 20, 90), f"{f}3x": _u(rng, 20, 90)})
        k.update({"T2x": _u(rng, 0, 50), "T3x": _u(rng, 0, 60)})
    else:
        raise ValueError(f"unknown posture category {category!r}")
    return k


def postures(n: int, seed: int):
    """`n` postures cycling through `CATEGORIES`: theta (n, 25) [rad] and their names."""
    import jax
    import jax.numpy as jnp

    import jaxhand as jh

    hand = jh.default_hand()
    rng = np.random.default_rng(seed)
    masks, values, names = [], [], []
    for i in range(n):
        cat = CATEGORIES[i % len(CATEGORIES)]
        known = _known(cat, rng)
        mask, vals = jh.known_angles({name: math.radians(v) for name, v in known.items()})
        # hold the known angles inside the joint limits (the completion respects them too)
        lo, hi = np.asarray(hand.limits.lower), np.asarray(hand.limits.upper)
        masks.append(np.asarray(mask))
        values.append(np.clip(np.asarray(vals), lo, hi))
        names.append(f"{cat}_{i:03d}")
    theta = jax.vmap(hand.complete)(jnp.asarray(np.stack(masks)), jnp.asarray(np.stack(values)))
    return np.asarray(theta, np.float64), names


def _view_rotation(view: str) -> np.ndarray:
    """Rotation taking the default hand's axes (fingers along world -y, palm facing -x) to the
    camera's: fingers up in the image (-y), palm (``"palm"``) or back (``"back"``) to the camera."""
    if view == "palm":
        r = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # -x -> -z (toward the camera)
    elif view == "back":
        r = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # -x -> +z (away from it)
    else:
        raise ValueError(view)
    assert np.isclose(np.linalg.det(r), 1.0)
    return r


def _random_rotation(rng, max_deg: float) -> tuple[np.ndarray, float]:
    from scipy.spatial.transform import Rotation

    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = math.radians(rng.uniform(0.0, max_deg))
    return Rotation.from_rotvec(angle * axis).as_matrix(), math.degrees(angle)


def camera():
    """The benchmark's camera: at the origin, looking along +z, 384 x 384 px, 50 deg fov."""
    import jaxhand as jh

    f = 0.5 * SIZE / math.tan(math.radians(FOV_Y_DEG) / 2)
    return jh.Camera(np.array([f, f, SIZE / 2, SIZE / 2]), np.eye(4), SIZE, SIZE, near=0.05, far=2.0)


def _roots(theta: np.ndarray, views: tuple[str, ...], seed: int):
    """Per (posture, view): a root that shows the whole hand inside the image."""
    import jax.numpy as jnp

    import jaxhand as jh

    hand = jh.default_hand()
    cam = camera()
    kp_local = np.asarray(hand.kinematics(jnp.asarray(theta)).keypoints)  # (P, 25, 3), default frame
    rng = np.random.default_rng(10_000 + seed)
    rows = []
    for p in range(theta.shape[0]):
        centre = kp_local[p].mean(0)
        for view in views:
            for _ in range(50):
                tilt, tilt_deg = _random_rotation(rng, MAX_TILT_DEG)
                dist = _u(rng, *DISTANCE)
                rot = tilt @ _view_rotation(view)
                root = np.eye(4)
                root[:3, :3] = rot
                root[:3, 3] = np.array([0.0, 0.0, dist]) - rot @ centre
                uv = np.asarray(jh.project(cam, kp_local[p] @ rot.T + root[:3, 3])[0])
                if np.all((uv > 12) & (uv < SIZE - 12)):
                    break
            rows.append((p, view, dist, tilt_deg, root))
    return rows


def generate(split: str, n_postures: int, views: tuple[str, ...] = ("palm", "back"), *, progress: bool = True) -> dict:
    """Render and detect one split (see the module docstring); no cache."""
    import jax.numpy as jnp

    import jaxhand as jh
    from jaxhand.fitting import LandmarkDetector
    from jaxhand.render import Renderer

    seed = SEEDS[split]
    theta_p, names = postures(n_postures, seed)
    rows = _roots(theta_p, views, seed)
    hand = jh.default_hand()
    cam = camera()
    theta = theta_p[[r[0] for r in rows]]
    root = np.stack([r[4] for r in rows])
    kin = hand.kinematics(jnp.asarray(theta), jnp.asarray(root))
    kp3 = np.asarray(kin.keypoints)
    kp2 = np.asarray(jh.project(cam, jnp.asarray(kp3))[0])
    verts = np.asarray(hand.posed_vertices(jnp.asarray(theta), jnp.asarray(root)))
    faces = np.asarray(hand.faces)
    iterator = range(len(rows))
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(iterator, desc=f"{split}: render + MediaPipe", unit="frame")
    lm, lmw, score, side = [], [], [], []
    with Renderer(SIZE, SIZE, samples=4) as renderer, LandmarkDetector() as detector:
        res = None
        for i in iterator:
            res = renderer.render(verts[i], faces, cam, outputs=("rgb",), out=res)
            p, s, sd, w = detector.detect_one(res.rgb, i)
            lm.append(p)
            lmw.append(w)
            score.append(s)
            side.append(sd)
    score = np.asarray(score)
    return {
        "theta": theta,
        "root": root,
        "posture_id": np.asarray([r[0] for r in rows]),
        "posture_name": np.asarray([names[r[0]] for r in rows]),
        "view": np.asarray([r[1] for r in rows]),
        "distance": np.asarray([r[2] for r in rows]),
        "tilt_deg": np.asarray([r[3] for r in rows]),
        "intrinsics": np.asarray(cam.intrinsics),
        "world_to_camera": np.asarray(cam.world_to_camera),
        "size": np.array([SIZE, SIZE]),
        "keypoints_3d": kp3,
        "keypoints_2d": kp2,
        "landmarks": np.stack(lm),
        "landmarks_world": np.stack(lmw),
        "score": score,
        "side": np.asarray(side),
        "found": score > 0,
    }


def render_images(data: dict, indices) -> np.ndarray:
    """Re-render frames of a split (uint8 (n, 384, 384, 3)), e.g. to time a detector on them."""
    import jax.numpy as jnp

    import jaxhand as jh
    from jaxhand.render import Renderer

    hand = jh.default_hand()
    idx = np.asarray(indices)
    verts = np.asarray(hand.posed_vertices(jnp.asarray(data["theta"][idx]), jnp.asarray(data["root"][idx])))
    out = np.empty((len(idx), SIZE, SIZE, 3), np.uint8)
    with Renderer(SIZE, SIZE, samples=4) as renderer:
        for i, v in enumerate(verts):
            out[i] = renderer.render(v, np.asarray(hand.faces), camera(), outputs=("rgb",)).rgb
    return out


def flexion_video(subject=None, frames_per_finger: int = 24, *, size: int = SIZE, distance: float = 0.4, seed: int = 0,
                  peak_deg: float = 45.0, abduction_deg: float = 10.0):
    """A rendered video of a slow flexion cycle of every finger in turn (thumb first), the palm
    toward the camera, turned by a fixed 20-degree tilt.

    Each cycle drives the finger's base joint (`jaxhand.fitting.track_dynamics.BASE_DOF`: the
    MCP of a finger, the CMC of the thumb) by a direct input ramping as ``sin(π·phase)``, sized
    by the joint's own response so that its flexion peaks `peak_deg` beyond the relaxed hand
    (the MCPs from 45 to 90 deg), with an abduction input swinging it by ±`abduction_deg`; the
    other angles are the subject's natural posture (no joint limits, so that the driven-angle
    completion of the dynamics fit is exact). (An input of a fixed multiple of the joint's
    stiffness moved the middle and ring fingers' MCPs by about 1 deg: their springs are weak
    beside their couplings.)

    **Returns:** ``(frames (N, size, size, 3) uint8, theta (N, 25) [rad], root (4, 4), camera,
    subject)``; `subject` is the `Dynamics` (default: `jaxhand.default_dynamics()` with its
    springs and gains perturbed log-normally by 20%).
    """
    import jax
    import jax.numpy as jnp

    import jaxhand as jh
    from jaxhand.fitting import sample_dynamics
    from jaxhand.fitting.track_dynamics import BASE_DOF
    from jaxhand.render import Renderer
    from jaxhand.skeleton import DOF_NAMES, FINGERS

    hand = jh.default_hand()
    if subject is None:
        subject = sample_dynamics(hand.dynamics, jax.random.key(seed), spread=0.2, slope_spread=0.0)
    # the natural posture is linear in the input (no limits): θ = θ(0) + H⁻¹ τ̂
    response = np.diagonal(np.linalg.inv(np.asarray(subject.hessian(), np.float64)))
    taus = []
    for f in FINGERS:
        phase = np.linspace(0.0, 1.0, frames_per_finger)
        tau = np.zeros((frames_per_finger, 25))
        x, z = (DOF_NAMES.index(n) for n in BASE_DOF[f])
        tau[:, x] = np.sin(np.pi * phase) * math.radians(peak_deg) / response[x]
        tau[:, z] = np.sin(2 * np.pi * phase) * math.radians(abduction_deg) / response[z]
        taus.append(tau)
    theta = np.asarray(jh.natural_posture(subject, jnp.asarray(np.concatenate(taus))), np.float64)
    f = 0.5 * size / math.tan(math.radians(FOV_Y_DEG) / 2)
    cam = jh.Camera(np.array([f, f, size / 2, size / 2]), np.eye(4), size, size, near=0.05, far=2.0)
    from scipy.spatial.transform import Rotation

    rest = np.asarray(hand.kinematics(jnp.zeros(25)).keypoints)
    rot = Rotation.from_rotvec(np.radians(20.0) * np.array([1.0, 0.5, 0.0]) / math.sqrt(1.25)).as_matrix() @ _view_rotation("palm")
    root = np.eye(4)
    root[:3, :3] = rot
    root[:3, 3] = np.array([0.0, 0.0, distance]) - rot @ rest.mean(0)
    verts = np.asarray(hand.posed_vertices(jnp.asarray(theta), jnp.asarray(root)))
    out = np.empty((len(theta), size, size, 3), np.uint8)
    with Renderer(size, size, samples=4) as renderer:
        for i, v in enumerate(verts):
            out[i] = renderer.render(v, np.asarray(hand.faces), cam, outputs=("rgb",)).rgb
    return out, theta, root, cam, subject


def _cache_file(split: str, n_postures: int, views: tuple[str, ...]) -> Path:
    import jax

    import jaxhand as jh
    from jaxhand.hand import cache_dir

    # the postures are completions under the default hand's dynamics and limits, the truth its
    # skeleton's joints and tips, the renders its surface: key on them, so that a new default
    # (e.g. the posture prior, or the fingertips) regenerates the split (5 digits, 1e-5 absolute:
    # the same key with and without float64)
    hand = jh.default_hand()
    leaves = jax.tree_util.tree_leaves((hand.dynamics, hand.limits, hand.skeleton, hand.surface.vertices))
    model = ",".join(f"{v:.5g}" for leaf in leaves for v in np.round(np.asarray(leaf, np.float64), 5).ravel() + 0.0)
    key = json.dumps([VERSION, split, n_postures, list(views), SIZE, FOV_Y_DEG, MAX_TILT_DEG, DISTANCE, CATEGORIES,
                      hashlib.sha1(model.encode()).hexdigest()])
    digest = hashlib.sha1(key.encode()).hexdigest()[:12]
    return cache_dir() / "observation_pairs" / f"{split}_{n_postures}_{digest}.npz"


def paired_data(split: str = "evaluation", n_postures: int = 48, views: tuple[str, ...] = ("palm", "back"), *, cache: bool = True) -> dict:
    """One split, from the cache or generated (see the module docstring)."""
    if split not in SEEDS:
        raise ValueError(f"split: expected one of {sorted(SEEDS)}, got {split!r}")
    path = _cache_file(split, n_postures, tuple(views))
    if cache and path.is_file():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    data = generate(split, n_postures, tuple(views))
    if cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, **data)
        os.replace(tmp, path)
    return data


def main(argv: list[str]) -> None:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", choices=sorted(SEEDS), default="evaluation")
    parser.add_argument("--postures", type=int, default=48)
    parser.add_argument("--out", default=None, help="also save the arrays to this .npz")
    args = parser.parse_args(argv)
    data = paired_data(args.split, args.postures)
    n = len(data["found"])
    print(f"{args.split}: {args.postures} postures, {n} frames, MediaPipe found a hand in {data['found'].sum()} ({data['found'].mean():.0%})")
    sides = dict(zip(*np.unique(data["side"][data["found"]], return_counts=True)))
    print(f"  sides reported: {sides}")
    if args.out:
        np.savez_compressed(args.out, **data)
        print(f"  wrote {args.out}")


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    import jax

    jax.config.update("jax_enable_x64", True)  # as the benchmarks that use the splits
    main(sys.argv[1:])
