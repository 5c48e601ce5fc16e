"""The pose editor end to end in headless Chromium (Debian's ``chromium``, driven by Playwright).

One server and one browser page for the whole module; the tests run in file order on that page.
Skipped (with the reason) when chromium or Playwright is not installed. Playwright's own browser
download is never used: ``executable_path`` points at the system Chromium.
"""

from __future__ import annotations

import json
import math
import os
from urllib.parse import urlparse

import numpy as np
import pytest

pytest.importorskip("websockets")
sync_api = pytest.importorskip("playwright.sync_api", reason="Playwright (pip install playwright) is not installed")

import jax.numpy as jnp  # noqa: E402

from jaxhand.equilibrium import complete_posture  # noqa: E402
from jaxhand.render.gui.browser import chromium_path, launch_chromium  # noqa: E402
from jaxhand.render.gui.session import PRESETS  # noqa: E402
from jaxhand.skeleton import DOF_NAMES, N_DOF, dof_index  # noqa: E402

CHROMIUM = chromium_path()

if not os.path.exists(CHROMIUM):
    pytest.skip("Debian's chromium is not installed (apt-get install chromium)", allow_module_level=True)

TIMEOUT_MS = 60_000


@pytest.fixture(scope="module")
def requests_seen():
    return []


@pytest.fixture(scope="module")
def page(server, requests_seen, tmp_path_factory):
    with sync_api.sync_playwright() as p:
        try:
            browser = launch_chromium(p)
        except Exception as err:  # noqa: BLE001 - an unusable browser skips, it does not fail
            pytest.skip(f"could not start {CHROMIUM}: {err}")
        # bypass_csp only lets Playwright evaluate test code; the page's own CSP is tested in the
        # protocol tests, and every request is recorded here.
        context = browser.new_context(viewport={"width": 1100, "height": 760}, bypass_csp=True, accept_downloads=True)
        context.on("request", lambda r: requests_seen.append(r.url))
        pg = context.new_page()
        pg.on("websocket", lambda ws: requests_seen.append(ws.url))
        pg.on("pageerror", lambda err: requests_seen.append(f"pageerror:{err}"))
        pg.set_default_timeout(TIMEOUT_MS)
        pg.goto(server.url)
        pg.wait_for_function("() => window.__jaxhandGui && window.__jaxhandGui.ready")
        yield pg
        context.close()
        browser.close()


# ------------------------------------------------------------------------------ helpers


def last_seq(pg) -> int:
    return pg.evaluate("() => window.__jaxhandGui.lastSeq()")


def wait_frame(pg, seq: int) -> dict:
    """Wait until the frame answering message `seq` has been drawn; return its header."""
    pg.wait_for_function("(s) => (window.__jaxhandGui.header || {}).ack >= s", arg=seq)
    return pg.evaluate("() => window.__jaxhandGui.header")


def act(pg, fn) -> dict:
    """Do a UI action that sends one or more messages and wait for the frame answering them."""
    before = last_seq(pg)
    fn()
    pg.wait_for_function("(s) => window.__jaxhandGui.lastSeq() > s", arg=before)
    return wait_frame(pg, last_seq(pg))


def vertices(pg) -> np.ndarray:
    return np.asarray(pg.evaluate("() => Array.from(window.__jaxhandGui.vertices)"), np.float64).reshape(-1, 3)


def messages(pg) -> str:
    return pg.inner_text("#messages")


def slide(pg, name: str, values_deg) -> None:
    """One drag of a slider: several input events, then change (as a pointer drag fires them)."""
    pg.evaluate(
        """([name, values]) => {
            const r = document.querySelector(`input[data-dof="${name}"]`);
            r.dispatchEvent(new PointerEvent("pointerdown", {bubbles: true}));
            for (const v of values) { r.value = v; r.dispatchEvent(new Event("input", {bubbles: true})); }
            r.dispatchEvent(new Event("change", {bubbles: true}));
        }""",
        [name, list(values_deg)],
    )


def pose(model, theta) -> np.ndarray:
    return np.asarray(model.hand.pose(jnp.asarray(theta))[0])


