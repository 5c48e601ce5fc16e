"""Fingertips at the ends of the fingers: `jaxhand.fingertips.skin_reach`,
`jaxhand.skeleton.fingertips_on_skin` and the default skeleton's tips, against the vendored
mesh and against a real tracker's hand (tests/data/handy_poses.json)."""

import json
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhand as jh
from jaxhand.fingertips import skin_reach
from jaxhand.gltf import gltf_rest_vertices, read_gltf_skin
from jaxhand.hand import load_gltf_hand
from jaxhand.skeleton import FINGERS, TIP_PARENTS, WEBXR_JOINT_NAMES, default_data_path, skeleton_from_webxr_frames, webxr_joint_frames

DATA = Path(__file__).parent / "data"


def _cube(half=0.5):
    import itertools

    v = np.array(list(itertools.product([-half, half], repeat=3)), float)
    faces = []
    for axis in range(3):
        for side in (-half, half):
            q = [i for i, p in enumerate(v) if p[axis] == side]  # 4 corners of one face
            a, b, c, d = sorted(q, key=lambda i: np.arctan2(*np.delete(v[i], axis)[::-1]))
            faces += [(a, b, c), (a, c, d)]
    return v, np.array(faces)


def test_skin_reach_is_the_last_crossing_of_each_line():
    v, f = _cube()
    origins = np.array([[0.0, 0.0, 0.0], [-0.9, 0.1, 0.2], [2.0, 0.0, 0.0], [0.1, 0.2, 0.3]])
    directions = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -2.0]])
    # from the centre: the face at x = 0.5; from outside, through the cube: its far face; past
    # it, pointing away: none; a direction of length 2: t in its units
    np.testing.assert_allclose(skin_reach(origins, directions, v, f), [0.5, 1.4, np.nan, 0.4], atol=1e-12)


def test_skin_reach_refuses_bad_meshes():
    v, f = _cube()
    o = np.zeros((1, 3))
    with pytest.raises(ValueError, match="origins and directions"):
        skin_reach(o, np.zeros((2, 3)), v, f)
    with pytest.raises(ValueError, match="vertices must have shape"):
        skin_reach(o, o, v[:, :2], f)
    with pytest.raises(ValueError, match="vertices contain NaN"):
        skin_reach(o, o, np.where(v == v[0], np.nan, v), f)
    with pytest.raises(ValueError, match="faces must be a non-empty"):
        skin_reach(o, o, v, f.astype(float))
    with pytest.raises(ValueError, match="faces index vertices 0..7"):
        skin_reach(o, o, v, f + 1)


def _file_mesh(name="right.glb"):
    skin = read_gltf_skin(default_data_path(name))
    return gltf_rest_vertices(skin), np.asarray(skin.faces)


def test_default_tips_lie_on_the_skin_at_the_ends_of_the_fingers():
    import trimesh

    file_skel = skeleton_from_webxr_frames(webxr_joint_frames(default_data_path("right.glb")))
    skel = jh.default_skeleton()
    ours = np.asarray(jh.forward_kinematics(skel, jnp.zeros(25)).tips)
    theirs = np.asarray(jh.forward_kinematics(file_skel, jnp.zeros(25)).tips)
    joints = np.asarray(jh.forward_kinematics(skel, jnp.zeros(25)).positions)[np.asarray(TIP_PARENTS)]
    # the same bones' directions, only longer: the file's tip nodes sit 8-12 mm inside
    along = (ours - joints) / np.linalg.norm(ours - joints, axis=1, keepdims=True)
    np.testing.assert_allclose(along, (theirs - joints) / np.linalg.norm(theirs - joints, axis=1, keepdims=True), atol=1e-9)
    gained = np.linalg.norm(ours - joints, axis=1) - np.linalg.norm(theirs - joints, axis=1)
    assert np.all((gained > 0.008) & (gained < 0.012)), gained
    # on the skin of the file's mesh, and no vertex of that fingertip lies farther along the bone
    v, f = _file_mesh()
    _, distance, _ = trimesh.proximity.closest_point(trimesh.Trimesh(v, f, process=False), ours)
    assert distance.max() < 1e-6
    for k in range(5):
        near = np.linalg.norm(np.cross(v - joints[k], along[k]), axis=1) < 0.003
        assert ((v[near] - ours[k]) @ along[k]).max() < 0.0015, FINGERS[k]
    # the other joints are the file's
    np.testing.assert_allclose(np.asarray(skel.offsets), np.asarray(file_skel.offsets), atol=1e-12)
    np.testing.assert_allclose(np.asarray(skel.rest_rotations), np.asarray(file_skel.rest_rotations), atol=1e-12)


