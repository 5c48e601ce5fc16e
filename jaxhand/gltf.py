"""Reading rigged glTF 2.0 hands (``.glb`` or ``.gltf``) whose joints carry the WebXR Hand Input
names, trusting nothing in the file.

`read_gltf` parses the container (GLB chunks or JSON) and its buffers; `webxr_joint_frames`
composes the joint nodes' world transforms through the node hierarchy; `read_gltf_skin` reads
the skinned mesh (vertex order kept), its ``JOINTS_n``/``WEIGHTS_n`` influences and inverse bind
matrices; `gltf_rest_vertices` evaluates the file's own glTF skinning at its node pose.
`jaxhand.hand.load_gltf_hand` assembles a `Hand` from these parts.

**Hostile files.** Every problem raises `GltfError` (a `ValueError`) naming the file and what is
wrong, never a raw decoding or NumPy error, and never loops: empty, random or truncated data;
JSON that is not an object, or too deep; indices out of range; accessors or buffer views that
run past their buffer; a node hierarchy that is not a forest (a cycle, a node with two parents,
a node that is its own child); NaN or infinite positions, normals, weights, inverse bind
matrices or node transforms; degenerate or mirroring node transforms. Buffer URIs of a
``.gltf`` may only be ``data:`` URIs or relative file names that resolve (symbolic links
followed) inside the file's own folder: absolute paths, ``..`` escapes, links out of the folder
and other schemes (``file:``, ``http:``, ...) are refused. Files and buffers must be regular
files (not pipes or devices) of at most `MAX_BYTES`.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import json
import os
import stat
import struct
import urllib.parse
from pathlib import Path, PurePosixPath
from typing import Any, TypeGuard, cast

import numpy as np

__all__ = [
    "GltfError",
    "GltfDocument",
    "GltfSkin",
    "MAX_BYTES",
    "WEBXR_JOINT_NAMES",
    "read_gltf",
    "read_accessor",
    "node_parents",
    "node_world_transforms",
    "webxr_joint_frames",
    "read_gltf_skin",
    "gltf_rest_vertices",
]

MAX_BYTES = 256 * 2**20
"""Largest file or buffer read [bytes] (a rigged hand is about 100 kB)."""

_MAX_ZERO_ACCESSOR = 2**24  # elements of an accessor without a buffer view (all zeros)

WEBXR_JOINT_NAMES: tuple[str, ...] = ("wrist",) + tuple(
    f"{prefix}-{part}"
    for prefix, parts in [
        ("thumb", ("metacarpal", "phalanx-proximal", "phalanx-distal", "tip")),
        *[
            (f"{name}-finger", ("metacarpal", "phalanx-proximal", "phalanx-intermediate", "phalanx-distal", "tip"))
            for name in ("index", "middle", "ring", "pinky")
        ],
    ]
    for part in parts
)
"""The 25 WebXR hand joints, in the order of `jaxhand.kinematics.Kinematics.keypoints`."""

_GLB_MAGIC = 0x46546C67  # b"glTF"
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_FLOAT = (5126,)
_UNSIGNED = (5121, 5123, 5125)
_MIN_SINGULAR = 1e-6  # smallest singular value of a node's world 3x3, relative to its largest
# Required extensions that change only how the file looks (materials, textures, lights), never
# its geometry or skin: a file that requires them loads; any other required one is refused.
_APPEARANCE_EXTENSIONS = ("KHR_materials_", "KHR_texture_", "EXT_texture_", "KHR_lights_punctual")


class GltfError(ValueError):
    """A glTF or GLB file that cannot be used; the message names the file and what is wrong."""


@dataclasses.dataclass(frozen=True)
class GltfDocument:
    """A parsed glTF file: its JSON object and the bytes of each of its buffers.

    **Fields:** `path` the file; `json` the top-level JSON object; `buffers` the bytes of each
    entry of ``json["buffers"]`` (exactly ``byteLength`` bytes each).
    """

    path: Path
    json: dict
    buffers: tuple[bytes, ...]

    def error(self, what: str) -> GltfError:
        """A `GltfError` naming this file."""
        return GltfError(f"glTF file {str(self.path)!r}: {what}")

    def items(self, key: str) -> list:
        """The top-level array `key` (``"nodes"``, ``"accessors"``, ...), [] when absent."""
        value = self.json.get(key, [])
        if not isinstance(value, list):
            raise self.error(f"{key!r} must be an array, got {type(value).__name__}")
        return value

    def item(self, key: str, index: Any, where: str) -> dict:
        """Entry `index` of the top-level array `key`, checked to exist and be an object."""
        items = self.items(key)
        if not _is_int(index) or not 0 <= index < len(items):
            raise self.error(f"{where}: {key} index {index!r} is out of range (the file has {len(items)})")
        value = items[index]
        if not isinstance(value, dict):
            raise self.error(f"{key}[{index}] must be an object, got {type(value).__name__}")
        return value


# ------------------------------------------------------------------------------------------
# The container
# ------------------------------------------------------------------------------------------


def _is_int(x) -> TypeGuard[int]:
    return isinstance(x, int) and not isinstance(x, bool)


def _get_int(doc: GltfDocument, obj: dict, key: str, where: str, default=None, minimum: int = 0):
    value = obj.get(key, default)
    if value is None:
        return None
    if not _is_int(value) or value < minimum:
        raise doc.error(f"{where}.{key} must be an integer >= {minimum}, got {value!r}")
    return value


def _numbers(doc: GltfDocument, value, n: int, where: str) -> np.ndarray:
    if not isinstance(value, list) or len(value) != n or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise doc.error(f"{where} must be an array of {n} numbers, got {value!r}"[:300])
    try:
        out = np.asarray(value, dtype=np.float64)
    except OverflowError:  # an integer beyond float64
        raise doc.error(f"{where} contains NaN or infinite values") from None
    if not np.all(np.isfinite(out)):
        raise doc.error(f"{where} contains NaN or infinite values")
    return out


def _read_file(path: Path) -> bytes:
    try:
        info = path.stat()
        if not stat.S_ISREG(info.st_mode):  # a FIFO blocked open() for ever, a device read up to the limit
            raise GltfError(f"glTF file {str(path)!r}: not a regular file")
        if info.st_size > MAX_BYTES:
            raise GltfError(f"glTF file {str(path)!r}: {info.st_size} bytes is larger than the limit of {MAX_BYTES}")
        with open(path, "rb") as fh:
            data = fh.read(MAX_BYTES + 1)
    except OSError as err:
        raise GltfError(f"glTF file {str(path)!r}: cannot be read ({err.strerror or err})") from err
    if len(data) > MAX_BYTES:  # it grew after the check
        raise GltfError(f"glTF file {str(path)!r}: larger than the limit of {MAX_BYTES} bytes")
    return data


def _parse_json(path: Path, raw: bytes) -> dict:
    def error(what):
        return GltfError(f"glTF file {str(path)!r}: {what}")

    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise error(f"the JSON is not valid UTF-8 (byte {err.start})") from None
    text = text.removeprefix("\ufeff").rstrip(" \t\r\n\x00")  # GLB pads its JSON chunk with spaces
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise error(f"the JSON is malformed ({err.msg} at line {err.lineno}, column {err.colno})") from None
    except RecursionError:
        raise error("the JSON is nested too deeply") from None
    except ValueError as err:  # e.g. an integer literal longer than Python converts
        raise error(f"the JSON is malformed ({err})") from None
    if not isinstance(value, dict):
        raise error(f"the JSON must be an object, got {type(value).__name__}")
    asset = value.get("asset")
    version = asset.get("version") if isinstance(asset, dict) else None
    if not isinstance(version, str) or not version.startswith("2"):
        raise error(f"not a glTF 2.0 file (asset.version is {version!r})")
    return value


def _parse_glb(path: Path, data: bytes) -> tuple[dict, bytes | None]:
    def error(what):
        return GltfError(f"glTF file {str(path)!r}: {what}")

    if len(data) < 20:
        raise error(f"truncated GLB: {len(data)} bytes, shorter than its 12-byte header and first chunk header")
    _, version, length = struct.unpack_from("<III", data, 0)
    if version != 2:
        raise error(f"GLB container version {version}; only version 2 is supported")
    if length > len(data):
        raise error(f"truncated GLB: the header says {length} bytes, the file has {len(data)}")
    if length < 20:
        raise error(f"GLB header gives a total length of {length} bytes, too short for a JSON chunk")
    offset, chunks = 12, []
    while offset < length:
        if offset + 8 > length:
            raise error(f"truncated GLB: a chunk header at byte {offset} runs past the end ({length} bytes)")
        size, kind = struct.unpack_from("<II", data, offset)
        start = offset + 8
        if start + size > length:
            raise error(f"truncated GLB: a chunk of {size} bytes at byte {start} runs past the end ({length} bytes)")
        chunks.append((kind, data[start : start + size]))
        offset = start + size + (-size % 4)  # chunks are padded to 4 bytes
    if chunks[0][0] != _CHUNK_JSON:
        raise error("the first GLB chunk is not the JSON chunk")
    blobs = [c for k, c in chunks[1:] if k == _CHUNK_BIN]
    if len(blobs) > 1:
        raise error("more than one binary chunk")
    return _parse_json(path, chunks[0][1]), (blobs[0] if blobs else None)


def _resolve_uri(doc: GltfDocument, uri: str, where: str) -> bytes:
    """The bytes a buffer URI names: a data URI, or a relative file inside the file's folder."""
    if uri.startswith("data:"):
        header, sep, payload = uri[5:].partition(",")
        if not sep or not header.endswith(";base64"):
            raise doc.error(f"{where}: only base64 data URIs are supported")
        try:
            return base64.b64decode(payload, validate=True)
        except (binascii.Error, ValueError):
            raise doc.error(f"{where}: the base64 data URI is malformed") from None
    refuse = f"{where}: the URI {uri[:80]!r} is refused; only data: URIs and relative file names inside the file's folder are allowed"
    try:
        parts = urllib.parse.urlsplit(uri)
    except ValueError:
        raise doc.error(refuse) from None
    if parts.scheme or parts.netloc or parts.query or parts.fragment:
        raise doc.error(refuse)
    name = urllib.parse.unquote(parts.path)
    rel = PurePosixPath(name)
    if not name or "\\" in name or "\x00" in name or rel.is_absolute() or ".." in rel.parts:
        raise doc.error(refuse)
    folder = doc.path.parent.resolve()
    try:
        target = (folder / rel).resolve(strict=True)
    except (OSError, RuntimeError):
        raise doc.error(f"{where}: the buffer file {name!r} does not exist beside the glTF file") from None
    if not target.is_relative_to(folder):
        raise doc.error(f"{where}: the buffer file {name!r} links outside the glTF file's folder; refused")
    if not target.is_file():
        raise doc.error(f"{where}: the buffer file {name!r} is not a regular file")
    return _read_file(target)