# ------------------------------------------------------------------------------ tests (in order)


def test_canvas_is_not_blank(page):
    stats = page.evaluate("() => window.__jaxhandGui.canvasStats()")
    assert stats["width"] > 100 and stats["height"] > 100
    assert stats["fraction"] > 0.02, stats  # the hand covers part of the view
    assert stats["colours"] > 10, stats  # shaded, not a flat fill
    assert page.locator("input[type=range][data-dof]").count() == N_DOF
    assert page.locator("fieldset legend").all_text_contents() == ["thumb", "index", "middle", "ring", "little"]


def test_a_pinned_slider_moves_the_free_fingers_as_the_model_says(page, model):
    rest = vertices(page)
    np.testing.assert_allclose(rest, pose(model, model.solve_driven(np.zeros(N_DOF)).theta), atol=1e-5)
    h = act(page, lambda: page.fill('input[data-dof="M2x"]', "60"))
    i = dof_index("M2x")
    assert h["pinned"][i] and sum(h["pinned"]) == 1
    assert h["theta"][i] == pytest.approx(math.radians(60), abs=1e-9)
    mask = np.zeros(N_DOF, bool)
    mask[i] = True
    expected = np.asarray(
        complete_posture(model.dynamics, jnp.asarray(mask), jnp.asarray(np.where(mask, math.radians(60), 0.0)), limits=model.limits)
    )
    np.testing.assert_allclose(h["theta"], expected, atol=1e-9)
    for free in ("I2x", "R2x", "L2x", "M3x"):  # coupled to M2x: they follow, unpinned
        assert h["theta"][dof_index(free)] > 0.05
    v = vertices(page)
    np.testing.assert_allclose(v, pose(model, h["theta"]), atol=1e-5)
    assert np.abs(v - rest).max() > 0.01  # the fingers moved by centimetres
    # the page shows it: the slider of a free finger moved, its row is marked free
    shown = float(page.input_value('input[data-dof="R2x"]'))
    assert shown == pytest.approx(math.degrees(h["theta"][dof_index("R2x")]), abs=0.1)
    assert "free" in page.get_attribute('input[data-dof="R2x"] >> xpath=../..', "class")


def test_free_sliders_show_their_uncertainty_band(page, model):
    h = page.evaluate("() => window.__jaxhandGui.header")
    assert h["mode"] == "pin"  # in file order, M2x is pinned here (the previous test)
    bands = page.evaluate(
        """() => Object.fromEntries([...document.querySelectorAll('[data-band]')].map((b) => [b.dataset.band, {
            hidden: b.hidden, width: b.getBoundingClientRect().width, std: parseFloat(b.dataset.std || '0'),
            track: b.parentElement.getBoundingClientRect().width}]))"""
    )
    for i, name in enumerate(DOF_NAMES):
        band = bands[name]
        if h["pinned"][i]:
            assert band["hidden"], name
            continue
        sd, theta, lo, hi = h["std"][i], h["theta"][i], model.lower[i], model.upper[i]
        assert not band["hidden"] and band["std"] == pytest.approx(sd), name
        expected = (band["track"] - 16) * (min(hi, theta + 2 * sd) - max(lo, theta - 2 * sd)) / (hi - lo)
        assert band["width"] == pytest.approx(expected, abs=1.5) and band["width"] > 5, (name, band, expected)


def test_undo_restores_and_one_drag_is_one_step(page, model):
    before = vertices(page)
    h = act(page, lambda: slide(page, "I3x", [10, 20, 30, 40, 50]))
    assert h["theta"][dof_index("I3x")] == pytest.approx(math.radians(50), abs=1e-9)
    h = act(page, lambda: page.click("#undo"))
    np.testing.assert_allclose(vertices(page), before, atol=1e-6)  # the whole drag undone at once
    h = act(page, lambda: page.click("#undo"))
    np.testing.assert_allclose(vertices(page), pose(model, model.solve_driven(np.zeros(N_DOF)).theta), atol=1e-5)
    assert not any(h["pinned"])
    h = act(page, lambda: page.click("#redo"))
    assert h["theta"][dof_index("M2x")] == pytest.approx(math.radians(60), abs=1e-9)


