"""The pose editor's websocket protocol, driven by a plain websocket client (no browser).

One server (the default hand, solver compiled once) serves every test of this module; each test
opens its own connection, which is its own session.
"""

from __future__ import annotations

import io
import json
import logging
import math
import re
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

pytest.importorskip("websockets")

import jax.numpy as jnp  # noqa: E402
from websockets.sync.client import connect  # noqa: E402

from jaxhand.equilibrium import complete_posture, natural_posture  # noqa: E402
from jaxhand.render.gui.fields import ProtocolError  # noqa: E402
from jaxhand.render.gui.server import main, pack, unpack  # noqa: E402
from jaxhand.render.gui.session import PRESETS, SESSION_FORMAT, SESSION_VERSION, Session  # noqa: E402
from jaxhand.skeleton import DOF_NAMES, N_DOF, dof_index  # noqa: E402


class Client:
    """A synchronous protocol client that sorts what arrives into frames and text messages."""

    def __init__(self, srv):
        self.srv = srv
        self._cm = connect(srv.ws_url, max_size=2**26)
        self.ws = self._cm.__enter__()
        self.texts: list[dict] = []
        self.seq = 0
        init = json.loads(self.ws.recv(timeout=60))
        assert init["type"] == "init"
        self.init = init
        head, payload = unpack(self.ws.recv(timeout=60))
        assert head["type"] == "faces"
        self.faces = np.frombuffer(payload, np.uint32).reshape(-1, 3)
        self.last = self.frame()

    def send(self, msg: dict | str) -> int:
        if isinstance(msg, dict):
            self.seq += 1
            msg = {**msg, "seq": self.seq}
            self.ws.send(json.dumps(msg))
            return self.seq
        self.ws.send(msg)
        return -1

    def _recv(self):
        raw = self.ws.recv(timeout=60)
        if isinstance(raw, bytes):
            head, payload = unpack(raw)
            v = head["num_vertices"]
            a = np.frombuffer(payload, np.float32)
            head["vertices"] = a[: 3 * v].reshape(v, 3)
            head["normals"] = a[3 * v : 6 * v].reshape(v, 3)
            head["keypoints"] = a[6 * v :].reshape(25, 3)
            return head
        msg = json.loads(raw)
        self.texts.append(msg)
        return msg

    def frame(self, ack: int | None = None) -> dict:
        """The next frame (with ``ack >= ack`` if given)."""
        while True:
            m = self._recv()
            if m["type"] == "frame" and (ack is None or (m["ack"] is not None and m["ack"] >= ack)):
                self.last = m
                return m

    def text(self, kind: str, seq: int | None = None) -> dict:
        for m in self.texts:
            if m["type"] == kind and (seq is None or m.get("seq") == seq):
                self.texts.remove(m)
                return m
        while True:
            m = self._recv()
            if m["type"] == kind and (seq is None or m.get("seq") == seq):
                self.texts.remove(m)
                return m

    def request(self, msg: dict) -> dict:
        return self.frame(self.send(msg))

    def download(self, url: str) -> bytes:
        return urllib.request.urlopen(self.srv.origin + url, timeout=60).read()

    def close(self):
        self._cm.__exit__(None, None, None)


@pytest.fixture
def client(server):
    c = Client(server)
    yield c
    c.close()


def _rad(deg):
    return deg * math.pi / 180


_POSE = {}


def _posed(model, theta):
    """`hand.pose` and the keypoints of `theta`, compiled once per model (eager dispatch of the
    skinning is slow)."""
    if id(model) not in _POSE:
        from jaxhand.compilation_cache import cacheable_jit

        hand = model.hand
        _POSE[id(model)] = cacheable_jit(lambda th: (*hand.pose(th), hand.kinematics(th).keypoints))
    return _POSE[id(model)](jnp.asarray(theta))