def test_tips_are_as_long_as_a_real_trackers():
    """An Oculus Quest's tracked hand (another person's, 110 poses): its median last joint to
    tip length per finger, against the default skeleton's. The file's own tip nodes are about
    half as far out (ratio 0.47-0.54)."""
    data = json.loads((DATA / "handy_poses.json").read_text(encoding="utf-8"))
    points = np.stack([np.asarray(p["joints_mm"], float) for p in data["poses"]]) / 1000.0
    tips = [k for k, n in enumerate(WEBXR_JOINT_NAMES) if n.endswith("tip")]
    quest = np.median(np.linalg.norm(points[:, tips] - points[:, np.asarray(tips) - 1], axis=-1), axis=0)
    ours = np.linalg.norm(np.asarray(jh.default_skeleton().tip_offsets), axis=1)
    ratio = ours / quest
    assert np.all((ratio > 0.88) & (ratio < 1.05)), dict(zip(FINGERS, ratio.round(3)))


def test_load_gltf_hand_puts_tips_on_its_own_skin_or_keeps_the_files():
    path = default_data_path("right.glb")
    np.testing.assert_allclose(np.asarray(load_gltf_hand(path).skeleton.tip_offsets), np.asarray(jh.default_skeleton().tip_offsets), atol=1e-12)
    kept = load_gltf_hand(path, tips="file").skeleton
    file_skel = skeleton_from_webxr_frames(webxr_joint_frames(path))
    np.testing.assert_allclose(np.asarray(kept.tip_offsets), np.asarray(file_skel.tip_offsets), atol=1e-7)
    with pytest.raises(ValueError, match="tips must be 'skin' or 'file'"):
        load_gltf_hand(path, tips="nail")


def test_fingertips_on_skin_names_a_finger_the_mesh_does_not_hold():
    v, f = _file_mesh()
    skel = skeleton_from_webxr_frames(webxr_joint_frames(default_data_path("right.glb")))
    # keep only the faces away from the little finger's tip: its bone line now leaves no skin
    little_tip = np.asarray(jh.forward_kinematics(skel, jnp.zeros(25)).tips)[4]
    keep = np.linalg.norm(v[f].mean(axis=1) - little_tip, axis=1) > 0.03
    with pytest.raises(ValueError, match=r"little \(L_tip\) never crosses the surface"):
        jh.fingertips_on_skin(skel, v, f[keep])
    flat = eqx.tree_at(lambda s: s.tip_offsets, skel, skel.tip_offsets.at[0].set(0.0))
    with pytest.raises(ValueError, match=r"thumb \(T_tip\) lies on its joint"):
        jh.fingertips_on_skin(flat, v, f)


def test_default_tips_follow_the_dtype_of_each_call():
    """The tips are computed once per process; a float32 first call must not pin them to float32
    when float64 is turned on later (the other leaves follow JAX's default dtype)."""
    import os
    import subprocess
    import sys

    code = (
        "import jax, jaxhand as jh\n"
        "a = jh.default_skeleton()\n"
        "jax.config.update('jax_enable_x64', True)\n"
        "b = jh.default_skeleton()\n"
        "print(a.tip_offsets.dtype, b.tip_offsets.dtype, b.offsets.dtype)\n"
    )
    env = {**os.environ, "JAX_ENABLE_X64": "0"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120, env=env)
    assert out.stdout.split() == ["float32", "float64", "float64"], out.stdout + out.stderr
