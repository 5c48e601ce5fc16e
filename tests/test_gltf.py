"""Import of a rigged glTF hand with WebXR joint names (issue 3)."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jaxhand.gltf import load_gltf_hand, read_gltf_skin, webxr_joint_to_frame
from jaxhand.skeleton import JOINT_NAMES, default_data_path

RIGHT = default_data_path("right.glb")
LEFT = default_data_path("left.glb")


def _file_skinning_at_rest(path):
    """The file's own glTF skinning, sum_k w_k (jointWorld_k @ IBM_k) v, computed here from the
    raw node TRS (scale included) with an independent accessor reader."""
    import pygltflib
    from scipy.spatial.transform import Rotation

    g = pygltflib.GLTF2().load(str(path))
    blob = g.binary_blob()

    def acc(i, dt, n):
        a = g.accessors[i]
        off = (g.bufferViews[a.bufferView].byteOffset or 0) + (a.byteOffset or 0)
        return np.frombuffer(blob, dtype=dt, count=a.count * n, offset=off).reshape(a.count, n)

    parent = {c: i for i, n in enumerate(g.nodes) for c in (n.children or [])}

    def local(n):
        m = np.eye(4)
        if n.rotation is not None:
            m[:3, :3] = Rotation.from_quat(n.rotation).as_matrix()
        m[:3, :3] *= np.asarray(n.scale or [1, 1, 1])
        m[:3, 3] = n.translation or [0, 0, 0]
        return m

    def world(i):
        m = local(g.nodes[i])
        while i in parent:
            i = parent[i]
            m = local(g.nodes[i]) @ m
        return m

    node = next(n for n in g.nodes if n.skin is not None)
    skin = g.skins[node.skin]
    prim = g.meshes[node.mesh].primitives[0]
    ibm = acc(skin.inverseBindMatrices, np.float32, 16).reshape(-1, 4, 4).transpose(0, 2, 1).astype(float)
    bind = np.stack([world(j) for j in skin.joints]) @ ibm
    v = acc(prim.attributes.POSITION, np.float32, 3).astype(float)
    joints = acc(prim.attributes.JOINTS_0, np.uint8, 4)
    weights = acc(prim.attributes.WEIGHTS_0, np.float32, 4).astype(float)
    vh = np.concatenate([v, np.ones((len(v), 1))], 1)
    out = np.einsum("vk,vkab,vb->va", weights, bind[joints], vh)[:, :3]
    return out, v


@pytest.mark.parametrize("path, side", [(RIGHT, "right"), (LEFT, "left")])
def test_zero_angles_give_the_files_rest_mesh(path, side):
    hand = load_gltf_hand(path)
    assert hand.skeleton.side == side
    file_skinned, positions = _file_skinning_at_rest(path)
    vertices, normals = hand.pose(jnp.zeros(25))
    assert vertices.shape == positions.shape  # vertex order and count kept
    np.testing.assert_allclose(np.asarray(vertices), np.asarray(hand.surface.vertices), atol=1e-12)
    # the file's glTF skinning at rest (its node scales are 1 to float32 rounding)
    np.testing.assert_allclose(np.asarray(vertices), file_skinned, atol=1e-7)
    np.testing.assert_allclose(np.asarray(vertices), positions, atol=1e-6)
    assert np.all(np.isfinite(np.asarray(normals)))


def test_reader_keeps_file_data():
    s = read_gltf_skin(RIGHT)
    assert s.positions.shape == (1360, 3) and s.faces.shape == (2314, 3) and s.faces.dtype == np.int32
    assert s.joint_names[0] == "wrist" and len(s.joint_names) == 25
    w = s.frame_weights()
    assert w.shape == (1360, 20)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
    # file weights land on the frames of the same names
    i2 = JOINT_NAMES.index("I2")
    k = s.joint_names.index("index-finger-phalanx-proximal")
    np.testing.assert_allclose(w[:, i2], np.where(s.joints == k, s.joint_weights, 0).sum(1) / s.joint_weights.sum(1))


def test_tip_weights_go_to_the_last_joint():
    assert webxr_joint_to_frame("index-finger-tip") == JOINT_NAMES.index("I4")
    assert webxr_joint_to_frame("thumb-tip") == JOINT_NAMES.index("T3")
    assert webxr_joint_to_frame("wrist") == 0
    s = read_gltf_skin(RIGHT)
    joints = s.joints.copy()
    joints[0] = s.joint_names.index("pinky-finger-tip")
    w = dataclasses.replace(s, joints=joints).frame_weights()
    assert w[0, JOINT_NAMES.index("L4")] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="not a WebXR hand joint name"):
        webxr_joint_to_frame("elbow")


def test_weights_on_foreign_joints_raise():
    s = read_gltf_skin(RIGHT)
    names = ("forearm",) + s.joint_names[1:]
    with pytest.raises(ValueError, match=r"skin weights on joints that are not WebXR hand joints: \['forearm'\]"):
        dataclasses.replace(s, joint_names=names).frame_weights()


def test_posed_single_joint_vertices_move_rigidly():
    hand = load_gltf_hand(RIGHT)
    from jaxhand.skeleton import dof_index

    theta = jnp.zeros(25).at[dof_index("I3x")].set(1.2).at[dof_index("I2z")].set(0.2)
    v0 = np.asarray(hand.surface.vertices)
    v1 = np.asarray(hand.posed_vertices(theta))
    w = np.asarray(hand.surface.weights)
    fk0, fk1 = hand.kinematics(jnp.zeros(25)), hand.kinematics(theta)
    for name in ("I4", "W", "M4", "T3"):
        j = JOINT_NAMES.index(name)
        rigid = w[:, j] > 1 - 1e-9
        assert rigid.sum() > 3
        d0 = np.linalg.norm(v0[rigid] - np.asarray(fk0.positions[j]), axis=1)
        d1 = np.linalg.norm(v1[rigid] - np.asarray(fk1.positions[j]), axis=1)
        np.testing.assert_allclose(d1, d0, atol=1e-12)
    # vertices of other fingers stay where they were
    other = w[:, [JOINT_NAMES.index(n) for n in ("I2", "I3", "I4")]].sum(1) == 0
    assert other.sum() > 500
    np.testing.assert_allclose(v1[other], v0[other], atol=1e-12)
    assert np.abs(v1[~other] - v0[~other]).max() > 0.01


def test_gltf_without_the_joints(tmp_path):
    import pygltflib

    g = pygltflib.GLTF2().load(str(RIGHT))
    for n in g.nodes:
        if n.name in ("index-finger-tip", "thumb-metacarpal"):
            n.name = n.name.upper().replace("-", "_")
    bad = tmp_path / "bad.glb"
    g.save(str(bad))
    with pytest.raises(ValueError, match=r"missing WebXR hand joints \['thumb-metacarpal', 'index-finger-tip'\]"):
        load_gltf_hand(bad)


def test_bad_side():
    with pytest.raises(ValueError, match="side must be 'right', 'left' or None"):
        load_gltf_hand(RIGHT, side="both")


def test_posed_matches_gltf_skinning_of_the_posed_joints():
    """Pose our hand, put each WebXR joint node where our frame went (re-expressed in WebXR
    axes), and let glTF skinning (jointWorld @ IBM per influence) place the vertices."""
    from jaxhand.skeleton import KEYPOINT_NAMES, TIP_NAMES, TIP_PARENTS, WEBXR_FROM_OURS, WEBXR_JOINT_NAMES, dof_index

    hand = load_gltf_hand(RIGHT)
    s = read_gltf_skin(RIGHT)
    theta = jnp.zeros(25).at[dof_index("T1z")].set(0.4).at[dof_index("I2x")].set(0.9).at[dof_index("L3x")].set(1.1)
    posed = np.asarray(hand.kinematics(theta).transforms)
    rest = np.asarray(hand.kinematics(jnp.zeros(25)).transforms)
    to_webxr = np.eye(4)
    to_webxr[:3, :3] = WEBXR_FROM_OURS.T
    world = {}
    for webxr in s.joint_names:
        ours = KEYPOINT_NAMES[WEBXR_JOINT_NAMES.index(webxr)]
        j = TIP_PARENTS[TIP_NAMES.index(ours)] if ours in TIP_NAMES else JOINT_NAMES.index(ours)
        # a tip node rides rigidly on its parent joint's frame
        world[webxr] = posed[j] @ np.linalg.inv(rest[j]) @ s.frames[webxr]
        if ours not in TIP_NAMES:  # our frame is the file's node frame in our axes
            np.testing.assert_allclose(rest[j] @ to_webxr, s.frames[webxr], atol=1e-6)
    bind = np.stack([world[n] @ s.inverse_bind[k] for k, n in enumerate(s.joint_names)])
    vh = np.concatenate([s.positions, np.ones((len(s.positions), 1))], 1)
    w = s.joint_weights / s.joint_weights.sum(1, keepdims=True)
    gltf_posed = np.einsum("vk,vkab,vb->va", w, bind[s.joints], vh)[:, :3]
    np.testing.assert_allclose(np.asarray(hand.posed_vertices(theta)), gltf_posed, atol=1e-6)


def test_reads_gltf_json_with_embedded_buffers(tmp_path):
    import pygltflib

    g = pygltflib.GLTF2().load(str(RIGHT))
    g.convert_buffers(pygltflib.BufferFormat.DATAURI)
    g.save(str(tmp_path / "right.gltf"))
    a, b = read_gltf_skin(tmp_path / "right.gltf"), read_gltf_skin(RIGHT)
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.frame_weights(), b.frame_weights())