def _check_mesh(model, frame, atol=1e-6):
    """The streamed mesh is `hand.pose` (and the keypoints the kinematics) of the streamed angles."""
    v, n, kp = _posed(model, frame["theta"])
    np.testing.assert_allclose(frame["vertices"], np.asarray(v), atol=atol, rtol=0)
    np.testing.assert_allclose(frame["normals"], np.asarray(n), atol=1e-5, rtol=0)
    np.testing.assert_allclose(frame["keypoints"], np.asarray(kp), atol=atol, rtol=0)


def _completed(model, mask, values):
    return np.asarray(complete_posture(model.dynamics, jnp.asarray(mask), jnp.asarray(values), limits=model.limits))


# ------------------------------------------------------------------------------ basics


def _relaxed(model) -> np.ndarray:
    """The editor's posture with nothing pinned and no input: the energy's relaxed hand (the
    natural posture of the springs' rest angles θ₀, not θ = 0)."""
    return model.solve_driven(np.zeros(N_DOF)).theta



def test_page_and_assets_are_served(server):
    html = urllib.request.urlopen(server.url, timeout=30).read().decode()
    assert '<script src="app.js">' in html and "http" not in html.replace("http-equiv", "")
    js = urllib.request.urlopen(server.origin + "/app.js", timeout=30)
    assert js.headers["Content-Type"].startswith("text/javascript")
    assert f"connect-src 'self' ws://127.0.0.1:{server.server.port}" in js.headers["Content-Security-Policy"]
    with pytest.raises(urllib.error.HTTPError, match="404"):
        urllib.request.urlopen(server.origin + "/../server.py", timeout=30)
    with pytest.raises(urllib.error.HTTPError, match="404"):
        urllib.request.urlopen(server.origin + "/download/nope/x.obj", timeout=30)


def test_init_faces_and_first_frame(client, model):
    init = client.init
    assert [d["name"] for d in init["dofs"]] == list(DOF_NAMES)
    np.testing.assert_allclose([d["lower"] for d in init["dofs"]], model.lower)
    np.testing.assert_allclose([d["upper"] for d in init["dofs"]], model.upper)
    assert [g["finger"] for g in init["groups"]] == ["T", "I", "M", "R", "L"]
    assert set(init["presets"]) == {"rest", "open", "fist", "pinch", "point"}
    np.testing.assert_array_equal(client.faces, np.asarray(model.hand.faces))
    f = client.last
    assert f["mode"] == "pin" and not any(f["pinned"])
    np.testing.assert_allclose(f["theta"], _relaxed(model), atol=1e-12)
    _check_mesh(model, f)


def test_pack_round_trip():
    a = np.arange(6, dtype=np.float32)
    head, payload = unpack(pack({"type": "x", "n": "é"}, a))
    assert head == {"type": "x", "n": "é"}
    np.testing.assert_array_equal(np.frombuffer(payload, np.float32), a)


def test_an_export_camera_at_the_pages_orbit_limit():
    """The page's OrbitControls stop 1e-6 rad from its up axis (a view along the fingers);
    `look_at` refused about half such cameras as parallel to up, so the export failed. The
    camera is the page's: looking at the target, the up axis's perpendicular part up."""
    from jaxhand.render.gui.exports import camera_from_dict
    from jaxhand.render.gui.fields import check_camera

    rng = np.random.default_rng(0)
    for _ in range(40):
        up, side = np.linalg.qr(rng.normal(size=(3, 2)))[0].T
        target = 0.05 * rng.normal(size=3)
        for phi in (1e-6, math.pi - 1e-6):
            position = target + 0.4 * (math.cos(phi) * up + math.sin(phi) * side)
            cam = check_camera({"position": position.tolist(), "target": target.tolist(), "up": up.tolist(), "fov": 40.0})
            rot = np.asarray(camera_from_dict(cam, 32, 32).world_to_camera)[:3, :3]
            forward = (target - position) / np.linalg.norm(target - position)
            upright = up - (up @ forward) * forward
            np.testing.assert_allclose(rot[2], forward, atol=1e-12)
            np.testing.assert_allclose(-rot[1], upright / np.linalg.norm(upright), atol=1e-8)  # image rows run down


