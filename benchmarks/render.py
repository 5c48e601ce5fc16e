"""Rendering throughput: jaxhand's moderngl Renderer vs pyrender vs a bare moderngl loop.

Frames/s for shaded RGB plus metric-depth readback at 512x512 of the hand mesh, same mesh,
resolution and camera for every contender, measured in the same run:

- ``render.Renderer.render(outputs=("rgb", "depth"))``: uploads the vertices, recomputes
  area-weighted normals, draws and reads rgb (uint8) and depth (float32) each frame, i.e. what
  an animation of a posed hand costs per frame;
- pyrender ``OffscreenRenderer`` (EGL) on a static scene (its best case: the mesh is uploaded
  once) and, as a second row, with a new mesh per frame (what posing requires with pyrender);
- a bare moderngl loop (static buffers, a constant-colour shader, one clear, one draw, the same
  two reads into preallocated arrays): the ceiling for this GL driver.

Silhouette-only frames/s (bool mask) are reported too, against pyrender's depth-only pass.

Run: ``python benchmarks/render.py`` (set ``BENCH_QUICK=1`` for a short run).
"""

from __future__ import annotations

import os
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # before pyrender / PyOpenGL are imported

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from benchmarks._common import best_time, timed, write_results  # noqa: E402

SIZE = 512
QUICK = bool(os.environ.get("BENCH_QUICK"))
REPEAT = 3 if QUICK else 9  # interleaved rounds
MIN_TIME = 0.4 if QUICK else 1.2  # seconds per round and contender, times 4


def load_mesh() -> tuple[np.ndarray, np.ndarray, str]:
    """The default hand's rest surface if the model provides one, else the glb mesh."""
    try:
        try:
            from jaxhand import default_hand
        except ImportError:
            from jaxhand.hand import default_hand
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            hand = default_hand()
        v = np.asarray(hand.surface.vertices, dtype=np.float64)
        f = np.asarray(hand.surface.faces, dtype=np.int64)
        return v, f, "jaxhand.default_hand() rest surface"
    except Exception as err:  # the model package is optional for this benchmark
        import trimesh

        m = trimesh.load(ROOT / "jaxhand/data/right.glb", force="mesh")
        return np.asarray(m.vertices), np.asarray(m.faces), f"jaxhand/data/right.glb mesh (default_hand unavailable: {err})"


def fps(seconds: float) -> float:
    return 1.0 / seconds


def setup_ours(v, f, cam):
    """Contender functions of the jaxhand Renderer (one frame each) and its setup time."""
    from render import Renderer

    start = time.perf_counter()
    r = Renderer(SIZE, SIZE)
    r.render(v, f, cam, outputs=("rgb", "depth"))
    setup = time.perf_counter() - start
    views = [cam] * 8
    fns = {
        "ours_rgbd": lambda: r.render(v, f, cam, outputs=("rgb", "depth")),
        "ours_full": lambda: r.render(v, f, cam),
        "ours_views": lambda: r.render(v, f, views, outputs=("rgb", "depth")),
        "ours_sil": lambda: r.silhouette(v, f, cam),
    }
    return r, fns, setup


def setup_ceiling(v, f, cam):
    """A bare moderngl loop: static buffers, constant colour + camera z, one clear, one draw,
    the same two read-backs (RGBA8 and R32F) into preallocated arrays."""
    from render.camera import opengl_projection
    from render.rasterizer import _context

    ctx = _context()
    with ctx:
        prog = ctx.program(
            vertex_shader="""
            #version 330
            uniform mat4 u_w2c; uniform mat4 u_proj;
            in vec3 in_pos; out float v_z;
            void main() { vec4 pc = u_w2c * vec4(in_pos, 1.0); v_z = pc.z; gl_Position = u_proj * pc; }
            """,
            fragment_shader="""
            #version 330
            in float v_z;
            layout(location = 0) out vec4 f_color; layout(location = 1) out float f_depth;
            void main() { f_color = vec4(0.9, 0.7, 0.6, 1.0); f_depth = v_z; }
            """,
        )
        prog["u_w2c"].write(np.asarray(cam.world_to_camera).T.astype("f4").tobytes())
        prog["u_proj"].write(opengl_projection(cam).T.astype("f4").tobytes())
        vbo = ctx.buffer(np.ascontiguousarray(v, dtype="f4"))
        ibo = ctx.buffer(np.ascontiguousarray(f, dtype="u4"))
        vao = ctx.vertex_array(prog, [(vbo, "3f", "in_pos")], ibo)
        size = (SIZE, SIZE)
        fbo = ctx.framebuffer(
            [ctx.renderbuffer(size, 4), ctx.renderbuffer(size, 1, dtype="f4")], ctx.depth_renderbuffer(size)
        )
        mask_fbo = ctx.framebuffer([ctx.renderbuffer(size, 1)])
        rgba = np.empty((SIZE, SIZE, 4), np.uint8)  # read as RGBA like ours (the fastest read)
        depth = np.empty((SIZE, SIZE), np.float32)
        mask = np.empty((SIZE, SIZE), np.uint8)

    def frame():
        with ctx:
            ctx.enable(ctx.DEPTH_TEST)
            fbo.use()
            fbo.clear(1.0, 1.0, 1.0, 1.0, depth=1.0)
            vao.render()
            fbo.read_into(rgba, components=4)
            fbo.read_into(depth, components=1, attachment=1, dtype="f4")

    def sil():
        with ctx:
            ctx.disable(ctx.DEPTH_TEST)
            mask_fbo.use()
            mask_fbo.clear()
            vao.render()
            mask_fbo.read_into(mask, components=1)

    frame()
    sil()
    return {"ceiling_rgbd": frame, "ceiling_sil": sil}


