"""Rendering throughput: jaxhand's moderngl Renderer vs pyrender vs a bare moderngl loop.

Frames/s for shaded RGB plus metric-depth readback at 512x512 of the hand mesh, same mesh,
resolution and camera for every contender, measured in the same run:

- ``render.Renderer.render(outputs=("rgb", "depth"))``: uploads the vertices, recomputes
  area-weighted normals, draws and reads rgb (uint8) and depth (float32) each frame, i.e. what
  an animation of a posed hand costs per frame (it alternates between two poses, so nothing
  can be reused from the previous frame); the hand is closed, so it culls back faces
  (``culling="auto"``);
- pyrender ``OffscreenRenderer`` (EGL) on a static scene (its best case: the mesh is uploaded
  once) and, as a second row, with a new mesh per frame (what posing requires with pyrender);
  its materials are single-sided by default, so it culls back faces too;
- a bare moderngl loop (static buffers, a constant-colour shader, one clear, one draw, the same
  two reads into preallocated arrays): the ceiling for this GL driver, timed twice: drawing
  both sides, and culling back faces as ours does (the like-for-like ceiling, which the 70%
  target is judged against).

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

from benchmarks._common import best_time, write_results  # noqa: E402

SIZE = 512
QUICK = bool(os.environ.get("BENCH_QUICK"))
REPEAT = 4 if QUICK else 25  # interleaved rounds
BLOCK_S = 0.05 if QUICK else 0.08  # seconds per contender and round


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
    from jaxhand.render import Renderer

    start = time.perf_counter()
    r = Renderer(SIZE, SIZE)
    r.render(v, f, cam, outputs=("rgb", "depth"))
    setup = time.perf_counter() - start
    views = [cam] * 8
    # Two poses, alternated frame by frame: the second bends the hand a little about the wrist
    # (a rotation of 0.1 rad about x through the centroid), so the normals change as well.
    c = v.mean(axis=0)
    rot = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(0.1), -np.sin(0.1)], [0.0, np.sin(0.1), np.cos(0.1)]])
    poses = (v, (v - c) @ rot.T + c)
    frame = iter(range(1 << 62))

    def pose():
        return poses[next(frame) & 1]

    # the animation-loop form: each frame overwrites the previous result (out=), no allocation
    prev = {
        "rgbd": r.render(v, f, cam, outputs=("rgb", "depth")),
        "full": r.render(v, f, cam),
        "views": r.render(v, f, views, outputs=("rgb", "depth")),
        "sil": r.silhouette(v, f, cam),
    }
    fns = {
        "ours_rgbd": lambda: r.render(pose(), f, cam, outputs=("rgb", "depth"), out=prev["rgbd"]),
        "ours_rgbd_alloc": lambda: r.render(pose(), f, cam, outputs=("rgb", "depth")),
        "ours_full": lambda: r.render(pose(), f, cam, out=prev["full"]),
        "ours_views": lambda: r.render(pose(), f, views, outputs=("rgb", "depth"), out=prev["views"]),
        "ours_sil": lambda: r.silhouette(pose(), f, cam, out=prev["sil"]),
        "ours_sil_alloc": lambda: r.silhouette(pose(), f, cam),
    }
    return r, fns, setup


def setup_ceiling(v, f, cam):
    """A bare moderngl loop: static buffers, constant colour + camera z, one clear, one draw,
    the same two read-backs (RGBA8 and R32F) into preallocated arrays."""
    from jaxhand.camera import opengl_projection
    from jaxhand.render.context import gl_context

    ctx = gl_context()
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

    def culling(on: bool):
        # Our camera puts image row 0 at the top, so GL sees the image flipped and outward faces
        # wind clockwise in window coordinates.
        if on:
            ctx.front_face = "cw"
            ctx.enable(ctx.CULL_FACE)
        else:
            ctx.disable(ctx.CULL_FACE)

    def loop(cull: bool, target, depth_test: bool, background: float, reads):
        """One frame: clear to ``background``, draw, read ``reads`` ((array, read_into kwargs)
        pairs) back."""

        def run():
            with ctx:
                culling(cull)
                (ctx.enable if depth_test else ctx.disable)(ctx.DEPTH_TEST)
                target.use()
                target.clear(background, background, background, 1.0, depth=1.0)
                vao.render()
                for arr, kwargs in reads:
                    target.read_into(arr, **kwargs)

        return run

    rgbd = [(rgba, {"components": 4}), (depth, {"components": 1, "attachment": 1, "dtype": "f4"})]
    sil = [(mask, {"components": 1})]
    fns = {
        "ceiling_rgbd": loop(False, fbo, True, 1.0, rgbd),
        "ceiling_rgbd_culled": loop(True, fbo, True, 1.0, rgbd),
        "ceiling_sil": loop(False, mask_fbo, False, 0.0, sil),
        "ceiling_sil_culled": loop(True, mask_fbo, False, 0.0, sil),
    }
    for fn in fns.values():
        fn()
    with ctx:
        culling(False)
    return fns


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


def interleaved_best(fns: dict, rounds: int, block_s: float) -> tuple[dict[str, float], dict[str, float]]:
    """Best wall and best CPU seconds per call of each function, measured in interleaved rounds
    so that every contender sees the same machine load (the machine is shared).

    CPU time is that of the whole process (the GL driver's worker threads included): on a
    loaded machine it measures the work a frame costs far more stably than wall time.
    """
    number = {}
    for name, fn in fns.items():  # calibrate a block of about block_s seconds
        number[name] = max(1, int(block_s / max(best_time(fn, repeat=1, number=1), 1e-6)))
    wall = {name: float("inf") for name in fns}
    cpu = {name: float("inf") for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            c0 = time.process_time()
            wall[name] = min(wall[name], best_time(fn, repeat=1, number=number[name]))
            cpu[name] = min(cpu[name], (time.process_time() - c0) / number[name])
    return wall, cpu


def main() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxhand.camera import default_views

    v, f, source = load_mesh()
    cam = default_views(v, 1, SIZE, SIZE)[0]
    renderer, fns, setup_ours_s = setup_ours(v, f, cam)
    fns.update(setup_ceiling(v, f, cam))
    py_renderer, py_fns, peer = setup_pyrender(v, f, cam)
    fns.update(py_fns)
    t, cpu = interleaved_best(fns, rounds=REPEAT, block_s=BLOCK_S)
    t["ours_views"] /= 8
    cpu["ours_views"] /= 8
    res = renderer.render(v, f, cam)
    renderer.close()
    if py_renderer is not None:
        py_renderer.delete()

    labels = {
        "ours_rgbd": ("jaxhand Renderer (out=)", "rgb + depth"),
        "ours_rgbd_alloc": ("jaxhand Renderer (new arrays)", "rgb + depth"),
        "ours_full": ("jaxhand Renderer (out=)", "rgb + depth + mask"),
        "ours_views": ("jaxhand Renderer (out=), 8 views per call", "rgb + depth"),
        "ours_sil": ("jaxhand Renderer.silhouette (out=)", "silhouette (bool)"),
        "ours_sil_alloc": ("jaxhand Renderer.silhouette (new array)", "silhouette (bool)"),
        "ceiling_rgbd_culled": ("bare moderngl loop, back faces culled (ceiling)", "rgb + depth"),
        "ceiling_rgbd": ("bare moderngl loop, both sides drawn", "rgb + depth"),
        "ceiling_sil_culled": ("bare moderngl loop, back faces culled (ceiling)", "silhouette (uint8)"),
        "ceiling_sil": ("bare moderngl loop, both sides drawn", "silhouette (uint8)"),
        "pyrender_rgbd": ("pyrender, static scene", "rgb + depth"),
        "pyrender_new_mesh": ("pyrender, new mesh per frame", "rgb + depth"),
        "pyrender_depth": ("pyrender, static, DEPTH_ONLY", "depth (silhouette = depth > 0)"),
    }
    rows = [
        {"contender": labels[k][0], "output": labels[k][1], "fps": fps(t[k]), "ms_per_frame": 1e3 * t[k],
         "cpu_ms_per_frame": 1e3 * cpu[k]}
        for k in labels
        if k in t
    ]
    extra = {
        "mesh": {"source": source, "vertices": int(len(v)), "faces": int(len(f))},
        "resolution": [SIZE, SIZE],
        "setup_s": {"jaxhand (context + shaders + first frame)": setup_ours_s},
        "wall_s": t,
        "cpu_s": cpu,
    }
    pairs = {
        "ours_vs_ceiling_rgbd": ("ceiling_rgbd_culled", "ours_rgbd"),
        "ours_new_arrays_vs_ceiling_rgbd": ("ceiling_rgbd_culled", "ours_rgbd_alloc"),
        "ours_vs_two_sided_loop_rgbd": ("ceiling_rgbd", "ours_rgbd"),
        "ours_new_arrays_vs_pyrender_static": ("pyrender_rgbd", "ours_rgbd_alloc"),
        "ours_vs_ceiling_silhouette": ("ceiling_sil_culled", "ours_sil"),
        "ours_vs_pyrender_static": ("pyrender_rgbd", "ours_rgbd"),
        "ours_vs_pyrender_new_mesh": ("pyrender_new_mesh", "ours_rgbd"),
        "ours_silhouette_vs_pyrender_depth_only": ("pyrender_depth", "ours_sil"),
    }
    ratio = {k: t[a] / t[b] for k, (a, b) in pairs.items() if a in t}
    ratio_cpu = {k: cpu[a] / cpu[b] for k, (a, b) in pairs.items() if a in t}
    extra["ratios_wall"] = ratio
    extra["ratios_cpu"] = ratio_cpu
    if isinstance(peer, str):
        notes_peer = f"pyrender was not measured: {peer}."
    else:
        extra["setup_s"]["pyrender (renderer + scene + first frame)"] = peer["setup"]
        peer_mask = peer["depth"] > 0
        iou = float((peer_mask & res.mask).sum() / max((peer_mask | res.mask).sum(), 1))
        both = peer_mask & res.mask
        rel = float(np.median(np.abs(peer["depth"][both] - res.depth[both]) / res.depth[both])) if both.any() else float("nan")
        extra["agreement_with_pyrender"] = {"mask_iou": iou, "median_relative_depth_difference": rel}
        notes_peer = (
            f"Same picture as pyrender: mask IoU {iou:.4f}, median relative depth difference {rel:.2e} "
            "(pyrender reads its depth buffer back and linearises it; ours writes camera z to a float target)."
        )

    def verdict(key, target, pct=False):
        w, c = ratio[key], ratio_cpu[key]
        fmt = (lambda x: f"{100 * x:.0f}%") if pct else (lambda x: f"{x:.2f}x")
        ok = "met" if min(w, c) >= target else ("met by one measure only" if max(w, c) >= target else "NOT met")
        return f"{fmt(w)} by wall time, {fmt(c)} by CPU time: {ok}"

    targets = []
    if "ours_vs_pyrender_static" in ratio:
        targets.append("**>= 8x pyrender** (static scene, pyrender's best case): " + verdict("ours_vs_pyrender_static", 8))
        targets.append("vs pyrender re-posing (a new mesh per frame, as posing needs): " + verdict("ours_vs_pyrender_new_mesh", 8))
        targets.append("the same with new output arrays each frame (no out=): "
                       + verdict("ours_new_arrays_vs_pyrender_static", 8))
    targets.append("**>= 70% of the bare moderngl ceiling** (rgb + depth, the loop culling back faces as ours does): "
                   + verdict("ours_vs_ceiling_rgbd", 0.7, pct=True))
    targets.append("the same with new output arrays each frame (no out=): "
                   + verdict("ours_new_arrays_vs_ceiling_rgbd", 0.7, pct=True))

    def info(key, pct=False):
        fmt = (lambda x: f"{100 * x:.0f}%") if pct else (lambda x: f"{x:.2f}x")
        return f"{fmt(ratio[key])} by wall time, {fmt(ratio_cpu[key])} by CPU time"

    targets.append("(no target) vs the bare loop drawing both sides (the ceiling before ours culled): "
                   + info("ours_vs_two_sided_loop_rgbd", pct=True))
    targets.append("(no target) silhouette vs the bare silhouette loop (culled): " + info("ours_vs_ceiling_silhouette", pct=True))
    if "ours_silhouette_vs_pyrender_depth_only" in ratio:
        targets.append("(no target) silhouette vs pyrender DEPTH_ONLY: " + info("ours_silhouette_vs_pyrender_depth_only"))
    import moderngl

    from jaxhand.render.context import gl_context

    with gl_context() as ctx:
        gl = f"{ctx.info['GL_RENDERER']} / {ctx.info['GL_VERSION']}"
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    notes = "\n".join(
        [
            f"Mesh: {source}, {len(v)} vertices, {len(f)} faces; {SIZE}x{SIZE}; camera `default_views(v, 1, {SIZE}, {SIZE})[0]`.",
            f"GL: {gl} (moderngl {moderngl.__version__}, EGL). Load average at the end: {load:.1f} on {os.cpu_count()} CPUs.",
            "Ours re-uploads the vertices and recomputes normals every frame, alternating between two poses "
            "(a posed hand); the hand is closed, so ours culls back faces, as pyrender does with its default "
            "single-sided material; the ceiling is timed both culling (like for like) and drawing both sides. "
            "`out=` passes the previous frame's RenderResult to be overwritten (the animation-loop form), "
            "`new arrays` lets the Renderer allocate the outputs (the default call: new arrays every frame). "
            f"fps = 1 / best wall time per frame over {REPEAT} interleaved rounds (each contender timed in every "
            "round, so all see the same load on a shared machine); cpu_ms_per_frame = best process CPU time "
            "per frame (all threads, the software rasterizer's workers included), the steadier measure under load. "
            "Setup (context, shaders, first frame; ours includes loading numba and its cached normals "
            "kernel) is excluded: "
            + ", ".join(f"{k}: {x:.3f} s" for k, x in extra["setup_s"].items())
            + ".",
            notes_peer,
            "",
            "Targets:",
            *[f"- {x}" for x in targets],
        ]
    )
    path = write_results("render", rows, title="Headless rendering at 512x512: frames/s", notes=notes, extra=extra)
    print((path.with_suffix(".md")).read_text())


if __name__ == "__main__":
    main()