# ------------------------------------------------------------------------------ editing


def test_set_pins_and_the_free_angles_follow(client, model):
    f = client.request({"type": "set", "name": "M2x", "value": 1.0})
    i = dof_index("M2x")
    assert f["pinned"][i] and sum(f["pinned"]) == 1
    assert f["theta"][i] == pytest.approx(1.0, abs=1e-12)
    mask = np.zeros(N_DOF, bool)
    mask[i] = True
    expected = _completed(model, mask, np.where(mask, 1.0, 0.0))
    np.testing.assert_allclose(f["theta"], expected, atol=1e-10)
    # the model's couplings: the neighbouring MCPs and the middle PIP flex with it
    for name in ("I2x", "R2x", "M3x"):
        assert f["theta"][dof_index(name)] > 0.05
    _check_mesh(model, f)
    # several at once
    f = client.request({"type": "set", "values": {"I2x": 0.3, "T1z": 0.2}})
    assert sum(f["pinned"]) == 3
    assert f["theta"][dof_index("I2x")] == pytest.approx(0.3, abs=1e-12)
    _check_mesh(model, f)


def _block_std(model, mask):
    """The conditional std of the free angles, by the explicit inverse of the free block of H."""
    h = np.asarray(model.dynamics.hessian(), np.float64)
    free = ~np.asarray(mask, bool)
    out = np.zeros(N_DOF)
    out[free] = np.sqrt(model.temperature * np.diag(np.linalg.inv(h[np.ix_(free, free)])))
    return out


def test_frames_carry_the_conditional_std_of_the_free_angles(client, model):
    rest = client.request({"type": "reset"})
    np.testing.assert_allclose(rest["std"], _block_std(model, np.zeros(N_DOF, bool)), rtol=1e-10)
    # the default temperature: the median DOF's 4 sigma spans its range of motion
    assert np.median(4 * np.asarray(rest["std"]) / (model.upper - model.lower)) == pytest.approx(1.0)
    f = client.request({"type": "set", "values": {"M2x": 1.0, "R2x": 0.5}})
    mask = np.asarray(f["pinned"])
    np.testing.assert_allclose(f["std"], _block_std(model, mask), rtol=1e-10, atol=1e-15)
    assert f["std"][dof_index("M2x")] == 0.0 and f["std"][dof_index("R2x")] == 0.0
    # pinning the coupled MCPs determines the free neighbours more firmly; the thumb is unaffected
    for near in ("I2x", "L2x", "M3x", "R3x"):
        assert f["std"][dof_index(near)] < (1 - 1e-3) * rest["std"][dof_index(near)]
    assert f["std"][dof_index("L2x")] < 0.9 * rest["std"][dof_index("L2x")]
    assert f["std"][dof_index("T1x")] == pytest.approx(rest["std"][dof_index("T1x")], rel=1e-6)
    # drive mode: nothing is pinned
    f = client.request({"type": "mode", "mode": "drive"})
    np.testing.assert_allclose(f["std"], rest["std"], rtol=1e-12)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_conditional_std_matches_the_block_inverse(model, dtype):
    import jax

    from jaxhand.render.gui.model import conditional_std

    dyn = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) else x, model.dynamics)
    fn = jax.jit(lambda m: conditional_std(dyn, m, model.temperature))
    rng = np.random.default_rng(3)
    for mask in [np.zeros(N_DOF, bool), np.ones(N_DOF, bool)] + [rng.random(N_DOF) < p for p in (0.2, 0.5, 0.8)]:
        got = np.asarray(fn(jnp.asarray(mask)))
        assert got.dtype == dtype and np.all(got[mask] == 0)
        np.testing.assert_allclose(got, _block_std(model, mask), rtol=1e-10 if dtype == np.float64 else 2e-4, atol=1e-12)