def setup_pyrender(v, f, cam):
    """pyrender contenders (static scene, new mesh per frame, depth only) or an error string."""
    try:
        import pyrender
        import trimesh
    except Exception as err:  # the `bench` extra is optional
        return None, {}, f"pyrender unavailable: {type(err).__name__}: {err}"
    try:
        start = time.perf_counter()
        r = pyrender.OffscreenRenderer(SIZE, SIZE)
        scene = pyrender.Scene(bg_color=[1.0, 1.0, 1.0, 1.0], ambient_light=[0.2, 0.2, 0.2])
        material = pyrender.MetallicRoughnessMaterial(baseColorFactor=[0.89, 0.68, 0.56, 1.0])
        state = {"node": scene.add(pyrender.Mesh.from_trimesh(trimesh.Trimesh(v, f, process=False),
                                                              material=material, smooth=True))}
        fx, fy, cx, cy = (float(x) for x in np.asarray(cam.intrinsics))
        # pyrender cameras follow OpenGL (look along -z, y up): flip our OpenCV camera's y and z
        pose = np.asarray(cam.camera_to_world) @ np.diag([1.0, -1.0, -1.0, 1.0])
        scene.add(pyrender.IntrinsicsCamera(fx, fy, cx, cy, znear=cam.near, zfar=cam.far), pose=pose)
        scene.add(pyrender.DirectionalLight(intensity=3.0), pose=pose)
        color, depth = r.render(scene)
        setup = time.perf_counter() - start

        def new_mesh():
            scene.remove_node(state["node"])
            mesh = pyrender.Mesh.from_trimesh(trimesh.Trimesh(v, f, process=False), material=material, smooth=True)
            state["node"] = scene.add(mesh)
            return r.render(scene)

        new_mesh()
        fns = {
            "pyrender_rgbd": lambda: r.render(scene),
            "pyrender_new_mesh": new_mesh,
            "pyrender_depth": lambda: r.render(scene, flags=pyrender.RenderFlags.DEPTH_ONLY),
        }
        return r, fns, {"setup": setup, "color": color, "depth": depth}
    except Exception as err:
        return None, {}, f"pyrender failed on EGL: {type(err).__name__}: {err}"


