"""Pose editor latency: slider-to-frame in headless Chromium, and the server's solve per request.

Measured, with the default hand (`default_hand()`), on one server in this process:

- **server solve**: `complete_posture` (joint limits on) + skinning + normals + keypoints for one
  request, compiled once (mask as data), over 100 different pins; compile time apart.
- **slider-to-frame in the browser** (Debian's chromium, software WebGL via SwiftShader): 100
  moves of a pinned slider, one after the other; each is timed on the page from the ``input``
  event to the end of drawing the frame that answers it (JSON message out, solve, float32 mesh
  back, buffer upload, three.js render). Median and p95.
- **burst**: 100 moves dispatched at once (as a fast drag can): how many frames the server
  solved (coalescing) and the time to the frame of the last move.
- **fairness**: a plain websocket client's round trip (``set`` -> frame), idle and while another
  page exports a 601-frame GIF (25 s at 24 fps, 48x48 px) on the export worker; the peer is
  the same client idle (the export must not slow it much).
- **peer**: the design we did not choose, a server-rendered PNG per request (solve + moderngl
  render of 640x480 + PNG encoding), server side only (no transfer, no decoding in the page),
  so a lower bound of that design's latency.

Run: ``python benchmarks/gui.py`` (needs chromium and Playwright for the browser rows).
"""

from __future__ import annotations

import io
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from benchmarks._common import timed, write_results  # noqa: E402
from jaxhand.render.gui.browser import chromium_path, launch_chromium  # noqa: E402

N_MOVES = 100
TARGET_MS = 50.0
CHROMIUM = chromium_path()

_MOVES_JS = """
async ([name, values, burst]) => {
  const hook = window.__jaxhandGui;
  const r = document.querySelector(`input[data-dof="${name}"]`);
  const waitFor = (s) => new Promise((resolve) => {
    const check = () => ((hook.header || {}).ack >= s ? resolve() : setTimeout(check, 0));
    check();
  });
  hook.latencies.length = 0;
  hook.stageMs.length = 0;
  const frames0 = hook.frames;
  const t0 = performance.now();
  r.dispatchEvent(new PointerEvent("pointerdown", {bubbles: true}));
  for (const v of values) {
    r.value = v;
    r.dispatchEvent(new Event("input", {bubbles: true}));
    if (!burst) await waitFor(hook.lastSeq());
  }
  r.dispatchEvent(new Event("change", {bubbles: true}));
  await waitFor(hook.lastSeq());
  return {latencies: hook.latencies.slice(), stages: hook.stageMs.slice(), frames: hook.frames - frames0, total_ms: performance.now() - t0};
}
"""


def _stats(ms) -> dict:
    a = np.asarray(ms, float)
    return {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)), "mean_ms": float(a.mean()), "n": int(a.size)}


def server_rows(model) -> list[dict]:
    rng = np.random.default_rng(0)
    ms = []
    for _ in range(N_MOVES):
        mask = rng.random(25) < 0.3
        values = rng.uniform(model.lower, model.upper)
        ms.append(1e3 * model.solve_pinned(mask, values).solve_s)
    drive = [1e3 * model.solve_driven(rng.normal(size=25)).solve_s for _ in range(N_MOVES)]
    return [
        {"measure": "server solve + pose, pin mode (complete_posture, limits)", **_stats(ms)},
        {"measure": "server solve + pose, drive mode (natural_posture, limits)", **_stats(drive)},
    ]


