"""The figures the benchmark scripts report, computed on tiny cases with answers worked by hand
(the scripts take minutes; their metric code is checked here)."""

import importlib
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from jaxhand.skeleton import DOF_NAMES

ROOT = Path(__file__).resolve().parents[1]


def _benchmark(name: str):
    """``benchmarks/<name>.py`` as a module; the paths it puts on sys.path when imported (as when
    run) are taken off again."""
    saved = list(sys.path)
    sys.path.insert(0, str(ROOT))
    try:
        return importlib.import_module(f"benchmarks.{name}")
    finally:
        sys.path[:] = saved


def _bent_chain(mcp, flexions, length=0.03):
    """(4, 3) MCP, PIP, DIP and tip of a planar finger whose metacarpal points along +y: each
    bone turned from the one before by its joint's flexion [deg] about x."""
    points, heading = [np.asarray(mcp, float)], 0.0
    for a in flexions:
        heading += np.radians(a)
        points.append(points[-1] + length * np.array([0.0, np.cos(heading), np.sin(heading)]))
    return np.stack(points)


def test_photos_peer_reads_each_joint_of_mediapipes_world_landmarks():
    """The peer's rotation figure is per joint, over the 12 flexions: two photos whose index
    finger bends 30/10/0 and 10/30/0 deg at MCP/PIP/DIP differ by 20 deg at two joints (40/12 deg
    per joint), though their finger sums agree (reading the sums made it 0)."""
    ro = _benchmark("real_observations")
    world = np.zeros((2, 21, 3))
    for n, index in enumerate([(30.0, 10.0, 0.0), (10.0, 30.0, 0.0)]):
        for f in range(4):  # every metacarpal from the wrist (the origin) along +y; the index bent
            world[n, 5 + 4 * f : 9 + 4 * f] = _bent_chain([0.0, 0.09, 0.0], index if f == 0 else (0.0, 0.0, 0.0))
    flexion = ro.world_landmark_flexions(world)
    assert flexion.shape == (2, 4, 3)
    np.testing.assert_allclose(flexion[:, 0], [[30.0, 10.0, 0.0], [10.0, 30.0, 0.0]], atol=1e-6)
    np.testing.assert_allclose(flexion[:, 1:], 0.0, atol=1e-6)
    np.testing.assert_allclose(flexion.sum(-1)[:, 0], 40.0, atol=1e-6)
    assert abs(np.abs(flexion[0] - flexion[1]).mean() - 40.0 / 12) < 1e-6


def test_speed_times_mediapipe_as_it_times_the_fit(monkeypatch):
    """Both sides of the speed row are the best of 3 warm runs: a detector whose first timed run
    is slow (0.3 s) and later ones instant reports the instant time, as the fit does."""
    import jax.numpy as jnp

    ro = _benchmark("real_observations")
    runs = []

    class Detector:
        def __enter__(self):
            return self

        def __exit__(self, *exc):
            pass

        def detect_one(self, image):
            pass

        def detect(self, images):
            runs.append(len(images))
            time.sleep(0.3 if len(runs) == 1 else 0.0)
            n = len(images)
            return SimpleNamespace(found=np.ones(n, bool), pixels=np.zeros((n, 21, 2)), confidence=np.ones((n, 21)))

    monkeypatch.setattr(ro.pairs, "render_images", lambda data, take: np.zeros((len(take), 4, 4, 3), np.uint8))
    monkeypatch.setattr(ro, "fit_batch", lambda *args, **kwargs: SimpleNamespace(theta=jnp.zeros(1)))
    (row,) = ro.speed(None, None, None, np.arange(3), detector=Detector)
    assert len(runs) == 3
    assert row["mediapipe_s"] < 0.15, row
    assert row["speedup"] == row["mediapipe_s"] / row["fit_s"]


def test_prior_completion_error_is_over_the_unknown_angles():
    """Every completion holds the thumb's and middle finger's angles exactly, so the figure is
    the RMS over the other 15: 1 deg off on each of them is 1 deg (over all 25, sqrt(15/25))."""
    prior_bench = _benchmark("prior")
    truth = np.zeros((3, 25))
    unknown = np.array([n[0] in "IRL" for n in DOF_NAMES])
    assert unknown.sum() == 15
    predicted = truth + np.radians(1.0) * unknown
    assert abs(prior_bench.unknown_rms_deg(predicted, truth) - 1.0) < 1e-12
