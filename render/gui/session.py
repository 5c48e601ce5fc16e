"""The editor's state and what each protocol message does to it (no I/O, no GL).

A `Session` holds what the user has set: the mode (``"pin"``: pinned angles are known and the
free ones follow from `complete_posture`; ``"drive"``: the sliders set direct inputs τ̂ and the
hand takes `natural_posture`), the 25 slider values, which DOF are pinned, τ̂, the keyframes
and the camera. `Session.apply(message)` validates one decoded JSON message, changes the state
and returns the notices to report; a bad message raises `ProtocolError` with a message for the
page and the log, and leaves the state as it was.

**Undo.** Every change of the pose or of the keys pushes one snapshot; messages that carry the
same ``gesture`` id as the previous change (all the moves of one slider drag) share one step.
Snapshots share the (immutable) keyframes, so a step costs three (25,) arrays whatever the number
of keys; the history is bounded in steps (`MAX_HISTORY`) and in keyframes that no other step
holds (`MAX_HISTORY_KEYS`), so a client's memory stays bounded whatever it sends.

**Bounded work.** Every field is checked for its type, range and size before anything is done
(`jaxhand.render.gui.fields`).

**Keyframes** store the pinned angles at a time [s] (`jaxhand.render.gui.keyframes`: between
two keys the angles pinned in either are interpolated between the keys' completed postures, and
the rest is solved per frame, the paper's animation from key angles).

**Session files** are versioned JSON (`SESSION_FORMAT`, `SESSION_VERSION`): keys, pins, values,
τ̂, mode and camera.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from jaxhand.skeleton import DOF_NAMES, FINGER_NAMES, FINGERS, N_DOF

from .fields import ProtocolError, check_camera, check_dof, check_dof_list, check_gesture, finite_number, index_field, number_field, short
from .keyframes import Key, complete_keys, interpolate_keys

SESSION_FORMAT = "jaxhand-gui-session"
SESSION_VERSION = 1
MODES = ("pin", "drive")
TAU_LIMIT = 5.0
"""Bound on each direct input τ̂ the editor accepts [N·m] (the τ̂ sliders span ±2)."""
TAU_SLIDER = 2.0
MAX_HISTORY = 500
MAX_HISTORY_KEYS = 5000
"""Keyframes held by the undo history beyond those of the current state (about 1 kB each)."""
MAX_KEYS = 200
MAX_TIME = 3600.0

_DEG = math.pi / 180.0

PRESETS: dict[str, dict[str, float]] = {
    # Pinned angles [deg]; the DOF not named are free and follow from the model.
    "rest": {},
    "open": {
        **{f"{f}{j}x": 0.0 for f in "IMRL" for j in (2, 3, 4)},
        "I2z": -12.0, "M2z": 0.0, "R2z": 8.0, "L2z": 16.0,
        "T1x": -10.0, "T1z": -20.0, "T2x": 0.0, "T3x": 0.0,
    },
    "fist": {
        **{f"{f}2x": 85.0 for f in "IMRL"},
        **{f"{f}3x": 95.0 for f in "IMRL"},
        "T1x": 35.0, "T1z": 25.0, "T2x": 45.0, "T3x": 40.0,
    },
    "pinch": {
        "I2x": 40.0, "I3x": 45.0, "I4x": 25.0,
        "T1x": 30.0, "T1z": 35.0, "T2x": 20.0, "T3x": 15.0,
    },
    "point": {
        "I2x": 0.0, "I3x": 0.0, "I4x": 0.0,
        **{f"{f}2x": 80.0 for f in "MRL"},
        **{f"{f}3x": 90.0 for f in "MRL"},
        "T1x": 30.0, "T1z": 20.0, "T2x": 40.0, "T3x": 35.0,
    },
}


def dof_groups() -> list[dict[str, Any]]:
    """The DOF grouped by finger, for the page: ``[{"finger": "T", "label": "thumb", "dofs": [...]}, ...]``."""
    return [{"finger": f, "label": FINGER_NAMES[f], "dofs": [n for n in DOF_NAMES if n[0] == f]} for f in FINGERS]


def dof_label(name: str) -> str:
    joint = {"T": ("CMC", "MCP", "IP")}.get(name[0], ("CMC", "MCP", "PIP", "DIP"))[int(name[1]) - 1]
    kind = "flexion" if name[2] == "x" else "abduction"
    return f"{FINGER_NAMES[name[0]]} {joint} {kind}"


@dataclass
class State:
    mode: str = "pin"
    values: np.ndarray = field(default_factory=lambda: np.zeros(N_DOF))
    pinned: np.ndarray = field(default_factory=lambda: np.zeros(N_DOF, bool))
    tau: np.ndarray = field(default_factory=lambda: np.zeros(N_DOF))
    keys: list[Key] = field(default_factory=list)

    def copy(self) -> State:
        """A snapshot: the arrays copied, the (immutable) keys shared."""
        return State(self.mode, self.values.copy(), self.pinned.copy(), self.tau.copy(), list(self.keys))


class Session:
    """Editor state with undo/redo, keyframes and session files.

    **Arguments:**

    - `lower`, `upper`: (25,) joint limits [rad]; pinned angles are clamped into them.
    - `complete`: ``complete(mask (N, 25) bool, values (N, 25)) -> theta (N, 25)``, the
      completed posture (for keyframe interpolation).
    """

    def __init__(self, lower, upper, complete: Callable[[np.ndarray, np.ndarray], np.ndarray]):
        self.lower = np.asarray(lower, np.float64)
        self.upper = np.asarray(upper, np.float64)
        self.complete = complete
        self.state = State()
        self.undo_stack: list[State] = []
        self.redo_stack: list[State] = []
        self._weights: list[int] = []  # per undo step: keys it holds that the step below does not
        self.camera: dict[str, Any] | None = None
        self.fps = 24.0
        self.view_time: float | None = None  # set by "scrub": the frame shown is the animation's
        self._gesture: Any = None
        self.shown = np.zeros(N_DOF)  # the last solved angles (see `set_displayed`)

    # ------------------------------------------------------------------ history

    def _step(self, gesture: Any = None) -> None:
        """Record the state before a change (one step per gesture)."""
        if gesture is not None and gesture == self._gesture:
            return
        self._gesture = gesture
        self._push_undo(self.state.copy())
        self.redo_stack.clear()

    def _push_undo(self, snap: State) -> None:
        below = {id(k) for k in self.undo_stack[-1].keys} if self.undo_stack else set()
        self.undo_stack.append(snap)
        self._weights.append(sum(id(k) not in below for k in snap.keys))
        while len(self.undo_stack) > MAX_HISTORY or (len(self.undo_stack) > 1 and sum(self._weights) > MAX_HISTORY_KEYS):
            del self.undo_stack[0], self._weights[0]
            self._weights[0] = len(self.undo_stack[0].keys)  # the new bottom step holds all its keys

    def _pop_undo(self) -> State:
        self._weights.pop()
        return self.undo_stack.pop()

    @property
    def history_keys(self) -> int:
        """Keyframes held by the undo history, each counted once per run of steps sharing it
        (bounded by `MAX_HISTORY_KEYS`)."""
        return sum(self._weights)

    def _edit(self, msg: dict) -> None:
        """Begin an edit: one undo step, starting from the scrubbed frame if one is shown."""
        self._step(check_gesture(msg.get("gesture")))
        if self.view_time is not None:
            mask, values = self.pins_at(self.view_time)
            self.state.pinned, self.state.values = mask, np.where(mask, values, self.state.values)
            self.state.mode = "pin"
            self.view_time = None

    @property
    def can_undo(self) -> bool:
        return bool(self.undo_stack)

    @property
    def can_redo(self) -> bool:
        return bool(self.redo_stack)

    # ------------------------------------------------------------------ values

    def clamp(self, i: int, value: float, notices: list[str]) -> float:
        lo, hi = self.lower[i], self.upper[i]
        if value < lo or value > hi:
            c = float(min(max(value, lo), hi))
            notices.append(
                f"{DOF_NAMES[i]} = {value:.4g} rad is outside its limits [{lo:.4g}, {hi:.4g}] rad; clamped to {c:.4g}"
            )
            return c
        return value

    def _clamp_tau(self, i: int, value: float, notices: list[str]) -> float:
        if abs(value) > TAU_LIMIT:
            c = math.copysign(TAU_LIMIT, value)
            notices.append(f"direct input on {DOF_NAMES[i]} = {value:.4g} N·m is outside ±{TAU_LIMIT:g} N·m; clamped to {c:g}")
            return c
        return value

    def set_displayed(self, theta: np.ndarray) -> None:
        """Remember the last solved angles: a DOF pinned later starts where it is shown."""
        self.shown = np.asarray(theta, np.float64)

    # ------------------------------------------------------------------ keyframes

    def key_thetas(self, keys: list[Key] | None = None) -> np.ndarray:
        """(K, 25) completed postures of the keys (default: the current ones), computed once per
        key, in batches of `KEY_CHUNK`."""
        keys = self.state.keys if keys is None else keys
        return complete_keys(keys, self.complete)

    @property
    def duration(self) -> float:
        return self.state.keys[-1].time if self.state.keys else 0.0

    def pins_at_many(self, times: np.ndarray, keys: list[Key] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Pinned masks and values (N, 25) of the animation of `keys` (default: the current
        ones) at `times` [s]."""
        keys = self.state.keys if keys is None else keys
        times = np.atleast_1d(np.asarray(times, np.float64))
        if not keys:
            s = self.state
            return np.broadcast_to(s.pinned, times.shape + (N_DOF,)).copy(), np.broadcast_to(s.values, times.shape + (N_DOF,)).copy()
        return interpolate_keys(keys, self.key_thetas(keys), times)

    def pins_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        m, v = self.pins_at_many(np.array([t]))
        return m[0], v[0]

    def animation_times(self, fps: float | None = None) -> np.ndarray:
        fps = fps or self.fps
        if not self.state.keys:
            return np.zeros(1)
        n = max(1, int(math.floor(self.duration * fps + 1e-9)) + 1)
        return np.arange(n) / fps

    def _insert_key(self, key: Key) -> int:
        keys = self.state.keys
        keys.append(key)
        keys.sort(key=lambda k: k.time)
        return keys.index(key)

    def _current_key(self, t: float) -> Key:
        s = self.state
        return Key(t, s.pinned, s.values)

    # ------------------------------------------------------------------ session files

    def to_json(self) -> dict[str, Any]:
        s = self.state
        return {
            "format": SESSION_FORMAT,
            "version": SESSION_VERSION,
            "mode": s.mode,
            "angles": {n: float(v) for n, v in zip(DOF_NAMES, s.values)},
            "pinned": [n for n, p in zip(DOF_NAMES, s.pinned) if p],
            "tau": {n: float(v) for n, v in zip(DOF_NAMES, s.tau)},
            "keyframes": [k.to_json() for k in s.keys],
            "camera": self.camera,
            "fps": self.fps,
        }

    def state_from_json(self, data: Any, notices: list[str]) -> tuple[State, dict | None, float]:
        if not isinstance(data, dict):
            raise ProtocolError(f"a session file must hold a JSON object, got {type(data).__name__}")
        if data.get("format") != SESSION_FORMAT:
            raise ProtocolError(f"not a jaxhand session file (format {short(data.get('format'))}, expected {SESSION_FORMAT!r})")
        version = data.get("version")
        if version != SESSION_VERSION:
            raise ProtocolError(
                f"session file version {short(version)} is not supported: this editor reads version {SESSION_VERSION}"
            )
        st = State()
        mode = data.get("mode", "pin")
        if mode not in MODES:
            raise ProtocolError(f"session mode must be one of {MODES}, got {short(mode)}")
        st.mode = mode
        for name, v in _dict(data, "angles").items():
            i = check_dof(name)
            st.values[i] = self.clamp(i, finite_number(v, f"angles.{name}"), notices)
        for i in check_dof_list(data.get("pinned", []), "session 'pinned'"):
            st.pinned[i] = True
        for name, v in _dict(data, "tau").items():
            i = check_dof(name)
            st.tau[i] = self._clamp_tau(i, finite_number(v, f"tau.{name}"), notices)
        keys = data.get("keyframes", [])
        if not isinstance(keys, list) or len(keys) > MAX_KEYS:
            raise ProtocolError(f"session 'keyframes' must be a list of at most {MAX_KEYS} keys, got {short(keys)}")
        for n, k in enumerate(keys):
            if not isinstance(k, dict):
                raise ProtocolError("each keyframe must be an object with 'time' and 'angles'")
            t = finite_number(k.get("time"), f"keyframes[{n}].time", 0.0, MAX_TIME)
            if any(abs(other.time - t) < 1e-9 for other in st.keys):  # as key_add refuses it
                raise ProtocolError(f"session 'keyframes': two keyframes at t = {t:g} s (keyframes[{n}])")
            mask, values = np.zeros(N_DOF, bool), np.zeros(N_DOF)
            for name, v in _dict(k, "angles").items():
                i = check_dof(name)
                mask[i], values[i] = True, self.clamp(i, finite_number(v, f"keyframes[{n}].angles.{name}"), notices)
            st.keys.append(Key(t, mask, values))
        st.keys.sort(key=lambda k: k.time)
        cam = data.get("camera")
        cam = None if cam is None else check_camera(cam)
        fps = number_field(data, "fps", default=24.0, lo=1.0, hi=120.0)
        return st, cam, fps

    # ------------------------------------------------------------------ messages

    def apply(self, msg: Any) -> list[str]:
        """Apply one decoded message; return notices (clamped values and the like).

        Raises `ProtocolError` for a message it cannot act on; the state is then unchanged.
        """
        if not isinstance(msg, dict):
            raise ProtocolError(f"a message must be a JSON object, got {type(msg).__name__}")
        kind = msg.get("type")
        handler = _HANDLERS.get(kind) if isinstance(kind, str) else None
        if handler is None:
            raise ProtocolError(f"unknown message type {short(kind)}; expected one of {', '.join(sorted(_HANDLERS))}")
        saved = (
            self.state.copy(), list(self.undo_stack), list(self._weights), list(self.redo_stack),
            self.view_time, self._gesture, self.camera, self.fps,
        )
        notices: list[str] = []
        try:
            handler(self, msg, notices)
        except ProtocolError:
            (self.state, self.undo_stack, self._weights, self.redo_stack,
             self.view_time, self._gesture, self.camera, self.fps) = saved
            raise
        return notices

    def _on_set(self, msg, notices):
        updates = msg.get("values")
        if updates is None:
            updates = {msg.get("name"): msg.get("value")}
        if not isinstance(updates, dict) or not updates:
            raise ProtocolError("'set' needs a DOF 'name' and a 'value', or 'values': {name: value}")
        if len(updates) > N_DOF:
            raise ProtocolError(f"'set' names {len(updates)} DOF; there are only {N_DOF}")
        parsed = [(check_dof(n), number_field({"value": v}, "value")) for n, v in updates.items()]
        self._edit(msg)
        s = self.state
        for i, v in parsed:
            if s.mode == "drive":
                s.tau[i] = self._clamp_tau(i, v, notices)
            else:
                s.values[i] = self.clamp(i, v, notices)
                s.pinned[i] = True  # moving a slider pins that DOF

    def _on_pin(self, msg, notices):
        names = msg.get("names", [msg.get("name")])
        if not isinstance(names, list):
            raise ProtocolError("'pin' needs a DOF 'name' or a list 'names'")
        idx = check_dof_list(names, "'pin'")
        pinned = msg.get("pinned", True)
        if not isinstance(pinned, bool):
            raise ProtocolError(f"'pinned' must be true or false, got {short(pinned)}")
        self._edit(msg)
        s = self.state
        for i in idx:
            if pinned and not s.pinned[i]:
                s.values[i] = self.clamp(i, float(self.shown[i]), notices)
            s.pinned[i] = pinned

    def _on_mode(self, msg, notices):
        mode = msg.get("mode")
        if mode not in MODES:
            raise ProtocolError(f"mode must be one of {MODES}, got {short(mode)}")
        if mode != self.state.mode or self.view_time is not None:
            self._edit(msg)
            self.state.mode = mode

    def _on_preset(self, msg, notices):
        name = msg.get("name")
        if not isinstance(name, str) or name not in PRESETS:
            raise ProtocolError(f"unknown preset {short(name)}; expected one of {', '.join(PRESETS)}")
        self._edit(msg)
        s = self.state
        s.mode = "pin"
        s.pinned = np.zeros(N_DOF, bool)
        s.values = np.zeros(N_DOF)
        s.tau = np.zeros(N_DOF)
        for n, deg in PRESETS[name].items():
            i = DOF_NAMES.index(n)
            s.pinned[i], s.values[i] = True, self.clamp(i, deg * _DEG, notices)

    def _on_reset(self, msg, notices):
        self._edit(msg)
        keys = self.state.keys
        self.state = State(keys=keys)

    def _on_undo(self, msg, notices):
        self.view_time = None
        self._gesture = None
        if not self.undo_stack:
            notices.append("nothing to undo")
            return
        self.redo_stack.append(self.state)
        self.state = self._pop_undo()

    def _on_redo(self, msg, notices):
        self.view_time = None
        self._gesture = None
        if not self.redo_stack:
            notices.append("nothing to redo")
            return
        self._push_undo(self.state)
        self.state = self.redo_stack.pop()

    def _on_key_add(self, msg, notices):
        keys = self.state.keys
        if len(keys) >= MAX_KEYS:
            raise ProtocolError(f"at most {MAX_KEYS} keyframes")
        default = keys[-1].time + 1.0 if keys else 0.0
        t = number_field(msg, "time", default=default, lo=0.0, hi=MAX_TIME)
        if any(abs(k.time - t) < 1e-9 for k in keys):
            raise ProtocolError(f"there is already a keyframe at t = {t:g} s (use key_replace)")
        self._edit(msg)
        self._insert_key(self._current_key(t))

    def _on_key_replace(self, msg, notices):
        i = index_field(msg, "index", len(self.state.keys))
        self._edit(msg)
        keys = self.state.keys
        keys[i] = self._current_key(keys[i].time)

    def _on_key_delete(self, msg, notices):
        i = index_field(msg, "index", len(self.state.keys))
        self._edit(msg)
        del self.state.keys[i]

    def _on_key_move(self, msg, notices):
        i = index_field(msg, "index", len(self.state.keys))
        t = number_field(msg, "time", lo=0.0, hi=MAX_TIME)
        if any(abs(k.time - t) < 1e-9 for j, k in enumerate(self.state.keys) if j != i):
            raise ProtocolError(f"there is already a keyframe at t = {t:g} s")
        self._step(check_gesture(msg.get("gesture")))
        self.view_time = None
        key = self.state.keys.pop(i)
        self._insert_key(key.at(t))

    def _on_scrub(self, msg, notices):
        self.view_time = number_field(msg, "time", lo=0.0, hi=MAX_TIME)

    def _on_camera(self, msg, notices):
        self.camera = check_camera(msg.get("camera"))

    def _on_fps(self, msg, notices):
        self.fps = number_field(msg, "fps", lo=1.0, hi=120.0)

    def _on_load_session(self, msg, notices):
        state, cam, fps = self.state_from_json(msg.get("session"), notices)
        self._step(None)
        self.state, self.camera, self.fps, self.view_time = state, cam, fps, None


def _dict(data: dict, name: str) -> dict:
    v = data.get(name, {})
    if not isinstance(v, dict):
        raise ProtocolError(f"session {name!r} must be an object {{dof_name: value}}")
    if len(v) > N_DOF:
        raise ProtocolError(f"session {name!r} names {len(v)} DOF; there are only {N_DOF}")
    return v


_HANDLERS: dict[str, Callable[[Session, dict, list[str]], None]] = {
    "set": Session._on_set,
    "pin": Session._on_pin,
    "mode": Session._on_mode,
    "preset": Session._on_preset,
    "reset": Session._on_reset,
    "undo": Session._on_undo,
    "redo": Session._on_redo,
    "key_add": Session._on_key_add,
    "key_replace": Session._on_key_replace,
    "key_delete": Session._on_key_delete,
    "key_move": Session._on_key_move,
    "scrub": Session._on_scrub,
    "camera": Session._on_camera,
    "fps": Session._on_fps,
    "load_session": Session._on_load_session,
}
"""Messages that change the session (``export`` and ``hello`` are handled by the server)."""