def read_gltf(path: str | os.PathLike) -> GltfDocument:
    """Parse a glTF 2.0 file (GLB or JSON, told apart by the GLB magic bytes) and its buffers.

    **Arguments:** `path` a ``.glb`` or ``.gltf`` file.

    **Returns:** a `GltfDocument`.

    **Raises:** `GltfError` for an unreadable, empty, truncated or malformed file, a buffer
    shorter than its ``byteLength``, a refused buffer URI (see the module docstring), or a
    required extension other than materials, textures and lights (``extensionsRequired``:
    Draco or meshopt compression, mesh quantization, ...).
    """
    path = Path(path)
    data = _read_file(path)
    if not data:
        raise GltfError(f"glTF file {str(path)!r}: the file is empty")
    if len(data) >= 4 and struct.unpack_from("<I", data, 0)[0] == _GLB_MAGIC:
        obj, blob = _parse_glb(path, data)
    else:
        obj, blob = _parse_json(path, data), None
    doc = GltfDocument(path, obj, ())
    required = obj.get("extensionsRequired", [])
    if not isinstance(required, list) or not all(isinstance(e, str) for e in required):
        raise doc.error(f"extensionsRequired must be an array of names, got {required!r}"[:300])
    unsupported = [e for e in required if not e.startswith(_APPEARANCE_EXTENSIONS)]
    if unsupported:  # e.g. Draco or meshopt compression: the plain accessors hold no (or fallback) data
        raise doc.error(f"requires the glTF extensions {unsupported[:10]}, which this reader does not support")
    buffers = []
    for k, buf in enumerate(doc.items("buffers")):
        where = f"buffers[{k}]"
        if not isinstance(buf, dict):
            raise doc.error(f"{where} must be an object")
        length = _get_int(doc, buf, "byteLength", where, minimum=0)
        if length is None:
            raise doc.error(f"{where} has no byteLength")
        uri = buf.get("uri")
        if uri is None:
            if k != 0 or blob is None:
                raise doc.error(f"{where} has no uri and is not the GLB binary chunk")
            raw = blob
        elif isinstance(uri, str):
            raw = _resolve_uri(doc, uri, where)
        else:
            raise doc.error(f"{where}.uri must be a string")
        if len(raw) < length:
            raise doc.error(f"{where}: truncated, byteLength is {length} but only {len(raw)} bytes are there")
        buffers.append(bytes(raw[:length]))
    return GltfDocument(path, obj, tuple(buffers))


