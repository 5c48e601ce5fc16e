"""Independent NumPy references for the tests: forward kinematics written the plain way, joint
by joint with 4x4 homogeneous matrices (no vmap, no level batching, no shared code)."""

import numpy as np

from jaxhand.skeleton import DOF_AXIS, DOF_JOINT, PARENTS, TIP_PARENTS


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def forward_kinematics_np(offsets, rest_rotations, tip_offsets, theta, abduction_sign=1.0):
    offsets, rest, tips_local = (np.asarray(a, float) for a in (offsets, rest_rotations, tip_offsets))
    theta = np.asarray(theta, float)
    n = len(PARENTS)
    flex, abd = np.zeros(n), np.zeros(n)
    for i, (j, axis) in enumerate(zip(DOF_JOINT, DOF_AXIS)):
        if axis == "x":
            flex[j] = theta[i]
        else:
            abd[j] = abduction_sign * theta[i]
    world = np.zeros((n, 4, 4))
    for j in range(n):
        local = np.eye(4)
        local[:3, :3] = rest[j] @ rot_z(abd[j]) @ rot_x(flex[j])
        local[:3, 3] = offsets[j]
        world[j] = local if PARENTS[j] < 0 else world[PARENTS[j]] @ local
    tips = np.stack([world[p, :3, :3] @ t + world[p, :3, 3] for p, t in zip(TIP_PARENTS, tips_local)])
    return world, tips


def fd_gradient(f, x, eps=1e-6):
    """Central finite differences of a scalar function of a float64 array."""
    x = np.asarray(x, float)
    g = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        d = np.zeros_like(x)
        d[i] = eps
        g[i] = (f(x + d) - f(x - d)) / (2 * eps)
    return g