def peer_rows(model) -> list[dict]:
    """Server-rendered PNG per request (solve + render + encode), the design not chosen."""
    import imageio.v3 as iio

    from jaxhand.render.gui.exports import camera_from_dict
    from jaxhand.render.gui.server import default_view
    from jaxhand.render.rasterizer import Renderer

    cam = camera_from_dict(default_view(model), 640, 480)
    rng = np.random.default_rng(1)
    ms = []
    with Renderer(640, 480) as r:
        faces = model.faces
        for k in range(N_MOVES + 5):
            mask = rng.random(25) < 0.3
            start = time.perf_counter()
            posed = model.solve_pinned(mask, rng.uniform(model.lower, model.upper))
            rgb = r.render(posed.vertices, faces, cam, outputs=("rgb",)).rgb
            buf = io.BytesIO()
            iio.imwrite(buf, rgb, extension=".png")
            if k >= 5:  # warm-up
                ms.append(1e3 * (time.perf_counter() - start))
    return [{"measure": "peer: server-rendered PNG 640x480 (solve + moderngl + PNG encode, server side only)", **_stats(ms)}]


def fairness_rows(server) -> list[dict]:
    """Round trips of one client, idle and beside another client's long export."""
    import json
    import threading

    from websockets.sync.client import connect

    def client():
        ws = connect(server.ws_url, max_size=2**26, max_queue=None, proxy=None).__enter__()
        for _ in range(3):  # init, faces, first frame
            ws.recv(timeout=60)
        return ws

    seq = [0]

    def round_trip(ws, value) -> float:
        seq[0] += 1
        start = time.perf_counter()
        ws.send(json.dumps({"type": "set", "name": "I2x", "value": value, "seq": seq[0]}))
        while True:
            raw = ws.recv(timeout=60)
            if isinstance(raw, bytes) and f'"ack":{seq[0]},'.encode() in raw[:64]:
                return 1e3 * (time.perf_counter() - start)

    a, b = client(), client()
    keys = [{"time": 25.0 * k / 3, "angles": {"M2x": 0.3 + 0.4 * (k % 2), "I2x": 0.2 * k}} for k in range(4)]
    a.send(json.dumps({"type": "load_session", "session": {"format": "jaxhand-gui-session", "version": 1, "keyframes": keys}}))
    a.send(json.dumps({"type": "export", "format": "gif", "width": 48, "height": 48, "fps": 24, "seq": 1}))  # warm-up
    while not (isinstance(m := a.recv(timeout=120), str) and '"type":"export"' in m):
        pass
    idle = [round_trip(b, 0.1 + 0.001 * k) for k in range(N_MOVES)]
    done = threading.Event()

    def export():
        a.send(json.dumps({"type": "export", "format": "gif", "width": 48, "height": 48, "fps": 24, "seq": 2}))
        while not (isinstance(m := a.recv(timeout=120), str) and '"type":"export"' in m):
            pass
        done.set()

    t = threading.Thread(target=export)
    t0 = time.perf_counter()
    t.start()
    during = []
    while not done.is_set():
        during.append(round_trip(b, 0.1 + 0.001 * (len(during) % 100)))
    export_s = time.perf_counter() - t0
    t.join()
    a.close()
    b.close()
    return [
        {"measure": "fairness: round trip of a client (set -> frame), idle", **_stats(idle), "max_ms": float(np.max(idle))},
        {
            "measure": f"fairness: same, while another client exports a 601-frame GIF ({export_s:.1f} s)",
            **_stats(during),
            "max_ms": float(np.max(during)),
        },
    ]


