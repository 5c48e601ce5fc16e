"""Frames of projected landmarks for the batched keypoint-fit tests: natural postures under
sparse flexion inputs, seen by one camera in front of the default hand."""

import jax.numpy as jnp
import numpy as np

import jaxhand as jh
from jaxhand.fitting.keypoint_conventions import keypoint_convention


def front_camera(hand, size: int = 256):
    """One of the default views of the rest hand, `size` px square."""
    return jh.default_views(hand.posed_vertices(jnp.zeros(25)), n=1, width=size, height=size)[0]


def natural_frames(hand, cam, n: int, seed: int, noise_px: float = 0.0):
    """`n` natural postures (n, 25) and their 21 projected "joints21" landmarks (n, 21, 2) [px],
    with Gaussian noise of `noise_px` pixels."""
    rng = np.random.default_rng(seed)
    tau = rng.uniform(0.0, 0.8, (n, 25)) * (rng.uniform(size=(n, 25)) < 0.3)
    theta = np.asarray(hand.natural(jnp.asarray(tau)))
    conv = keypoint_convention("joints21")
    px = np.asarray(jh.project(cam, conv.landmarks(hand.kinematics(jnp.asarray(theta)), hand.skeleton))[0])
    return theta, (px + rng.normal(0.0, noise_px, px.shape) if noise_px else px)