def test_out_of_limits_angles_are_clamped_and_reported(client, model):
    seq = client.send({"type": "set", "name": "I3x", "value": 9.0})
    f = client.frame(seq)
    note = client.text("notice", seq)
    assert "I3x" in note["message"] and "clamped" in note["message"] and note["level"] == "warning"
    assert f["theta"][dof_index("I3x")] == pytest.approx(model.upper[dof_index("I3x")])
    f = client.request({"type": "set", "name": "I3x", "value": -3.0})
    assert f["theta"][dof_index("I3x")] == pytest.approx(model.lower[dof_index("I3x")])
    assert "clamped" in client.text("notice")["message"]


@pytest.mark.parametrize(
    "raw, match",
    [
        ("{not json", "malformed message \\(not JSON\\)"),
        ("[1, 2]", "expected a JSON object, got list"),
        ('{"seq": 3}', "no 'type'"),
        ('{"type": "warp", "seq": 3}', "unknown message type 'warp'"),
        ('{"type": "set", "name": "X9x", "value": 0.1}', "unknown DOF name 'X9x'"),
        ('{"type": "set", "name": "I2x", "value": "big"}', "must be a finite number"),
        ('{"type": "set", "name": "I2x", "value": NaN}', "must be a finite number"),
        ('{"type": "pin", "name": "I2x", "pinned": "yes"}', "must be true or false"),
        ('{"type": "mode", "mode": "fly"}', "mode must be one of"),
        ('{"type": "preset", "name": "wave"}', "unknown preset 'wave'"),
        ('{"type": "key_delete", "index": 4}', "out of range"),
        ('{"type": "camera", "camera": {"position": [0, 0]}}', "camera.position must be a list of 3"),
        ('{"type": "export", "format": "bmp"}', "unknown export format 'bmp'"),
        ('{"type": "export", "format": "gif"}', "no keyframes to animate"),
        ('{"type": "export", "format": "obj", "width": 5000}', "width must be an integer in"),
    ],
)
def test_bad_messages_get_a_clear_error_and_the_server_goes_on(client, model, raw, match, caplog):
    caplog.set_level(logging.WARNING, logger="jaxhand.render.gui")
    client.send(raw)
    err = client.text("error")
    assert err["type"] == "error"
    assert re.search(match, err["message"]), err["message"]
    assert any(re.search(match, r.getMessage()) for r in caplog.records if r.name == "jaxhand.render.gui")  # and in the log
    f = client.request({"type": "set", "name": "L2x", "value": 0.4})  # still answering, state intact
    assert f["theta"][dof_index("L2x")] == pytest.approx(0.4, abs=1e-12)


def test_binary_messages_are_refused(client):
    client.ws.send(b"\x00\x01")
    assert "binary messages are not understood" in client.text("error")["message"]


def test_pin_keeps_the_shown_angle_and_unpin_lets_it_follow(client, model):
    f = client.request({"type": "set", "name": "R2x", "value": 1.2})
    shown = f["theta"][dof_index("L2x")]
    f = client.request({"type": "pin", "name": "L2x", "pinned": True})
    assert f["pinned"][dof_index("L2x")] and f["theta"][dof_index("L2x")] == pytest.approx(shown, abs=1e-12)
    f = client.request({"type": "set", "name": "R2x", "value": 0.0})
    assert f["theta"][dof_index("L2x")] == pytest.approx(shown, abs=1e-12)  # pinned: stays
    f = client.request({"type": "pin", "name": "L2x", "pinned": False})
    mask = np.asarray(f["pinned"], bool)
    want = model.solve_pinned(mask, np.where(mask, f["theta"], 0.0)).theta
    assert f["theta"][dof_index("L2x")] == pytest.approx(want[dof_index("L2x")], abs=1e-9)  # free: follows R2x back
    f = client.request({"type": "pin", "names": list(DOF_NAMES), "pinned": False})
    assert not any(f["pinned"])