def browser_rows(server) -> tuple[list[dict], dict]:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return [], {"browser": "skipped: Playwright is not installed"}
    if not os.path.exists(CHROMIUM):
        return [], {"browser": "skipped: chromium is not installed"}
    values = [round(5 + 80 * (0.5 + 0.5 * np.sin(k / 7.0)), 1) for k in range(N_MOVES)]
    with sync_playwright() as p:
        browser = launch_chromium(p)
        page = browser.new_page(viewport={"width": 1100, "height": 760}, bypass_csp=True)
        page.set_default_timeout(120_000)
        page.goto(server.url)
        page.wait_for_function("() => window.__jaxhandGui && window.__jaxhandGui.ready")
        page.evaluate(_MOVES_JS, ["M2x", values[:10], False])  # warm-up
        n0 = len(server.server.solve_times)
        seq = page.evaluate(_MOVES_JS, ["M2x", values, False])
        solves = [1e3 * s for s in server.server.solve_times[n0:]]
        n1 = len(server.server.solve_times)
        burst = page.evaluate(_MOVES_JS, ["I2x", values, True])
        n_burst = len(server.server.solve_times) - n1
        size = page.evaluate("() => [window.__jaxhandGui.vertices.length / 3, window.__jaxhandGui.canvasStats()]")
        browser.close()
    rows = [
        {"measure": f"browser: slider-to-frame, {N_MOVES} sequential moves", **_stats(seq["latencies"])},
        {"measure": "server solve per request during those moves", **_stats(solves)},
        {"measure": "  of which in the page: decode + buffer upload", **_stats([a for a, _ in seq["stages"]])},
        {"measure": "  of which in the page: draw (three.js render, finished)", **_stats([b for _, b in seq["stages"]])},
        {
            "measure": f"browser: burst of {N_MOVES} moves at once: time to the last move's frame",
            "median_ms": burst["total_ms"],
            "p95_ms": None,
            "mean_ms": None,
            "n": n_burst,
        },
    ]
    info = {
        "vertices": int(size[0]),
        "canvas": f"{size[1]['width']}x{size[1]['height']}",
        "burst_frames_solved": int(n_burst),
        "burst_moves": N_MOVES,
        "target_median_ms": TARGET_MS,
        "target_met": bool(np.median(seq["latencies"]) < TARGET_MS),
    }
    return rows, info


def main() -> None:
    from jaxhand.render.gui.model import EditorModel, load_default_hand
    from jaxhand.render.gui.server import ServerThread

    load_before = os.getloadavg()
    hand, load_s = timed(load_default_hand)
    model, build_s = timed(lambda: EditorModel(hand))
    rows = [{"measure": "compile the live solver once (startup)", "median_ms": 1e3 * model.compile_s, "p95_ms": None, "mean_ms": None, "n": 1}]
    rows += server_rows(model)
    with ServerThread(model, port=0) as server:
        brows, info = browser_rows(server)
        frows = fairness_rows(server)
    rows += brows + frows
    rows += peer_rows(model)
    med = next((r["median_ms"] for r in brows if r["measure"].startswith("browser: slider")), None)
    peer = rows[-1]["median_ms"]
    info["vertices"] = info.get("vertices", model.num_vertices)
    info["load_average_1min"] = [load_before[0], os.getloadavg()[0]]
    info["peer_over_ours"] = None if med is None else peer / med
    notes = (
        f"Default hand: {info['vertices']} vertices, {len(model.faces)} faces; frame payload "
        f"{(6 * info['vertices'] + 75) * 4 / 1024:.0f} KiB of float32 + a JSON header. "
        f"Browser: Debian chromium, headless, SwiftShader WebGL, canvas {info.get('canvas', '-')}. "
        + (
            f"Target median slider-to-frame < {TARGET_MS:.0f} ms: {'met' if info['target_met'] else 'NOT met'} "
            f"(median {med:.1f} ms). Burst: {N_MOVES} moves at once were answered by "
            f"{info['burst_frames_solved']} solves (coalesced). "
            f"Peer (server-rendered PNG, server side only) / ours (browser end to end), medians: "
            f"{info['peer_over_ours']:.2f}x. "
            f"Fairness: a client's median round trip went from {frows[0]['median_ms']:.1f} ms idle to "
            f"{frows[1]['median_ms']:.1f} ms (max {frows[1]['max_ms']:.0f} ms) while another client's GIF export ran."
            if med is not None
            else f"Browser rows {info.get('browser')}."
        )
        + f" Hand load {load_s:.1f} s, model build (with compile) {build_s:.1f} s."
        + f" Load average (1 min) of the 2-core machine before/after the run: "
        f"{info['load_average_1min'][0]:.1f} / {info['load_average_1min'][1]:.1f} (other jobs share it)."
    )
    path = write_results("gui", rows, title="Pose editor: slider-to-frame latency and server solve time", notes=notes, extra={"info": info})
    print(path.with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