def test_keyframe_playback_reaches_the_expected_frames(page, model):
    opened = act(page, lambda: page.click("button[data-preset=open]"))
    act(page, lambda: page.click("#key-add"))
    fist = act(page, lambda: page.click("button[data-preset=fist]"))
    h = act(page, lambda: page.click("#key-add"))
    assert [k["time"] for k in h["keys"]] == [0.0, 1.0]
    # scrubbing shows the animation: halfway, the pinned angles are halfway
    h = act(page, lambda: page.fill("#scrub", "0.5"))
    assert h["view_time"] == pytest.approx(0.5)
    open_pins = [dof_index(n) for n in PRESETS["open"] if n in PRESETS["fist"]]
    mid = 0.5 * (np.asarray(opened["theta"]) + np.asarray(fist["theta"]))
    np.testing.assert_allclose(np.asarray(h["theta"])[open_pins], mid[open_pins], atol=1e-9)
    np.testing.assert_allclose(vertices(page), pose(model, h["theta"]), atol=1e-5)
    # play from the start, no loop: frames advance in time and stop on the last key
    act(page, lambda: page.fill("#scrub", "0"))
    page.click("#play")
    page.wait_for_function("() => !window.__jaxhandGui.playing", timeout=TIMEOUT_MS)
    times = page.evaluate("() => window.__jaxhandGui.playTimes")
    assert len(times) >= 3 and times[0] == pytest.approx(0.0) and times[-1] == pytest.approx(1.0)
    assert all(b >= a for a, b in zip(times, times[1:]))
    h = page.evaluate("() => window.__jaxhandGui.header")
    np.testing.assert_allclose(h["theta"], fist["theta"], atol=1e-9)
    np.testing.assert_allclose(vertices(page), pose(model, fist["theta"]), atol=1e-5)
    # loop: playback wraps around and keeps going until stopped
    page.check("#loop")
    page.click("#play")
    page.wait_for_function(
        "() => { const t = window.__jaxhandGui.playTimes; return t.some((x, i) => i > 0 && x < t[i - 1]); }",
        timeout=TIMEOUT_MS,
    )
    page.click("#play")
    assert not page.evaluate("() => window.__jaxhandGui.playing")
    page.uncheck("#loop")


def _download(page, selector):
    with page.expect_download(timeout=TIMEOUT_MS) as info:
        page.click(selector)
    d = info.value
    return d.suggested_filename, d.path().read_bytes()


def test_exported_files_parse_back(page, model, tmp_path):
    iio = pytest.importorskip("imageio.v3")
    trimesh = pytest.importorskip("trimesh")
    import io

    h = page.evaluate("() => window.__jaxhandGui.header")
    name, data = _download(page, "#export-png")
    img = iio.imread(data, extension=".png")
    stats = page.evaluate("() => window.__jaxhandGui.canvasStats()")
    assert name == "hand.png" and img.shape[:2] == (stats["height"], stats["width"])
    assert (img[..., :3].min(axis=-1) < 240).mean() > 0.02
    for fmt in ("obj", "glb"):
        name, data = _download(page, f"#export-{fmt}")
        assert name == f"hand.{fmt}"
        mesh = trimesh.load(io.BytesIO(data), file_type=fmt, force="mesh", process=False)
        np.testing.assert_allclose(np.asarray(mesh.vertices), pose(model, h["theta"]), atol=1e-5)
    page.fill("#fps", "6")
    page.dispatch_event("#fps", "change")
    name, data = _download(page, "#export-gif")
    frames = iio.imread(data, index=None, extension=".gif")
    assert name == "animation.gif" and frames.shape[0] == 7  # 1 s at 6 fps, both ends included
    name, data = _download(page, "#export-session")
    session = json.loads(data)
    assert name == "session.json" and len(session["keyframes"]) == 2 and session["fps"] == 6
    (tmp_path / "session.json").write_bytes(data)
    # load it back in a fresh state: the keys return
    h = act(page, lambda: page.evaluate("() => window.__jaxhandGui.send({type: 'key_delete', index: 0})"))
    assert len(h["keys"]) == 1
    h = act(page, lambda: page.set_input_files("#load-session", str(tmp_path / "session.json")))
    assert [k["time"] for k in h["keys"]] == [0.0, 1.0]
    assert h["keys"] == [{"time": k["time"], "angles": k["angles"]} for k in session["keyframes"]]


