"""A fuzz of the glTF loader (issue 13, acceptance): mutated copies of ``jaxhand/data/right.glb``
(truncations, flipped bytes, node cycles, NaN values, type-confused JSON fields), each with a
time limit. Every file gives a hand whose arrays are all finite, or a `GltfError` (a
`ValueError`) naming the file: never a hang, never another exception. A fast deterministic
subset runs by default; a larger one is marked slow."""

import json
import struct

import numpy as np
import pytest
from test_gltf import time_limit  # one SIGALRM guard for both glTF test files

from jaxhand.gltf import GltfError
from jaxhand.hand import Hand, load_gltf_hand
from jaxhand.skeleton import default_data_path

RIGHT = default_data_path("right.glb")
TIME_LIMIT_S = 20.0  # per file; a load takes milliseconds (the limit only catches hangs)
JUNK = [None, -1, 0, 10**12, 10**400, 1.5, -1e308, "x", [], {}, [0, 0], True, float("nan"), float("inf")]


def _parts() -> tuple[bytes, dict, bytes]:
    data = RIGHT.read_bytes()
    n = struct.unpack_from("<I", data, 12)[0]
    m = struct.unpack_from("<I", data, 20 + n)[0]
    return data, json.loads(data[20 : 20 + n]), data[28 + n : 28 + n + m]


def _glb(doc: dict, blob: bytes) -> bytes:
    js = json.dumps(doc).encode()  # NaN and Infinity are written as such (invalid JSON numbers)
    js += b" " * (-len(js) % 4)
    blob = blob + b"\0" * (-len(blob) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(blob), 0x004E4942) + blob
    return struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body


def _leaves(obj, path=()):
    """Every (path, value) of a JSON tree's leaves and containers, depth first."""
    yield path, obj
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _leaves(v, path + (i,))


def _set(obj, path, value):
    for k in path[:-1]:
        obj = obj[k]
    obj[path[-1]] = value


def mutants(seed: int, n: int):
    """`n` mutated files (name, bytes), deterministic in `seed`."""
    rng = np.random.default_rng(seed)
    data, doc, blob = _parts()
    json_end = 20 + struct.unpack_from("<I", data, 12)[0]
    nodes = doc["nodes"]
    kinds = ["truncate", "flip_json", "flip_bin", "flip_any", "cycle", "nan_json", "nan_bin", "junk_json", "drop_json"]
    for k in range(n):
        kind = kinds[k % len(kinds)]
        if kind == "truncate":
            out = data[: int(rng.integers(0, len(data)))]
        elif kind in ("flip_json", "flip_bin", "flip_any"):
            out = bytearray(data)
            lo, hi = {"flip_json": (20, json_end), "flip_bin": (json_end + 8, len(data)), "flip_any": (0, len(data))}[kind]
            for pos in rng.integers(lo, hi, size=int(rng.integers(1, 6))):
                out[pos] ^= 1 << int(rng.integers(0, 8))
            out = bytes(out)
        elif kind == "cycle":
            d = json.loads(json.dumps(doc))
            a, b = (int(x) for x in rng.choice(len(nodes), 2, replace=False))
            d["nodes"][a].setdefault("children", []).append(b)  # a second parent, or a loop
            if rng.random() < 0.5:
                d["nodes"][b].setdefault("children", []).append(a)
            out = _glb(d, blob)
        elif kind == "nan_json":
            d = json.loads(json.dumps(doc))
            node = d["nodes"][int(rng.integers(0, 25))]
            field = str(rng.choice(["translation", "rotation", "scale"]))
            size = {"translation": 3, "rotation": 4, "scale": 3}[field]
            vec = list(node.get(field, [1.0] * size))
            vec[int(rng.integers(0, size))] = float(rng.choice([np.nan, np.inf, -np.inf]))
            node[field] = vec
            out = _glb(d, blob)
        elif kind == "nan_bin":
            arr = bytearray(blob)
            for _ in range(int(rng.integers(1, 4))):
                pos = 4 * int(rng.integers(0, (84604 + 1600) // 4))  # float32 slots of the vertex data and IBMs
                struct.pack_into("<f", arr, pos, float(rng.choice([np.nan, np.inf, -np.inf, 3e38, -1e-45])))
            out = _glb(doc, bytes(arr))
        elif kind == "junk_json":
            d = json.loads(json.dumps(doc))
            paths = [p for p, _ in _leaves(d) if p]
            for _ in range(int(rng.integers(1, 3))):
                _set(d, paths[int(rng.integers(0, len(paths)))], JUNK[int(rng.integers(0, len(JUNK)))])
            out = _glb(d, blob)
        else:  # drop_json: remove a key or an array element
            d = json.loads(json.dumps(doc))
            paths = [p for p, _ in _leaves(d) if p]
            path = paths[int(rng.integers(0, len(paths)))]
            parent = d
            for key in path[:-1]:
                parent = parent[key]
            del parent[path[-1]]
            out = _glb(d, blob)
        yield f"{seed}-{k}-{kind}", out


def _check(tmp_path, name, content):
    path = tmp_path / f"{name}.glb"
    path.write_bytes(content)
    try:
        with time_limit(TIME_LIMIT_S):
            hand = load_gltf_hand(path)
    except GltfError as err:
        assert str(path) in str(err), f"{name}: the error does not name the file: {err}"
        return "error"
    assert isinstance(hand, Hand)
    for leaf in (hand.surface.vertices, hand.surface.weights, hand.skeleton.offsets, hand.skeleton.rest_rotations, hand.skeleton.tip_offsets):
        assert np.all(np.isfinite(np.asarray(leaf))), f"{name}: a hand with non-finite arrays"
    return "hand"


def _run(tmp_path, seed, n):
    outcomes = {"hand": 0, "error": 0}
    for name, content in mutants(seed, n):
        outcomes[_check(tmp_path, name, content)] += 1  # anything else (a raw exception, a hang) fails here
    return outcomes


def test_fuzz_fast_subset(tmp_path):
    outcomes = _run(tmp_path, seed=0, n=45)
    assert outcomes["error"] > 10 and sum(outcomes.values()) == 45, outcomes


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(1, 9))
def test_fuzz_large(tmp_path, seed):
    outcomes = _run(tmp_path, seed=seed, n=90)
    assert sum(outcomes.values()) == 90, outcomes


def test_the_unmutated_file_loads_through_the_same_path(tmp_path):
    data, doc, blob = _parts()
    assert _check(tmp_path, "same", _glb(doc, blob)) == "hand"
    assert _check(tmp_path, "original", data) == "hand"