# ------------------------------------------------------------------------------------------
# Accessors
# ------------------------------------------------------------------------------------------


def read_accessor(
    doc: GltfDocument,
    index: int,
    where: str,
    *,
    types: tuple[str, ...],
    components: tuple[int, ...],
    normalized_ok: bool = False,
) -> np.ndarray:
    """The data of accessor `index`, (count, n_components), float64 for floats (and normalized
    integers), int64 for integers; bounds, layout and finiteness checked.

    **Arguments:** `where` names the use in error messages (``"POSITION of primitive 0"``);
    `types` and `components` the accessor types (``"VEC3"``) and component types (5126) the
    use allows; `normalized_ok` whether normalized integers are allowed (as floats in [0, 1]).

    **Raises:** `GltfError`.
    """
    acc = doc.item("accessors", index, where)
    label = f"accessor {index} ({where})"
    ctype, atype = acc.get("componentType"), acc.get("type")
    normalized = acc.get("normalized", False)
    if atype not in types:
        raise doc.error(f"{label}: type {atype!r}, expected one of {types}")
    if ctype not in components:
        raise doc.error(f"{label}: componentType {ctype!r}, expected one of {components}")
    if not isinstance(normalized, bool) or (normalized and not normalized_ok) or (normalized and ctype in _FLOAT):
        raise doc.error(f"{label}: normalized={normalized!r} is not allowed here")
    if acc.get("sparse") is not None:
        raise doc.error(f"{label}: sparse accessors are not supported")
    count = _get_int(doc, acc, "count", label, minimum=1)
    if count is None:
        raise doc.error(f"{label} has no count")
    dtype = np.dtype(_COMPONENT[ctype]).newbyteorder("<")
    ncomp = _NCOMP[atype]
    view_index = acc.get("bufferView")
    if view_index is None:  # all zeros
        if count * ncomp > _MAX_ZERO_ACCESSOR:
            raise doc.error(f"{label}: {count} elements without a buffer view is more than the limit")
        out = np.zeros((count, ncomp), dtype)
    else:
        view = doc.item("bufferViews", view_index, label)
        vlabel = f"bufferViews[{view_index}]"
        buffer_index = view.get("buffer")
        if not _is_int(buffer_index) or not 0 <= buffer_index < len(doc.buffers):
            raise doc.error(f"{vlabel}: buffer index {buffer_index!r} is out of range (the file has {len(doc.buffers)})")
        v_offset = _get_int(doc, view, "byteOffset", vlabel, default=0)
        v_length = _get_int(doc, view, "byteLength", vlabel, minimum=1)
        if v_length is None:
            raise doc.error(f"{vlabel} has no byteLength")
        buffer = doc.buffers[buffer_index]
        if v_offset + v_length > len(buffer):
            raise doc.error(f"{vlabel}: bytes {v_offset}..{v_offset + v_length} run past buffer {buffer_index} ({len(buffer)} bytes)")
        item = dtype.itemsize * ncomp
        stride = _get_int(doc, view, "byteStride", vlabel, minimum=4)
        if stride is None:
            stride = item
        elif stride > 252 or stride % 4 or stride < item:
            raise doc.error(f"{vlabel}: byteStride {stride} is invalid for elements of {item} bytes")
        a_offset = _get_int(doc, acc, "byteOffset", label, default=0)
        need = a_offset + stride * (count - 1) + item
        if need > v_length:
            raise doc.error(f"{label}: {count} elements need {need} bytes, its buffer view has {v_length}")
        start = v_offset + a_offset
        raw = np.frombuffer(buffer, np.uint8, count=stride * (count - 1) + item, offset=start)
        rows = np.lib.stride_tricks.as_strided(raw, (count, item), (stride, 1))
        out = np.ascontiguousarray(rows).view(dtype).reshape(count, ncomp)
    if np.issubdtype(dtype, np.floating):
        out = out.astype(np.float64)
        if not np.all(np.isfinite(out)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(out), axis=1))[0])
            raise doc.error(f"{label} contains NaN or infinite values (first at element {bad})")
    elif normalized:
        out = out.astype(np.float64) / np.iinfo(dtype).max
    else:
        out = out.astype(np.int64)
    return out


