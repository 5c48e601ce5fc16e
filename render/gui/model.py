"""The editor's model side: the hand, its solvers compiled once, and the posed mesh per request.

`EditorModel` wraps a hand (anything with ``pose(theta) -> (vertices, normals)``, ``faces``,
``kinematics(theta)``, ``dynamics`` and ``limits``, i.e. a `jaxhand.hand.Hand`) and compiles one
function once, with the mask as data:

- ``pinned(mask, values, tau)``: ``complete_posture`` (the free angles follow the pinned ones),
  then the posed mesh;
- driven (``natural_posture`` under direct inputs, then the posed mesh) is the same program with
  nothing pinned: with an empty mask ``complete_posture`` is ``natural_posture`` (tested), so the
  page's first frame waits for one program only.

It also returns the uncertainty cue the page draws on the sliders: per free DOF, the standard
deviation of its angle given the pinned ones under the model's Gaussian prior
(`conditional_std`).

Both run within the joint limits (the free angles are box-constrained; pinned angles are clamped
by the session before they get here). Batched variants serve keyframes and animations; the first
of them is compiled on a background thread after the live program, so it never delays the first
frame.

The compiled functions hold no state and take no lock: the live solver thread and the export
thread call them side by side (a first call that compiles a new batch size on the export thread
never holds up a live solve).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxhand.compilation_cache import cacheable_jit
from jaxhand.dynamics import default_dynamics
from jaxhand.equilibrium import complete_posture
from jaxhand.limits import default_limits
from jaxhand.skeleton import DOF_NAMES, KEYPOINT_NAMES, N_DOF

N_KEYPOINTS = len(KEYPOINT_NAMES)


def keypoint_bones() -> np.ndarray:
    """(24, 2) index pairs into the 25 keypoints (WebXR order): the skeleton drawn on the page."""
    bones = []
    for i, name in enumerate(KEYPOINT_NAMES):
        if name == "W":
            continue
        if name.endswith("1"):
            bones.append((0, i))
        else:
            bones.append((i - 1, i))
    return np.asarray(bones, np.int32)


def load_default_hand():
    """The editor's default hand: `jaxhand.hand.default_hand()` (its surface cached on disk)."""
    from jaxhand.hand import default_hand

    return default_hand()


def _bucket(n: int) -> int:
    return max(8, 1 << max(0, int(n) - 1).bit_length())


def conditional_std(dyn, mask, temperature):
    """Standard deviation of each free angle given the pinned ones, under the Gaussian prior
    ``p(θ) ∝ exp(−E(θ)/T)`` of the posture energy (precision ``H/T``, ``H = dyn.hessian()``).

    Given the pinned angles, the free ones are Gaussian with mean the completed posture and
    covariance ``T (H_ff)⁻¹`` (the free block of H, inverted), whatever the pinned values. The
    shape stays static: the pinned rows and columns of H are replaced by the identity (the masked
    trick of `jaxhand.equilibrium`'s solves), so the inverse of the masked matrix holds
    ``(H_ff)⁻¹`` in its free block. The joint limits are ignored: this is a cue of how firmly the
    pins determine each free angle, not the box-constrained posterior. (A core ``jaxhand.prior``
    is to hold this; the editor can switch over then.)

    **Arguments:**

    - `dyn`: a `jaxhand.dynamics.Dynamics`.
    - `mask`: (25,) bool, True where pinned.
    - `temperature`: T > 0 [J], the prior's scale (see `default_temperature`).

    **Returns:** (25,) standard deviations [rad], 0 where pinned.
    """
    h = dyn.hessian()
    pinned = jnp.asarray(mask, bool)
    free = (~pinned).astype(h.dtype)
    h_masked = h * free[:, None] * free[None, :] + jnp.diag(pinned.astype(h.dtype))
    var = temperature * jnp.diagonal(jnp.linalg.inv(h_masked))
    return jnp.sqrt(jnp.maximum(var, 0.0)) * free


def default_temperature(dyn, limits) -> float:
    """The editor's display temperature [J]: with nothing pinned, the median DOF's ±2σ spans its
    range of motion (``4σ = upper − lower``)."""
    var = np.diagonal(np.linalg.inv(np.asarray(dyn.hessian(), np.float64)))
    span = np.asarray(limits.upper, np.float64) - np.asarray(limits.lower, np.float64)
    return float(np.median((span / 4.0) ** 2 / var))


# The compiled programs: module-level functions of the model (hand, dynamics, limits) and the
# request, so that `jaxhand.program_store` keeps their traces and a second start skips tracing.


@cacheable_jit
def _pinned_frame(hand, dyn, limits, temperature, mask, values, tau):
    """`complete_posture` with `mask` pinned, the posed mesh, keypoints and `conditional_std`."""
    theta = complete_posture(dyn, mask, values, tau, limits=limits)
    v, n = hand.pose(theta)
    kp = hand.kinematics(theta).keypoints
    return theta, v.astype(jnp.float32), n.astype(jnp.float32), kp.astype(jnp.float32), conditional_std(dyn, mask, temperature)


@cacheable_jit
def _completed(dyn, limits, mask, values, tau):
    """The angles of `complete_posture` (batched masks and values)."""
    return complete_posture(dyn, mask, values, tau, limits=limits)


@cacheable_jit
def _posed_vertices(hand, theta):
    """(N, V, 3) float32 posed vertices."""
    return hand.pose(theta)[0].astype(jnp.float32)