def test_drive_mode_uses_natural_posture(client, model):
    f = client.request({"type": "mode", "mode": "drive"})
    assert f["mode"] == "drive"
    f = client.request({"type": "set", "name": "I3x", "value": 1.5})
    tau = np.zeros(N_DOF)
    tau[dof_index("I3x")] = 1.5
    assert f["tau"][dof_index("I3x")] == pytest.approx(1.5)
    expected = np.asarray(natural_posture(model.dynamics, jnp.asarray(tau), limits=model.limits))
    np.testing.assert_allclose(f["theta"], expected, atol=1e-10)
    assert f["theta"][dof_index("I4x")] > 0.1  # the DIP follows the PIP through the coupling
    _check_mesh(model, f)
    seq = client.send({"type": "set", "name": "I3x", "value": 50.0})
    f = client.frame(seq)
    assert "N·m" in client.text("notice", seq)["message"] and f["tau"][dof_index("I3x")] == pytest.approx(5.0)
    f = client.request({"type": "mode", "mode": "pin"})
    assert f["mode"] == "pin" and not any(f["pinned"])


def test_undo_redo_one_drag_is_one_step(client, model):
    before = client.request({"type": "set", "name": "I2x", "value": 0.2})
    for v in (0.4, 0.6, 0.8, 1.0):
        f = client.request({"type": "set", "name": "I2x", "value": v, "gesture": "drag-1"})
    assert f["theta"][dof_index("I2x")] == pytest.approx(1.0) and f["can_undo"]
    f = client.request({"type": "undo"})
    np.testing.assert_allclose(f["theta"], before["theta"], atol=1e-12)
    assert f["can_redo"]
    f = client.request({"type": "redo"})
    assert f["theta"][dof_index("I2x")] == pytest.approx(1.0)
    f = client.request({"type": "undo"})
    f = client.request({"type": "undo"})  # the first set: back to rest
    np.testing.assert_allclose(f["theta"], _relaxed(model), atol=1e-12)
    seq = client.send({"type": "undo"})
    client.frame(seq)
    assert client.text("notice", seq)["message"] == "nothing to undo"
    # a new edit clears redo
    client.request({"type": "redo"})
    f = client.request({"type": "set", "name": "M2x", "value": 0.5})
    assert not f["can_redo"]


def test_presets_and_reset(client, model):
    for name, pins in PRESETS.items():
        f = client.request({"type": "preset", "name": name})
        assert sum(f["pinned"]) == len(pins)
        for dof, deg in pins.items():
            i = dof_index(dof)
            assert f["theta"][i] == pytest.approx(min(max(_rad(deg), model.lower[i]), model.upper[i]), abs=1e-12)
        assert np.all(np.asarray(f["theta"]) >= model.lower - 1e-9) and np.all(np.asarray(f["theta"]) <= model.upper + 1e-9)
    fist = client.request({"type": "preset", "name": "fist"})
    assert fist["theta"][dof_index("I4x")] > 0.5  # DIPs are free and curl with the PIPs
    f = client.request({"type": "reset"})
    assert not any(f["pinned"]) and f["mode"] == "pin"
    np.testing.assert_allclose(f["theta"], _relaxed(model), atol=1e-12)
    f = client.request({"type": "undo"})
    np.testing.assert_allclose(f["theta"], fist["theta"], atol=1e-12)


def test_moves_that_pile_up_are_solved_once(client, server, model):
    # Hold the solver thread, send a burst of moves: they queue up behind the first one, and
    # only the state after the last one is solved.
    gate = threading.Event()
    server.server._solver.submit(gate.wait, 30)
    seqs = [client.send({"type": "set", "name": "M2x", "value": 0.01 * k, "gesture": "burst"}) for k in range(40)]
    time.sleep(0.5)
    gate.set()
    frames = []
    while True:
        f = client.frame()
        frames.append(f)
        if f["ack"] == seqs[-1]:
            break
    assert len(frames) <= 2  # the first move (already being solved when the rest came), then the last
    assert f["theta"][dof_index("M2x")] == pytest.approx(0.39, abs=1e-12)
    _check_mesh(model, f)
    f = client.request({"type": "undo"})  # the whole burst was one gesture
    assert f["theta"][dof_index("M2x")] == pytest.approx(_relaxed(model)[dof_index("M2x")], abs=1e-12)


