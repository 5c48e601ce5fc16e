"""Checks of the fields of the editor's protocol messages: type, range and size, with short,
clear messages.

Every number must be finite and in its range (booleans, strings, NaN, inf and integers too
large for a float are refused, never converted); lists of DOF names are refused beyond the 25
DOF before any is read; error messages show at most `SHOW_CHARS` characters of what was sent.
A message the editor cannot act on raises `ProtocolError`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from jaxhand.skeleton import DOF_NAMES, N_DOF

__all__ = [
    "CAMERA_LIMIT",
    "ProtocolError",
    "check_camera",
    "check_dof",
    "check_dof_list",
    "check_gesture",
    "finite_number",
    "index_field",
    "number_field",
    "short",
]

MAX_GESTURE_CHARS = 64
SHOW_CHARS = 60
CAMERA_LIMIT = 1e6
"""Bound on each camera coordinate [m]: far beyond any view of a hand, and no overflow."""


class ProtocolError(ValueError):
    """A message the editor cannot act on; its text is shown on the page and logged."""


def short(x: Any, limit: int = SHOW_CHARS) -> str:
    """``repr(x)`` cut to `limit` characters (error messages never echo a whole hostile field)."""
    if isinstance(x, int) and not isinstance(x, bool) and x.bit_length() > 64:
        return f"an integer of {x.bit_length()} bits"
    if isinstance(x, (list, dict, str)) and len(x) > limit:
        kind = type(x).__name__
        return f"a {kind} of {len(x)} {'characters' if kind == 'str' else 'items'}"
    r = repr(x)
    return r if len(r) <= limit else r[: limit - 3] + "..."


def finite_number(x: Any, name: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    """`x` as a float in ``[lo, hi]``, or `ProtocolError` (booleans, strings, NaN, inf and
    integers too large for a float are refused)."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise ProtocolError(f"{name!r} must be a finite number, got {short(x)}")
    try:
        v = float(x)
    except OverflowError:
        raise ProtocolError(f"{name!r} must be a finite number, got {short(x)}") from None
    if not math.isfinite(v):
        raise ProtocolError(f"{name!r} must be a finite number, got {short(x)}")
    if not lo <= v <= hi:
        raise ProtocolError(f"{name!r} must be in [{lo:g}, {hi:g}], got {short(x)}")
    return v


def number_field(msg: dict, name: str, *, default: Any = ..., lo: float = -math.inf, hi: float = math.inf) -> float:
    """The number `msg[name]` (see `finite_number`), or `default` when absent (required if none)."""
    if name not in msg:
        if default is ...:
            raise ProtocolError(f"message {short(msg.get('type'))} needs a number {name!r}")
        return default
    return finite_number(msg[name], name, lo, hi)


def index_field(msg: dict, name: str, n: int) -> int:
    """The integer `msg[name]`, an index into `n` keyframes."""
    x = msg.get(name)
    if isinstance(x, bool) or not isinstance(x, int):
        raise ProtocolError(f"message {short(msg.get('type'))} needs an integer {name!r}, got {short(x)}")
    if not 0 <= x < n:
        raise ProtocolError(f"{name} {short(x)} is out of range: there are {n} keyframes")
    return x


def check_dof(name: Any) -> int:
    if not isinstance(name, str) or name not in DOF_NAMES:
        raise ProtocolError(f"unknown DOF name {short(name)}; expected one of {', '.join(DOF_NAMES)}")
    return DOF_NAMES.index(name)


def check_dof_list(names: Any, what: str) -> list[int]:
    """Indices of a list of at most 25 DOF names (longer lists are refused before any is read)."""
    if not isinstance(names, list):
        raise ProtocolError(f"{what} must be a list of DOF names, got {short(names)}")
    if len(names) > N_DOF:
        raise ProtocolError(f"{what} names {len(names)} DOF; there are only {N_DOF}")
    return [check_dof(n) for n in names]


def check_camera(cam: Any) -> dict[str, Any]:
    """A camera dict ``{position, target, up: [3 numbers], fov: vertical degrees}``, validated."""
    if not isinstance(cam, dict):
        raise ProtocolError(f"camera must be an object with position, target, up and fov, got {type(cam).__name__}")
    out: dict[str, Any] = {}
    for k in ("position", "target", "up"):
        v = cam.get(k)
        if not (isinstance(v, list) and len(v) == 3):
            raise ProtocolError(f"camera.{k} must be a list of 3 finite numbers, got {short(v)}")
        try:  # |x| <= 1e6 m: far beyond any view of a hand, and no overflow in the norms below
            out[k] = [finite_number(x, f"camera.{k}", -CAMERA_LIMIT, CAMERA_LIMIT) for x in v]
        except ProtocolError:
            raise ProtocolError(f"camera.{k} must be a list of 3 finite numbers in [-1e6, 1e6], got {short(v)}") from None
    out["fov"] = number_field(cam, "fov", default=40.0, lo=1.0, hi=170.0)
    if np.linalg.norm(np.subtract(out["position"], out["target"])) < 1e-9:
        raise ProtocolError("camera.position and camera.target must differ")
    if np.linalg.norm(out["up"]) < 1e-9:
        raise ProtocolError("camera.up must be a non-zero vector")
    view = np.subtract(out["target"], out["position"])
    view = view / np.linalg.norm(view)
    if np.linalg.norm(np.cross(view, np.divide(out["up"], np.linalg.norm(out["up"])))) < 1e-9:  # the page's orbit stops at 1e-6
        raise ProtocolError("camera.up must not be parallel to the view (camera.target - camera.position)")
    return out



def check_gesture(gesture: Any) -> Any:
    """A drag's id: None, a short string or an integer (anything else is refused)."""
    if gesture is None:
        return None
    if isinstance(gesture, str) and len(gesture) <= MAX_GESTURE_CHARS:
        return gesture
    if isinstance(gesture, int) and not isinstance(gesture, bool) and abs(gesture) <= 2**53:
        return gesture
    raise ProtocolError(
        f"gesture must be a string or an integer (at most {MAX_GESTURE_CHARS} characters, |n| <= 2**53), got {short(gesture)}"
    )