# ------------------------------------------------------------------------------------------
# Nodes
# ------------------------------------------------------------------------------------------


def node_parents(doc: GltfDocument) -> list[int]:
    """The parent of every node (-1 for a root), checking that the hierarchy is a forest.

    **Raises:** `GltfError` for a child index out of range, a node listed as its own child, a
    node with two parents (or listed twice by one), or a cycle.
    """
    nodes = doc.items("nodes")
    parent = [-1] * len(nodes)
    for i, node in enumerate(nodes):
        if not isinstance(node, dict):
            raise doc.error(f"nodes[{i}] must be an object")
        children = node.get("children", [])
        if not isinstance(children, list):
            raise doc.error(f"nodes[{i}].children must be an array")
        for c in children:
            if not _is_int(c) or not 0 <= c < len(nodes):
                raise doc.error(f"nodes[{i}].children: index {c!r} is out of range (the file has {len(nodes)} nodes)")
            if c == i:
                raise doc.error(f"nodes[{i}] lists itself as its child: the node hierarchy must be a tree")
            if parent[c] >= 0:
                raise doc.error(
                    f"node {c} has two parents (nodes {parent[c]} and {i}): the node hierarchy must be a tree"
                )
            parent[c] = i
    # With at most one parent each, a cycle is a parent chain that never reaches a root.
    state = [0] * len(nodes)  # 0 unvisited, 1 on the current chain, 2 known to reach a root
    for start in range(len(nodes)):
        chain, i = [], start
        while i >= 0 and state[i] == 0:
            state[i] = 1
            chain.append(i)
            i = parent[i]
        if i >= 0 and state[i] == 1:
            loop = chain[chain.index(i):]
            raise doc.error(f"the node hierarchy has a cycle through nodes {loop[:10]}: it must be a tree")
        for j in chain:
            state[j] = 2
    return parent