def test_bad_input_is_reported_on_the_page_and_the_server_goes_on(page, tmp_path):
    # an angle outside its limits, typed in: clamped and said so
    page.fill('input[data-num="I3x"]', "500")
    h = act(page, lambda: page.dispatch_event('input[data-num="I3x"]', "change"))
    assert h["theta"][dof_index("I3x")] == pytest.approx(math.radians(100))
    page.wait_for_function("() => document.querySelector('#messages').innerText.includes('clamped')")
    assert "I3x = 8.727 rad is outside its limits" in messages(page)
    # unknown message, unknown DOF, malformed JSON straight down the socket
    page.evaluate("() => window.__jaxhandGui.send({type: 'bogus'})")
    page.evaluate("() => window.__jaxhandGui.send({type: 'set', name: 'Z9x', value: 0.1})")
    page.wait_for_function("() => window.__jaxhandGui.errors.length >= 2")
    text = messages(page)
    assert "unknown message type 'bogus'" in text and "unknown DOF name 'Z9x'" in text
    # a session file of another version, and a file that is not JSON
    bad = tmp_path / "future.json"
    bad.write_text(json.dumps({"format": "jaxhand-gui-session", "version": 99}))
    page.set_input_files("#load-session", str(bad))
    page.wait_for_function("() => document.querySelector('#messages').innerText.includes('version 99 is not supported')")
    junk = tmp_path / "junk.json"
    junk.write_text("{oops")
    page.set_input_files("#load-session", str(junk))
    page.wait_for_function("() => document.querySelector('#messages').innerText.includes('is not a JSON session file')")
    # still live
    h = act(page, lambda: page.fill('input[data-dof="L2x"]', "30"))
    assert h["theta"][dof_index("L2x")] == pytest.approx(math.radians(30), abs=1e-9)
    assert page.inner_text("#status") == "connected"


def test_drive_mode_sets_direct_inputs(page, model):
    from jaxhand.equilibrium import natural_posture

    h = act(page, lambda: page.check("input[name=mode][value=drive]"))
    assert h["mode"] == "drive"
    assert page.get_attribute('input[data-dof="I3x"]', "max") == "2"  # the sliders now span τ̂ [N·m]
    h = act(page, lambda: page.fill('input[data-dof="I3x"]', "1.5"))
    tau = np.asarray(h["tau"])
    assert tau[dof_index("I3x")] == pytest.approx(1.5)
    expected = np.asarray(natural_posture(model.dynamics, jnp.asarray(tau), limits=model.limits))
    np.testing.assert_allclose(h["theta"], expected, atol=1e-9)
    np.testing.assert_allclose(vertices(page), pose(model, h["theta"]), atol=1e-5)
    h = act(page, lambda: page.check("input[name=mode][value=pin]"))
    assert h["mode"] == "pin"


def test_toggles_change_the_drawing(page):
    plain = page.evaluate("() => window.__jaxhandGui.canvasStats()")
    page.check("#show-wireframe")
    page.check("#show-skeleton")
    both = page.evaluate("() => window.__jaxhandGui.canvasStats()")
    page.uncheck("#show-wireframe")
    page.uncheck("#show-skeleton")
    assert both["colours"] != plain["colours"] or both["nonWhite"] != plain["nonWhite"]


def test_the_page_made_no_request_off_loopback(page, server, requests_seen):
    assert requests_seen, "no request was recorded"
    assert not [u for u in requests_seen if u.startswith("pageerror:")], requests_seen
    for url in requests_seen:
        u = urlparse(url)
        if u.scheme in ("blob", "data"):
            continue
        assert u.scheme in ("http", "ws") and u.hostname in ("127.0.0.1", "localhost", "::1"), url
        assert u.port == server.server.port, url
    assert any(u.startswith("ws://") for u in requests_seen)
