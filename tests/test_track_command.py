"""`jaxhand track`: bad input gets a clear message and exit code 2; the subcommand costs the
other commands nothing (no import of its modules until it runs)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from jaxhand.render.cli import main


def test_help_stays_lazy(tmp_path):
    code = (
        "import sys, json\n"
        "from jaxhand.render import cli\n"
        "try:\n    cli.main(['track', '--help'])\nexcept SystemExit:\n    pass\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.startswith(('mediapipe', 'jaxhand.fitting', 'jaxhand.render.track')))))"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=tmp_path, env=env)
    assert "--fit-dynamics" in out.stdout
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def test_missing_and_unreadable_videos(tmp_path, capsys):
    assert main(["track", str(tmp_path / "nope.mp4"), "--out", str(tmp_path / "o")]) == 2
    assert "cannot read video" in capsys.readouterr().err
    bad = tmp_path / "bad.mp4"
    bad.write_text("not a video")
    assert main(["track", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "cannot read video" in err and "bad.mp4" in err
    assert main(["track", str(bad), "--fov", "0"]) == 2
    assert "--fov" in capsys.readouterr().err


def test_a_video_without_a_hand(tmp_path, capsys):
    pytest.importorskip("mediapipe")
    from jaxhand.render.animation import write_mp4

    video = write_mp4(tmp_path / "white.mp4", np.full((3, 64, 64, 3), 255, np.uint8), fps=10)
    assert main(["track", str(video), "--out", str(tmp_path / "o")]) == 2
    assert "no hand found in any of the 3 frames" in capsys.readouterr().err


def test_overlay_draws_landmarks_and_skeleton_inside_the_frame():
    from jaxhand.render.track_command import draw_overlay

    frame = np.full((40, 60, 3), 255, np.uint8)
    kp = np.stack([np.linspace(5, 55, 25), np.full(25, 20.0)], axis=1)
    kp[3] = [1e9, 1e9]  # off-screen points (a hand behind the camera) are skipped, not drawn as lines across
    lm = np.full((21, 2), np.nan)
    lm[0] = [30, 30]
    out = draw_overlay(frame, lm, kp, filled=False)
    assert out.shape == frame.shape and out.dtype == np.uint8
    assert tuple(out[19, 30]) != (255, 255, 255)  # the skeleton (blue)
    assert out[29, 29, 1] > out[29, 29, 0]  # MediaPipe's wrist landmark (green)
    filled = draw_overlay(frame, None, kp, filled=True)
    assert filled[19, 30, 0] > filled[19, 30, 2]  # filled frames in orange
