"""Keyframes: immutable pinned angles at a time, their completed postures, and the animation
between them.

Between two keys, the angles pinned in either are interpolated linearly between the two keys'
completed postures, and the rest is solved per frame (the paper's animation from key angles).
Each key's completed posture is computed once and cached on the key (it does not depend on the
key's time), in batches of `KEY_CHUNK`, so one compiled shape serves any number of keys.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, cast

import numpy as np

from jaxhand.skeleton import DOF_NAMES, N_DOF

__all__ = ["KEY_CHUNK", "Key", "complete_keys", "interpolate_keys"]

KEY_CHUNK = 8
"""Keyframes are completed in batches of this size: one compiled shape serves every count."""


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


class Key:
    """A keyframe: the pinned angles [rad] at `time` [s]. Immutable (snapshots share keys).

    `theta` caches the completed posture of the key's pins (it does not depend on the time),
    filled by `Session.key_thetas`.
    """

    __slots__ = ("time", "mask", "values", "theta", "_json")

    def __init__(self, time: float, mask: np.ndarray, values: np.ndarray, theta: np.ndarray | None = None):
        self.time = float(time)
        self.mask = _frozen(np.array(mask, bool))  # (25,)
        self.values = _frozen(np.where(self.mask, np.asarray(values, np.float64), 0.0))  # (25,), 0 where free
        self.theta = theta
        self._json: dict[str, Any] | None = None

    def at(self, time: float) -> Key:
        """The same pins at another time (the completed posture is kept)."""
        return Key(time, self.mask, self.values, self.theta)

    def to_json(self) -> dict[str, Any]:
        """``{"time": t, "angles": {name: rad}}`` (made once: every frame's header lists the keys)."""
        if self._json is None:
            self._json = {"time": self.time, "angles": {DOF_NAMES[i]: float(self.values[i]) for i in np.flatnonzero(self.mask)}}
        return self._json


def complete_keys(keys: list[Key], complete: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
    """(K, 25) completed postures of `keys`: each key's is computed once (cached on the key), in
    batches of `KEY_CHUNK` (one compiled shape for any number of keys)."""
    missing = [k for k in keys if k.theta is None]
    for start in range(0, len(missing), KEY_CHUNK):
        chunk = missing[start : start + KEY_CHUNK]
        thetas = complete(np.stack([k.mask for k in chunk]), np.stack([k.values for k in chunk]))
        for k, th in zip(chunk, np.asarray(thetas, np.float64)):
            k.theta = _frozen(th.copy())
    if not keys:
        return np.zeros((0, N_DOF))
    return np.stack(cast(list[np.ndarray], [k.theta for k in keys]))  # every theta is completed above


def interpolate_keys(keys: list[Key], thetas: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinned masks (N, 25) and values (N, 25) of the animation of sorted `keys` at `times` [s].

    Between two keys, the DOF pinned in either are pinned at the linear interpolation of the two
    keys' completed postures `thetas` (K, 25); at or before the first key and at or after the
    last, that key's pins and posture.
    """
    times = np.atleast_1d(np.asarray(times, np.float64))
    kt = np.array([k.time for k in keys])
    masks = np.stack([k.mask for k in keys])
    if len(keys) == 1:
        return np.repeat(masks, len(times), 0), np.repeat(thetas, len(times), 0)
    i = np.clip(np.searchsorted(kt, times, side="right") - 1, 0, len(keys) - 2)
    span = kt[i + 1] - kt[i]
    s = np.clip((times - kt[i]) / np.where(span > 0, span, 1.0), 0.0, 1.0)
    inside = ((times > kt[0]) & (times < kt[-1]))[:, None]
    before = (times <= kt[0])[:, None]
    out_m = np.where(inside, masks[i] | masks[i + 1], np.where(before, masks[0], masks[-1]))
    out_v = np.where(
        inside, (1.0 - s)[:, None] * thetas[i] + s[:, None] * thetas[i + 1], np.where(before, thetas[0], thetas[-1])
    )
    return out_m, out_v