def _local_transform(doc: GltfDocument, node: dict, i: int) -> np.ndarray:
    where = f"nodes[{i}]"
    if node.get("matrix") is not None:
        m = _numbers(doc, node["matrix"], 16, f"{where}.matrix").reshape(4, 4).T  # column-major
        if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0]):
            raise doc.error(f"{where}.matrix is not an affine transform (last row {m[3].tolist()})")
        return m
    m = np.eye(4)
    if node.get("rotation") is not None:
        q = _numbers(doc, node["rotation"], 4, f"{where}.rotation")
        norm = float(np.linalg.norm(q))
        if not norm > 1e-8:
            raise doc.error(f"{where}.rotation is a zero quaternion")
        x, y, z, w = q / norm
        m[:3, :3] = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    if node.get("scale") is not None:
        m[:3, :3] = m[:3, :3] * _numbers(doc, node["scale"], 3, f"{where}.scale")
    if node.get("translation") is not None:
        m[:3, 3] = _numbers(doc, node["translation"], 3, f"{where}.translation")
    return m


def node_world_transforms(doc: GltfDocument) -> np.ndarray:
    """(n_nodes, 4, 4) world transform of every node, composed through the hierarchy
    (`node_parents`) from each node's ``matrix`` or translation, rotation and scale.

    **Raises:** `GltfError` for a non-tree hierarchy or an invalid or non-finite transform.
    """
    parent = node_parents(doc)
    nodes = doc.items("nodes")
    local = [_local_transform(doc, n, i) for i, n in enumerate(nodes)]
    world: list[np.ndarray | None] = [None] * len(nodes)
    with np.errstate(over="ignore", invalid="ignore"):  # overflow is checked below
        for start in range(len(nodes)):
            chain, i = [], start
            while i >= 0 and world[i] is None:
                chain.append(i)
                i = parent[i]
            above = np.eye(4) if i < 0 else world[i]
            for j in reversed(chain):
                above = above @ local[j]
                world[j] = above
    out = np.stack(cast(list[np.ndarray], world)) if world else np.zeros((0, 4, 4))  # every entry is set above
    if not np.all(np.isfinite(out)):
        raise doc.error("node transforms overflow to infinity when composed")
    return out


def _named_nodes(doc: GltfDocument) -> dict[str, int]:
    by_name: dict[str, int] = {}
    for i, node in enumerate(doc.items("nodes")):
        name = node.get("name") if isinstance(node, dict) else None
        if isinstance(name, str) and name in WEBXR_JOINT_NAMES:
            if name in by_name:
                raise doc.error(f"two nodes are named {name!r} (nodes {by_name[name]} and {i})")
            by_name[name] = i
    return by_name