def interleaved_best(fns: dict, rounds: int, block_s: float) -> dict[str, float]:
    """Best seconds per call of each function, measured in interleaved rounds so that every
    contender sees the same machine load (the machine is shared)."""
    number = {}
    for name, fn in fns.items():  # calibrate a block of about block_s seconds
        t = best_time(fn, repeat=1, number=1)
        number[name] = max(1, int(block_s / max(t, 1e-6)))
    best = {name: float("inf") for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            best[name] = min(best[name], best_time(fn, repeat=1, number=number[name]))
    return best


def main() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    from render import default_views

    v, f, source = load_mesh()
    cam = default_views(v, 1, SIZE, SIZE)[0]
    renderer, fns, setup_ours_s = setup_ours(v, f, cam)
    fns.update(setup_ceiling(v, f, cam))
    py_renderer, py_fns, peer = setup_pyrender(v, f, cam)
    fns.update(py_fns)
    t = interleaved_best(fns, rounds=REPEAT, block_s=MIN_TIME / 4)
    t["ours_views"] /= 8
    res = renderer.render(v, f, cam)
    renderer.close()
    if py_renderer is not None:
        py_renderer.delete()
    ours = {"setup": setup_ours_s, "rgbd": t["ours_rgbd"], "full": t["ours_full"], "sil": t["ours_sil"],
            "views": t["ours_views"], "result": res}
    ceiling = {"rgbd": t["ceiling_rgbd"], "sil": t["ceiling_sil"]}
    if isinstance(peer, str):
        peer = {"error": peer}
    else:
        peer.update(rgbd=t["pyrender_rgbd"], rgbd_new_mesh=t["pyrender_new_mesh"], sil=t["pyrender_depth"])

    rows = [
        {"contender": "jaxhand Renderer", "output": "rgb + depth", "fps": fps(ours["rgbd"]), "ms_per_frame": 1e3 * ours["rgbd"]},
        {"contender": "jaxhand Renderer", "output": "rgb + depth + mask", "fps": fps(ours["full"]), "ms_per_frame": 1e3 * ours["full"]},
        {"contender": "jaxhand Renderer, 8 views/call", "output": "rgb + depth", "fps": fps(ours["views"]), "ms_per_frame": 1e3 * ours["views"]},
        {"contender": "jaxhand Renderer", "output": "silhouette (bool)", "fps": fps(ours["sil"]), "ms_per_frame": 1e3 * ours["sil"]},
        {"contender": "bare moderngl (ceiling)", "output": "rgb + depth", "fps": fps(ceiling["rgbd"]), "ms_per_frame": 1e3 * ceiling["rgbd"]},
        {"contender": "bare moderngl (ceiling)", "output": "silhouette (uint8)", "fps": fps(ceiling["sil"]), "ms_per_frame": 1e3 * ceiling["sil"]},
    ]
    extra = {
        "mesh": {"source": source, "vertices": int(len(v)), "faces": int(len(f))},
        "resolution": [SIZE, SIZE],
        "setup_s": {"jaxhand (context + shaders + first frame)": ours["setup"]},
    }
    ratio = {
        "ours_vs_ceiling_rgbd": ceiling["rgbd"] / ours["rgbd"],
        "ours_vs_ceiling_silhouette": ceiling["sil"] / ours["sil"],
    }
    if "error" in peer:
        notes_peer = f"pyrender was not measured: {peer['error']}."
    else:
        rows += [
            {"contender": "pyrender (static scene)", "output": "rgb + depth", "fps": fps(peer["rgbd"]), "ms_per_frame": 1e3 * peer["rgbd"]},
            {"contender": "pyrender (new mesh per frame)", "output": "rgb + depth", "fps": fps(peer["rgbd_new_mesh"]), "ms_per_frame": 1e3 * peer["rgbd_new_mesh"]},
            {"contender": "pyrender (static, DEPTH_ONLY)", "output": "depth (silhouette = depth > 0)", "fps": fps(peer["sil"]), "ms_per_frame": 1e3 * peer["sil"]},
        ]
        extra["setup_s"]["pyrender (renderer + scene + first frame)"] = peer["setup"]
        ratio.update(
            ours_vs_pyrender_static=peer["rgbd"] / ours["rgbd"],
            ours_vs_pyrender_new_mesh=peer["rgbd_new_mesh"] / ours["rgbd"],
            ours_silhouette_vs_pyrender_depth_only=peer["sil"] / ours["sil"],
        )
        res = ours["result"]
        peer_mask = peer["depth"] > 0
        iou = float((peer_mask & res.mask).sum() / max((peer_mask | res.mask).sum(), 1))
        both = peer_mask & res.mask
        rel = float(np.median(np.abs(peer["depth"][both] - res.depth[both]) / res.depth[both])) if both.any() else float("nan")
        extra["agreement_with_pyrender"] = {"mask_iou": iou, "median_relative_depth_difference": rel}
        notes_peer = (
            f"Agreement with pyrender on this camera: mask IoU {iou:.4f}, median relative depth difference {rel:.2e}."
        )
    extra["ratios"] = ratio
    targets = []
    if "ours_vs_pyrender_static" in ratio:
        r8 = ratio["ours_vs_pyrender_static"]
        targets.append(f"**>= 8x pyrender** (static scene, its best case): {r8:.2f}x, {'met' if r8 >= 8 else 'NOT met'}"
                       f" (against pyrender re-posing a mesh per frame: {ratio['ours_vs_pyrender_new_mesh']:.1f}x)")
    rc = ratio["ours_vs_ceiling_rgbd"]
    targets.append(f"**>= 70% of the bare moderngl ceiling**: {100 * rc:.0f}%, {'met' if rc >= 0.7 else 'NOT met'}")
    import moderngl

    from render.rasterizer import _context

    with _context() as ctx:
        gl = f"{ctx.info['GL_RENDERER']} / {ctx.info['GL_VERSION']}"
    notes = "\n".join(
        [
            f"Mesh: {source}, {len(v)} vertices, {len(f)} faces; {SIZE}x{SIZE}; camera `default_views(v, 1, {SIZE}, {SIZE})[0]`.",
            f"GL: {gl} (moderngl {moderngl.__version__}, EGL).",
            "Ours re-uploads the vertices and recomputes normals every frame (a posed hand); best of "
            f"{REPEAT} interleaved rounds (every contender measured in each round, so all see the same load "
            "on this shared machine). Setup (context, shaders, first frame) is excluded from frames/s: "
            + ", ".join(f"{k}: {s:.3f} s" for k, s in extra["setup_s"].items())
            + ".",
            notes_peer,
            "",
            "Targets:",
            *[f"- {t}" for t in targets],
            f"- silhouette vs bare silhouette ceiling: {100 * ratio['ours_vs_ceiling_silhouette']:.0f}%"
            + (
                f"; vs pyrender DEPTH_ONLY: {ratio['ours_silhouette_vs_pyrender_depth_only']:.2f}x"
                if "ours_silhouette_vs_pyrender_depth_only" in ratio
                else ""
            ),
        ]
    )
    path = write_results("render", rows, title="Headless rendering at 512x512: frames/s", notes=notes, extra=extra)
    print((path.with_suffix(".md")).read_text())


if __name__ == "__main__":
    main()