def test_the_editor_stays_live_during_an_animation_export(client, server):
    client.request({"type": "key_add"})
    client.request({"type": "preset", "name": "fist"})
    client.request({"type": "key_add", "time": 3.0})
    gate = threading.Event()
    server.server._render.pool.submit(gate.wait, 30)  # the render thread is busy
    seq = client.send({"type": "export", "format": "gif", "width": 64, "height": 64, "fps": 4})
    f = client.request({"type": "set", "name": "I2x", "value": 0.5})  # answered meanwhile
    assert f["theta"][dof_index("I2x")] == pytest.approx(0.5)
    assert not [m for m in client.texts if m["type"] == "export"]
    gate.set()
    assert client.text("export", seq)["frames"] == 13


# ------------------------------------------------------------------------------ keyframes


def test_keyframes_add_replace_move_delete_and_scrub(client, model):
    open_ = client.request({"type": "preset", "name": "open"})
    f = client.request({"type": "key_add"})
    assert [k["time"] for k in f["keys"]] == [0.0]
    fist = client.request({"type": "preset", "name": "fist"})
    f = client.request({"type": "key_add"})  # default: one second after the last key
    assert [k["time"] for k in f["keys"]] == [0.0, 1.0] and f["duration"] == 1.0
    assert set(f["keys"][1]["angles"]) == set(PRESETS["fist"])
    # halfway: pinned in either key -> interpolated between the two completed postures; rest solved
    f = client.request({"type": "scrub", "time": 0.5})
    assert f["view_time"] == 0.5
    mask = np.array([n in PRESETS["open"] or n in PRESETS["fist"] for n in DOF_NAMES])
    assert f["shown_pinned"] == mask.tolist() and f["pinned"] == [n in PRESETS["fist"] for n in DOF_NAMES]
    mid = 0.5 * (np.asarray(open_["theta"]) + np.asarray(fist["theta"]))
    np.testing.assert_allclose(np.asarray(f["theta"])[mask], mid[mask], atol=1e-10)
    np.testing.assert_allclose(f["theta"], _completed(model, mask, np.where(mask, mid, 0.0)), atol=1e-10)
    _check_mesh(model, f)
    # the ends and beyond
    f = client.request({"type": "scrub", "time": 0.0})
    np.testing.assert_allclose(f["theta"], open_["theta"], atol=1e-10)
    f = client.request({"type": "scrub", "time": 7.0})
    np.testing.assert_allclose(f["theta"], fist["theta"], atol=1e-10)
    # move, replace, delete
    f = client.request({"type": "key_move", "index": 1, "time": 2.0})
    assert [k["time"] for k in f["keys"]] == [0.0, 2.0]
    f = client.request({"type": "key_move", "index": 0, "time": 3.0})  # keys stay sorted
    assert [k["time"] for k in f["keys"]] == [2.0, 3.0]
    assert set(f["keys"][1]["angles"]) == set(PRESETS["open"])
    client.request({"type": "preset", "name": "point"})
    f = client.request({"type": "key_replace", "index": 0})
    assert set(f["keys"][0]["angles"]) == set(PRESETS["point"]) and f["keys"][0]["time"] == 2.0
    seq = client.send({"type": "key_add", "time": 3.0})
    assert "already a keyframe at t = 3 s" in client.text("error", seq)["message"]
    f = client.request({"type": "key_delete", "index": 1})
    assert [k["time"] for k in f["keys"]] == [2.0]
    f = client.request({"type": "undo"})
    assert [k["time"] for k in f["keys"]] == [2.0, 3.0]


def test_editing_from_a_scrubbed_frame_starts_there(client):
    client.request({"type": "preset", "name": "open"})
    client.request({"type": "key_add", "time": 0.0})
    client.request({"type": "preset", "name": "fist"})
    client.request({"type": "key_add", "time": 1.0})
    shown = client.request({"type": "scrub", "time": 0.25})
    f = client.request({"type": "set", "name": "T3x", "value": 0.1})
    assert f["view_time"] is None
    np.testing.assert_allclose(np.delete(f["theta"], [dof_index("T3x")]), np.delete(shown["theta"], [dof_index("T3x")]), atol=1e-10)