def webxr_joint_frames(source: str | os.PathLike | GltfDocument) -> dict[str, np.ndarray]:
    """Rigid world-frame 4x4 transforms of the 25 WebXR-named joint nodes of a glTF file.

    Node transforms are composed through the node hierarchy (translation, rotation, scale or
    ``matrix``); any scale is then dropped (the vendored files store 0.99999994 and the like:
    joint frames are rigid).

    **Arguments:** `source` a file path or a `GltfDocument` from `read_gltf`.

    **Returns:** ``{webxr_name: (4, 4) array}`` for every name in `WEBXR_JOINT_NAMES`.

    **Raises:** `GltfError` naming the WebXR joints the file lacks, a name used twice, a node
    hierarchy that is not a tree, or a degenerate or mirroring joint transform.
    """
    doc = source if isinstance(source, GltfDocument) else read_gltf(source)
    by_name = _named_nodes(doc)
    missing = [n for n in WEBXR_JOINT_NAMES if n not in by_name]
    if missing:
        raise doc.error(f"missing WebXR hand joints {missing}")
    world = node_world_transforms(doc)
    frames = {}
    for name in WEBXR_JOINT_NAMES:
        m = world[by_name[name]].copy()
        try:
            u, s, vt = np.linalg.svd(m[:3, :3])
        except np.linalg.LinAlgError:
            raise doc.error(f"joint {name!r} has a degenerate world transform") from None
        if not (np.all(np.isfinite(s)) and s[-1] > _MIN_SINGULAR * s[0]):
            raise doc.error(f"joint {name!r} has a degenerate (zero-scale) world transform")
        rot = u @ vt
        if np.linalg.det(rot) < 0:
            raise doc.error(f"joint {name!r} has a mirroring world transform (negative scale); not supported")
        m[:3, :3] = rot
        frames[name] = m
    return frames


# ------------------------------------------------------------------------------------------
# The skinned mesh
# ------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class GltfSkin:
    """The skinned mesh of a glTF file, as stored (NumPy, float64 where floating), checked.

    **Fields:**

    - `positions`: (V, 3) the ``POSITION`` attribute (the mesh's bind-space coordinates) [m].
    - `normals`: (V, 3) the ``NORMAL`` attribute, or None.
    - `faces`: (F, 3) int32 triangles, in file order (primitives concatenated).
    - `joint_names`: names of the skin's joint nodes, in skin order ("" for an unnamed node).
    - `joints`: (V, 4 n) int indices into `joint_names` (``JOINTS_0``, then ``JOINTS_1`` ...:
      the file's n sets of four influences, side by side).
    - `joint_weights`: (V, 4 n) non-negative weights (``WEIGHTS_0`` ..., de-normalized if stored as
      integers); every row has a positive sum.
    - `inverse_bind`: (J, 4, 4) inverse bind matrix of each skin joint (identity if absent).
    - `frames`: world 4x4 transform of each of the 25 WebXR joints (`webxr_joint_frames`:
      rigid, any scale dropped).
    - `joint_world`: (J, 4, 4) world transform of each skin joint node as the file composes it
      (scale included: an armature stored in centimetres under a 0.01 scale), which glTF
      skinning multiplies by the inverse bind matrices.
    """

    positions: np.ndarray
    normals: np.ndarray | None
    faces: np.ndarray
    joint_names: tuple[str, ...]
    joints: np.ndarray
    joint_weights: np.ndarray
    inverse_bind: np.ndarray
    frames: dict[str, np.ndarray]
    joint_world: np.ndarray

    def bind_transforms(self) -> np.ndarray:
        """(J, 4, 4) ``jointWorld_k @ inverseBind_k`` of each skin joint at the file's node pose
        (identity where the bind pose is the node pose), with the joints' world transforms as
        the file composes them (`joint_world`, scale included, not the rigid `frames`: under a
        scaled armature the inverse bind matrices undo that scale); joints outside the WebXR
        names get the identity (they must carry no weight, see
        `jaxhand.hand.skin_frame_weights`)."""
        out = np.tile(np.eye(4), (len(self.joint_names), 1, 1))
        for k, name in enumerate(self.joint_names):
            if name in self.frames:
                out[k] = self.joint_world[k] @ self.inverse_bind[k]
        return out