@dataclass
class Posed:
    """One solved frame: angles [rad] and the posed mesh (float32, world frame [m])."""

    theta: np.ndarray  # (25,) float64
    vertices: np.ndarray  # (V, 3) float32
    normals: np.ndarray  # (V, 3) float32
    keypoints: np.ndarray  # (25, 3) float32
    solve_s: float  # wall time of the solve + pose [s]
    std: np.ndarray | None = None  # (25,) float64 [rad]: `conditional_std` of each free DOF, 0 if pinned


class EditorModel:
    """A hand with its solver compiled once (pinned and driven postures share one program).

    **Arguments:**

    - `hand`: a `jaxhand.hand.Hand` (default: `load_default_hand()`). Its `dynamics` and
      `limits` are used (default dynamics/limits when the hand has none).
    """

    def __init__(self, hand=None):
        self.hand = hand if hand is not None else load_default_hand()
        dyn = getattr(self.hand, "dynamics", None) or default_dynamics()
        limits = getattr(self.hand, "limits", None) or default_limits()
        self.dynamics, self.limits = dyn, limits
        self.lower = np.asarray(limits.lower, np.float64)
        self.upper = np.asarray(limits.upper, np.float64)
        self.faces = np.asarray(self.hand.faces, np.int32)
        self.dtype = jnp.result_type(float)
        self.temperature = default_temperature(dyn, limits)
        # the model's arrays on the device once (each call passes them to the compiled programs)
        self._hand, self._dyn, self._limits = jax.device_put((self.hand, dyn, limits))
        self._temperature = jnp.asarray(self.temperature, self.dtype)
        self.compile_s = self._warm_up()

    def _warm_up(self) -> float:
        start = time.perf_counter()
        z = np.zeros(N_DOF)
        self.solve_pinned(np.zeros(N_DOF, bool), z, z)
        compile_s = time.perf_counter() - start
        # the keyframe program is needed only once the user adds keyframes: compile it beside the
        # live session (a call before it is ready simply compiles it on the caller's thread too).
        # Not a daemon: a process that ends meanwhile waits for it, as XLA aborts the process if
        # the interpreter shuts down under a compiling thread.
        self._batch_warm_up = threading.Thread(
            target=self.complete_theta, args=(np.zeros((1, N_DOF), bool), np.zeros((1, N_DOF))),
            name="jaxhand-editor-warm-up",
        )
        self._batch_warm_up.start()
        return compile_s

    @property
    def num_vertices(self) -> int:
        return int(self.faces.max()) + 1 if self.faces.size else 0

    def _finish(self, out, start) -> Posed:
        theta, v, n, kp, std = jax.block_until_ready(out)
        return Posed(
            np.asarray(theta, np.float64), np.asarray(v), np.asarray(n), np.asarray(kp), time.perf_counter() - start,
            np.asarray(std, np.float64),
        )

    def solve_pinned(self, mask, values, tau=None) -> Posed:
        """`complete_posture` with `mask` (25,) bool pinned at `values` (25,) [rad]."""
        start = time.perf_counter()
        tau = np.zeros(N_DOF) if tau is None else tau
        out = self._pinned(jnp.asarray(mask, bool), jnp.asarray(values, self.dtype), jnp.asarray(tau, self.dtype))
        return self._finish(out, start)

    def _pinned(self, mask, values, tau):
        return _pinned_frame(self._hand, self._dyn, self._limits, self._temperature, mask, values, tau)

    def solve_driven(self, tau) -> Posed:
        """`natural_posture` under direct inputs `tau` (25,) [N·m]."""
        start = time.perf_counter()
        nothing = jnp.zeros(N_DOF, bool)
        out = self._pinned(nothing, jnp.zeros(N_DOF, self.dtype), jnp.asarray(tau, self.dtype))
        return self._finish(out, start)

    def complete_theta(self, mask, values) -> np.ndarray:
        """Only the angles of `complete_posture`, for (N, 25) masks and values.

        Batches are padded to a power of two (at least 8), so a handful of compilations serve
        every number of keyframes or animation frames.
        """
        mask, values = np.atleast_2d(mask), np.atleast_2d(values)
        n = len(mask)
        m = _bucket(n)
        mask = np.concatenate([mask, np.zeros((m - n, N_DOF), bool)])
        values = np.concatenate([values, np.zeros((m - n, N_DOF))])
        out = _completed(self._dyn, self._limits, jnp.asarray(mask, bool), jnp.asarray(values, self.dtype), jnp.zeros(N_DOF, self.dtype))
        return np.asarray(out, np.float64)[:n]

    def pose_vertices(self, theta) -> np.ndarray:
        """(N, V, 3) float32 posed vertices of (N, 25) angles (padded like `complete_theta`)."""
        theta = np.atleast_2d(theta)
        n = len(theta)
        theta = np.concatenate([theta, np.zeros((_bucket(n) - n, N_DOF))])
        return np.asarray(_posed_vertices(self._hand, jnp.asarray(theta, self.dtype)))[:n]

    def limits_dict(self) -> dict[str, tuple[float, float]]:
        return {n: (float(lo), float(hi)) for n, lo, hi in zip(DOF_NAMES, self.lower, self.upper)}


__all__ = ["EditorModel", "Posed", "conditional_std", "default_temperature", "load_default_hand", "keypoint_bones"]