# ------------------------------------------------------------------------------ exports and sessions


def test_mesh_exports_parse_back(client, model):
    trimesh = pytest.importorskip("trimesh")
    f = client.request({"type": "preset", "name": "pinch"})
    v_expected = np.asarray(_posed(model, f["theta"])[0])
    for fmt in ("obj", "glb"):
        seq = client.send({"type": "export", "format": fmt})
        msg = client.text("export", seq)
        assert msg["filename"] == f"hand.{fmt}"
        data = client.download(msg["url"])
        assert len(data) == msg["bytes"]
        mesh = trimesh.load(io.BytesIO(data), file_type=fmt, force="mesh", process=False)
        assert len(mesh.faces) == len(client.faces)
        np.testing.assert_allclose(np.asarray(mesh.vertices), v_expected, atol=1e-5)


def test_a_download_is_sent_in_bounded_chunks(server, monkeypatch):
    """A download was read whole into memory (and copied again into the response); it is read
    and sent `DOWNLOAD_CHUNK` bytes at a time, with its length, and arrives byte for byte."""
    from jaxhand.render.gui import exports as exports_module
    from jaxhand.render.gui import server as server_module

    chunk, reads = 4096, []

    class Recorded:
        def __init__(self, fh):
            self.fh = fh

        def read(self, n=-1):
            reads.append(n)
            return self.fh.read(n)

        def __getattr__(self, name):
            return getattr(self.fh, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

    real_open = exports_module.Download.open
    monkeypatch.setattr(server_module, "DOWNLOAD_CHUNK", chunk)
    monkeypatch.setattr(exports_module.Download, "open", lambda self: Recorded(real_open(self)))
    downloads = server.server._downloads
    data = np.random.default_rng(0).integers(0, 256, 10 * chunk + 123, dtype=np.uint8).tobytes()
    path = downloads.reserve("big.bin")
    path.write_bytes(data)
    url = downloads.add(path, "application/octet-stream")
    with urllib.request.urlopen(server.origin + url, timeout=60) as r:
        assert r.headers["Content-Length"] == str(len(data))
        assert r.headers["Content-Disposition"] == 'attachment; filename="big.bin"'
        got = r.read()
    assert got == data
    assert len(reads) == 11 and all(0 < n <= chunk for n in reads), reads
    empty = downloads.reserve("empty.txt")
    empty.write_bytes(b"")
    with urllib.request.urlopen(server.origin + downloads.add(empty, "text/plain"), timeout=60) as r:
        assert r.read() == b"" and r.headers["Content-Length"] == "0"
    with pytest.raises(urllib.error.HTTPError, match="404"):  # the token and the name must both match
        urllib.request.urlopen(server.origin + url.replace("big.bin", "other.bin"), timeout=30)


def test_animation_exports_render_the_keyframes(client):
    iio = pytest.importorskip("imageio.v3")
    client.request({"type": "preset", "name": "open"})
    client.request({"type": "key_add"})
    client.request({"type": "preset", "name": "fist"})
    client.request({"type": "key_add", "time": 0.5})
    for fmt, fps, size in (("gif", 10, (96, 80)), ("mp4", 8, (128, 96))):
        seq = client.send({"type": "export", "format": fmt, "fps": fps, "width": size[0], "height": size[1]})
        msg = client.text("export", seq)
        assert msg["frames"] == int(0.5 * fps) + 1
        frames = iio.imread(client.download(msg["url"]), index=None, extension=f".{fmt}")
        assert frames.shape[0] == msg["frames"] and frames.shape[1:3] == (size[1], size[0])
        # the hand is drawn (not a blank image) and it moves between the first and last frame
        first, last = frames[0].astype(float), frames[-1].astype(float)
        assert (first[..., :3].min(axis=-1) < 200).mean() > 0.02
        assert np.abs(first - last).mean() > 1.0


def test_session_round_trip(server, model):
    a = Client(server)
    try:
        a.request({"type": "preset", "name": "point"})
        a.request({"type": "key_add"})
        a.request({"type": "preset", "name": "pinch"})
        a.request({"type": "key_add", "time": 1.5})
        a.request({"type": "set", "name": "L2x", "value": 0.7})
        cam = {"position": [0.1, -0.2, 0.4], "target": [0.0, -0.1, 0.0], "up": [0.0, 1.0, 0.0], "fov": 35.0}
        a.send({"type": "camera", "camera": cam})
        a.send({"type": "fps", "fps": 12})
        seq = a.send({"type": "export", "format": "session"})
        msg = a.text("export", seq)
        data = json.loads(a.download(msg["url"]))
        state = a.last
    finally:
        a.close()
    assert data["format"] == SESSION_FORMAT and data["version"] == SESSION_VERSION
    assert data["camera"] == cam and data["fps"] == 12 and len(data["keyframes"]) == 2
    b = Client(server)
    try:
        f = b.request({"type": "load_session", "session": data})
        assert f["camera"] == cam and f["fps"] == 12
        assert f["keys"] == state["keys"] and f["pinned"] == state["pinned"]
        np.testing.assert_allclose(f["theta"], state["theta"], atol=1e-12)
        seq = b.send({"type": "export", "format": "session"})
        assert json.loads(b.download(b.text("export", seq)["url"])) == data
        # another version, another format, bad content: refused with a clear message, state kept
        for bad, match in (
            ({**data, "version": 99}, "session file version 99 is not supported: this editor reads version 1"),
            ({**data, "format": "other"}, "not a jaxhand session file"),
            ({**data, "pinned": ["Q1x"]}, "unknown DOF name 'Q1x'"),
            ("text", "must hold a JSON object"),
        ):
            seq = b.send({"type": "load_session", "session": bad})
            assert match in b.text("error", seq)["message"]
        f = b.request({"type": "hello"})
        np.testing.assert_allclose(f["theta"], state["theta"], atol=1e-12)
        f = b.request({"type": "undo"})  # loading was one undoable step
        np.testing.assert_allclose(f["theta"], _relaxed(model), atol=1e-12)
    finally:
        b.close()


# ------------------------------------------------------------------------------ the session alone


def test_session_errors_leave_the_state_unchanged():
    s = Session(-np.ones(N_DOF), np.ones(N_DOF), lambda m, v: np.where(m, v, 0.0))
    s.apply({"type": "set", "name": "I2x", "value": 0.5})
    before = s.to_json()
    with pytest.raises(ProtocolError, match="unknown DOF name 'nope'"):
        s.apply({"type": "set", "values": {"I3x": 0.2, "nope": 0.1}})
    with pytest.raises(ProtocolError, match="a message must be a JSON object"):
        s.apply(["set"])
    with pytest.raises(ProtocolError, match="'time' must be in"):
        s.apply({"type": "key_add", "time": -1})
    with pytest.raises(ProtocolError, match="integer 'index'"):
        s.apply({"type": "key_move", "index": "0", "time": 1})
    with pytest.raises(ProtocolError, match="gesture must be a string or an integer"):
        s.apply({"type": "set", "name": "I2x", "value": 0.1, "gesture": [1]})
    twice = {**before, "keyframes": [{"time": 1.0, "angles": {"I2x": 0.1}}, {"time": 1.0, "angles": {"I2x": 0.3}}]}
    with pytest.raises(ProtocolError, match=r"two keyframes at t = 1 s \(keyframes\[1\]\)"):  # key_add refuses it
        s.apply({"type": "load_session", "session": twice})
    assert s.to_json() == before and len(s.undo_stack) == 1


def test_main_rejects_a_bad_port(capsys):
    with pytest.raises(SystemExit):
        main(["--port", "70000"])
    assert "--port must be in [0, 65535]" in capsys.readouterr().err