def gltf_rest_vertices(skin: GltfSkin) -> np.ndarray:
    """(V, 3) the file's own glTF linear-blend skinning at its node pose [m, world frame]:
    ``sum_k w_k (jointWorld_k @ IBM_k) v`` over the ``JOINTS_n``/``WEIGHTS_n`` influences.

    **Raises:** `ValueError` if the result overflows (absurdly large values in the file).
    """
    bind = skin.bind_transforms()[skin.joints]  # (V, 4, 4, 4)
    w = skin.joint_weights / skin.joint_weights.sum(axis=1, keepdims=True)
    m = np.einsum("vk,vkab->vab", w, bind)
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.einsum("vab,vb->va", m[:, :3, :3], skin.positions) + m[:, :3, 3]
    if not np.all(np.isfinite(out)):
        raise ValueError("the skinned rest vertices overflow to NaN or infinity")
    return out


def _primitive(doc: GltfDocument, prim, k: int, n_joints: int):
    where = f"primitive {k}"
    if not isinstance(prim, dict):
        raise doc.error(f"{where} must be an object")
    mode = prim.get("mode", 4)
    if mode != 4:
        raise doc.error(f"{where} has mode {mode!r}; only triangles (4) are supported")
    attrs = prim.get("attributes")
    if not isinstance(attrs, dict):
        raise doc.error(f"{where} has no attributes object")
    for name in ("POSITION", "JOINTS_0", "WEIGHTS_0"):
        if attrs.get(name) is None:
            raise doc.error(f"{where} has no {name} attribute")
    p = read_accessor(doc, attrs["POSITION"], f"POSITION of {where}", types=("VEC3",), components=_FLOAT)
    n = None
    if attrs.get("NORMAL") is not None:
        n = read_accessor(doc, attrs["NORMAL"], f"NORMAL of {where}", types=("VEC3",), components=_FLOAT)
    if n is not None and len(n) != len(p):
        raise doc.error(f"{where}: NORMAL has {len(n)} elements, POSITION has {len(p)}")
    j_sets, w_sets = [], []
    for k_set in range(len(attrs) + 1):  # JOINTS_0/WEIGHTS_0, then JOINTS_1/WEIGHTS_1, ... (four influences each)
        jn, wn = f"JOINTS_{k_set}", f"WEIGHTS_{k_set}"
        if attrs.get(jn) is None and attrs.get(wn) is None:
            break
        for have, lack in ((jn, wn), (wn, jn)):
            if attrs.get(lack) is None:
                raise doc.error(f"{where} has {have} but no {lack} attribute")
        j = read_accessor(doc, attrs[jn], f"{jn} of {where}", types=("VEC4",), components=(5121, 5123))
        w = read_accessor(doc, attrs[wn], f"{wn} of {where}", types=("VEC4",), components=(5126, 5121, 5123), normalized_ok=True)
        for name, arr in ((jn, j), (wn, w)):
            if len(arr) != len(p):
                raise doc.error(f"{where}: {name} has {len(arr)} elements, POSITION has {len(p)}")
        if j.max(initial=0) >= n_joints:
            raise doc.error(f"{where}: {jn} indexes joint {int(j.max())}, past the skin's {n_joints} joints")
        if w.min(initial=0.0) < 0:
            raise doc.error(f"{where}: {wn} has negative weights")
        j_sets.append(j)
        w_sets.append(w)
    j, w = np.concatenate(j_sets, axis=1), np.concatenate(w_sets, axis=1)
    empty = np.flatnonzero(w.sum(axis=1) <= 0)
    if len(empty):
        raise doc.error(f"{where}: {len(empty)} vertices have no skin weight (first: {empty[:5].tolist()})")
    if prim.get("indices") is not None:
        idx = read_accessor(doc, prim["indices"], f"indices of {where}", types=("SCALAR",), components=_UNSIGNED).ravel()
    else:
        idx = np.arange(len(p))
    if len(idx) % 3 or len(idx) == 0:
        raise doc.error(f"{where} has {len(idx)} indices, not a positive multiple of 3")
    if idx.max() >= len(p):
        raise doc.error(f"{where}: index {int(idx.max())} is past its {len(p)} vertices")
    return p, n, j, w, idx.reshape(-1, 3)


