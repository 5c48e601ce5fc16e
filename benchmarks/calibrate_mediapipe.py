"""Calibrate the shipped ``"mediapipe21"`` keypoint convention: where MediaPipe Hands puts its
21 landmarks on the default hand.

Data: `observation_pairs`' ``"calibration"`` split (renders of the default hand at known
postures and placements, palm and back views, MediaPipe's detections), whose postures are
disjoint from the ``"evaluation"`` split that `benchmarks/real_observations.py` scores on.
`jaxhand.fitting.calibrate_convention` fits each landmark's offset in its anchor joint's frame
and its blend toward its partner joint (a robust loss, weak priors toward zero offset), from the
frames where MediaPipe found the hand and named the right side.

Then `jaxhand.fitting.calibrate_spread` fits the same frames as a user would (root and size
estimated) and measures by how much their errors overrun the spread `fit_pose` reports (the
convention's `spread` factors: root, angles, size); their coverage is checked on the
evaluation split.

Writes the calibrated convention into ``fitting/data/keypoint_conventions.json`` (the other
conventions untouched) and prints each landmark's RMS error before and after, on the
calibration split and on the evaluation split (held out).

Run: ``python benchmarks/calibrate_mediapipe.py [--dry-run]``.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402
import observation_pairs as pairs  # noqa: E402

import jaxhand as jh  # noqa: E402
from jaxhand import fitting  # noqa: E402
from jaxhand.fitting.keypoint_conventions import keypoint_convention  # noqa: E402

DATA = ROOT / "fitting" / "data" / "keypoint_conventions.json"
N_CALIBRATION = 64
N_EVALUATION = 48


def _usable(data: dict) -> np.ndarray:
    return data["found"] & (data["side"] == "right")


def landmark_rms(hand, conv, data, idx) -> np.ndarray:
    """(21,) RMS pixel error of the convention's landmarks at the true postures."""
    cam = pairs.camera()
    kin = hand.kinematics(data["theta"][idx], data["root"][idx])
    lm = conv.landmarks(kin, hand.skeleton)
    uv = np.asarray(jh.project(cam, lm)[0])
    err = np.linalg.norm(uv - data["landmarks"][idx], axis=-1)
    return np.sqrt(np.nanmean(err**2, axis=0))


def main(argv: list[str]) -> None:
    hand = jh.default_hand()
    cal = pairs.paired_data("calibration", N_CALIBRATION)
    ev = pairs.paired_data("evaluation", N_EVALUATION)
    idx = np.flatnonzero(_usable(cal))
    shipped = keypoint_convention("mediapipe21")
    start = shipped.replace(offsets=np.zeros((len(shipped), 3)), blend=np.zeros(len(shipped)), noise=None)  # from the joint centres
    text = (
        f"calibrate_convention on {len(idx)} renders of the default hand (benchmarks/observation_pairs.py, "
        f"calibration split: {N_CALIBRATION} postures, palm and back views, 384 px, MediaPipe Hands "
        "0.10.21 full model, static images), from the joint centres; robust (Cauchy) loss, offset prior 3 cm; "
        "spread factors by calibrate_spread on the same frames (95% coverage); benchmarks/calibrate_mediapipe.py"
    )
    res = fitting.calibrate_convention(hand, start, cal["theta"][idx], roots=cal["root"][idx], pixels=cal["landmarks"][idx],
                                       cameras=pairs.camera(), calibration=text)
    conv = res.convention
    jdx = np.flatnonzero(_usable(ev))
    before_ev, after_ev = landmark_rms(hand, start, ev, jdx), landmark_rms(hand, conv, ev, jdx)
    print(f"{len(idx)} calibration frames, {len(jdx)} held-out evaluation frames; RMS px per landmark:")
    print(f"{'landmark':<20} {'cal before':>10} {'cal after':>10} {'eval before':>11} {'eval after':>10}  offset [mm]  blend")
    for i, name in enumerate(conv.names):
        off = 1e3 * np.asarray(conv.offsets[i])
        print(f"{name:<20} {float(res.rms_before[i]):10.2f} {float(res.rms_after[i]):10.2f} {before_ev[i]:11.2f} {after_ev[i]:10.2f}  "
              f"{off[0]:5.1f} {off[1]:5.1f} {off[2]:5.1f}  {float(conv.blend[i]):.2f}")
    print(f"noise level: {conv.noise:.4f} of the landmarks' spread")
    print(f"median: calibration {float(res.median_before):.2f} -> {float(res.median_after):.2f} px; "
          f"evaluation RMS mean {before_ev.mean():.2f} -> {after_ev.mean():.2f} px")
    spread = fitting.calibrate_spread(hand, conv, cal["theta"][idx], cal["root"][idx], pixels=cal["landmarks"][idx],
                                      camera=pairs.camera(), confidence=cal["score"][idx, None] * np.ones(len(conv)))
    conv = spread.convention
    held = fitting.calibrate_spread(hand, conv, ev["theta"][jdx], ev["root"][jdx], pixels=ev["landmarks"][jdx],
                                    camera=pairs.camera(), confidence=ev["score"][jdx, None] * np.ones(len(conv)))
    factors = np.asarray(conv.spread)
    print(f"spread factors (root, angles, size) from {spread.n_frames} calibration frames: {np.round(factors, 2)}; "
          f"95% coverage before: calibration {np.round(spread.coverage_before, 2)}, evaluation {np.round(held.coverage_before, 2)}; "
          f"evaluation after: {np.round(held.covered(factors), 2)}")
    if "--dry-run" in argv:
        return
    files = json.loads(DATA.read_text())
    files["conventions"]["mediapipe21"].update(conv.to_dict())
    DATA.write_text(json.dumps(files, indent=1) + "\n")
    print(f"wrote {DATA.relative_to(ROOT)}")


if __name__ == "__main__":
    main(sys.argv[1:])