def read_gltf_skin(path: str | os.PathLike) -> GltfSkin:
    """Read the skinned mesh of a glTF/GLB file whose skin joints carry the WebXR names.

    The file must hold exactly one skinned mesh node (triangle primitives with ``POSITION``,
    ``JOINTS_0`` and ``WEIGHTS_0``, and any further ``JOINTS_n``/``WEIGHTS_n`` pairs); its
    primitives are concatenated in order, so the vertex order is the file's.

    **Returns:** a `GltfSkin`.

    **Raises:** `GltfError` naming the file: for missing WebXR joints (see `webxr_joint_frames`),
    no (or more than one) skinned mesh, a primitive that is not triangles, a missing or
    malformed attribute, morph targets at non-zero default weights, or any of the problems
    listed in the module docstring.
    """
    doc = read_gltf(path)
    frames = webxr_joint_frames(doc)
    nodes = doc.items("nodes")
    skinned = [i for i, n in enumerate(nodes) if n.get("mesh") is not None and n.get("skin") is not None]
    if len(skinned) != 1:
        raise doc.error(f"expected exactly one skinned mesh node, found {len(skinned)}")
    node = nodes[skinned[0]]
    skin = doc.item("skins", node["skin"], f"nodes[{skinned[0]}].skin")
    joint_nodes = skin.get("joints")
    if not isinstance(joint_nodes, list) or not joint_nodes:
        raise doc.error(f"skins[{node['skin']}].joints must be a non-empty array")
    names = []
    for j in joint_nodes:
        name = doc.item("nodes", j, f"skins[{node['skin']}].joints").get("name", "")
        names.append(name if isinstance(name, str) else "")
    if len(set(joint_nodes)) != len(joint_nodes):
        raise doc.error(f"skins[{node['skin']}].joints lists a node twice")
    if skin.get("inverseBindMatrices") is not None:
        ibm = read_accessor(doc, skin["inverseBindMatrices"], "inverseBindMatrices", types=("MAT4",), components=_FLOAT)
        if len(ibm) != len(joint_nodes):
            raise doc.error(f"{len(ibm)} inverse bind matrices for {len(joint_nodes)} skin joints")
        ibm = ibm.reshape(-1, 4, 4).transpose(0, 2, 1)  # glTF matrices are column-major
    else:
        ibm = np.tile(np.eye(4), (len(joint_nodes), 1, 1))
    mesh = doc.item("meshes", node["mesh"], f"nodes[{skinned[0]}].mesh")
    prims = mesh.get("primitives")
    if not isinstance(prims, list) or not prims:
        raise doc.error(f"meshes[{node['mesh']}].primitives must be a non-empty array")
    # Morph targets at non-zero default weights move the rest mesh away from POSITION; only
    # POSITION is read, so such a mesh is refused (at zero weights it is POSITION itself).
    morph = node.get("weights", mesh.get("weights"))
    if any(isinstance(p, dict) and p.get("targets") for p in prims) and morph is not None:
        if not isinstance(morph, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in morph):
            raise doc.error(f"the skinned mesh's morph target weights must be an array of numbers, got {morph!r}"[:300])
        if any(x != 0 for x in morph):
            raise doc.error("the skinned mesh has morph targets at non-zero default weights; not supported")
    pos, nrm, faces, jnt, wts = [], [], [], [], []
    n_vert = 0
    for k, prim in enumerate(prims):
        p, n, j, w, f = _primitive(doc, prim, k, len(joint_nodes))
        pos.append(p)
        nrm.append(n)
        jnt.append(j)
        wts.append(w)
        faces.append(f + n_vert)
        n_vert += len(p)
    if n_vert >= 2**31:
        raise doc.error(f"{n_vert} vertices are too many")
    has_normals = all(n is not None for n in nrm)
    width = max(j.shape[1] for j in jnt)  # primitives with fewer influence sets: zero weights
    jnt = [np.pad(j, ((0, 0), (0, width - j.shape[1]))) for j in jnt]
    wts = [np.pad(w, ((0, 0), (0, width - w.shape[1]))) for w in wts]
    return GltfSkin(
        positions=np.concatenate(pos),
        normals=np.concatenate(nrm) if has_normals else None,
        faces=np.concatenate(faces).astype(np.int32),
        joint_names=tuple(names),
        joints=np.concatenate(jnt),
        joint_weights=np.concatenate(wts),
        inverse_bind=ibm,
        frames=frames,
        joint_world=node_world_transforms(doc)[joint_nodes],
    )

