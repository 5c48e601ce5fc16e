// Browser side of the jaxhand pose editor (built into ../static/app.js by ../build.sh).
//
// The server owns the model and the session; this page sends one JSON message per user action
// and draws the float32 vertices it streams back (faces come once). Drawing is on demand: a
// frame is rendered when a mesh arrives or the camera moves. Everything is served from the
// same loopback origin; nothing is fetched from anywhere else. The page's URL carries the
// launch token (?token=...) that the websocket must present.

import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";

const DEG = Math.PI / 180;
const $ = (id) => document.getElementById(id);

// ------------------------------------------------------------------ test and benchmark hook

const hook = {
  ready: false, // true once init, faces and the first frame have arrived
  header: null, // the last frame's JSON header
  vertices: null, // the last frame's vertices (Float32Array, V*3)
  frames: 0, // frames drawn
  latencies: [], // ms from a user input to the frame that answered it being drawn
  errors: [],
  notices: [],
  exports: [],
  playing: false,
  playTimes: [], // view_time of each frame drawn while playing
  send: (msg) => send(msg),
  lastSeq: () => seq, // the seq of the last message sent (frames answer with ack >= seq)
  canvasStats: () => canvasStats(),
  syncTiming: true, // finish drawing (read one pixel back) before a latency is taken
  stageMs: [], // per frame: [decode+upload, draw] in ms
};
window.__jaxhandGui = hook;

// ------------------------------------------------------------------ messages on the page

function say(level, text) {
  const box = $("messages");
  const line = document.createElement("div");
  line.className = level;
  line.textContent = `${new Date().toLocaleTimeString()}  ${level === "error" ? "error: " : ""}${text}`;
  box.prepend(line);
  while (box.childElementCount > 50) box.lastChild.remove();
  if (level === "error") {
    hook.errors.push(text);
    console.warn("jaxhand gui:", text);
  } else if (level === "warning") {
    hook.notices.push(text);
  }
}

// ------------------------------------------------------------------ 3-D view

const canvas = $("view");
// No MSAA and no preserved drawing buffer: with software WebGL they cost more than the rest of a
// frame together. Exports and the test hook draw and read back in the same task instead.
const renderer = new THREE.WebGLRenderer({ canvas, antialias: false, preserveDrawingBuffer: false });
renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
renderer.setClearColor(0xffffff, 1);
const scene = new THREE.Scene();
const camera = new THREE.PerspectiveCamera(40, 1, 0.005, 20);
const controls = new OrbitControls(camera, canvas);
controls.enableDamping = false;
controls.enableZoom = true;
scene.add(new THREE.HemisphereLight(0xffffff, 0x8a7a70, 1.6));
const key = new THREE.DirectionalLight(0xffffff, 1.6);
camera.add(key);
key.position.set(-0.5, 1, 0.8);
scene.add(camera);

const geometry = new THREE.BufferGeometry();
const skin = new THREE.MeshLambertMaterial({ color: 0xe3ad8f, side: THREE.DoubleSide });
const mesh = new THREE.Mesh(geometry, skin);
const wire = new THREE.Mesh(
  geometry,
  new THREE.MeshBasicMaterial({ color: 0x333333, wireframe: true, transparent: true, opacity: 0.35 }),
);
wire.visible = false;
mesh.frustumCulled = false;
wire.frustumCulled = false;
scene.add(mesh, wire);

const boneGeometry = new THREE.BufferGeometry();
const bones = new THREE.LineSegments(boneGeometry, new THREE.LineBasicMaterial({ color: 0x1030a0, depthTest: false }));
const jointGeometry = new THREE.BufferGeometry();
const joints = new THREE.Points(jointGeometry, new THREE.PointsMaterial({ color: 0xd02020, size: 6, sizeAttenuation: false, depthTest: false }));
bones.renderOrder = joints.renderOrder = 10;
bones.visible = joints.visible = false;
bones.frustumCulled = joints.frustumCulled = false;
scene.add(bones, joints);

let init = null;
let boneIndex = null;
let defaultCamera = null;

function resize() {
  const w = canvas.clientWidth || 640;
  const h = canvas.clientHeight || 480;
  if (canvas.width !== Math.floor(w * renderer.getPixelRatio()) || canvas.height !== Math.floor(h * renderer.getPixelRatio())) {
    renderer.setSize(w, h, false);
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
  }
}

function draw() {
  resize();
  renderer.render(scene, camera);
}

let drawQueued = false;
function requestDraw() {
  if (drawQueued) return;
  drawQueued = true;
  requestAnimationFrame(() => {
    drawQueued = false;
    draw();
  });
}
controls.addEventListener("change", requestDraw);
controls.addEventListener("end", () => send({ type: "camera", camera: cameraState() }));
window.addEventListener("resize", requestDraw);

function cameraState() {
  return {
    position: camera.position.toArray(),
    target: controls.target.toArray(),
    up: camera.up.toArray(),
    fov: camera.fov,
  };
}

function setCamera(c) {
  camera.up.fromArray(c.up);
  camera.position.fromArray(c.position);
  controls.target.fromArray(c.target);
  camera.fov = c.fov;
  camera.updateProjectionMatrix();
  controls.update();
  requestDraw();
}

function canvasStats() {
  // Distinct colours and non-background pixels of the drawn canvas (for the "not blank" test).
  draw();
  const gl = renderer.getContext();
  const w = gl.drawingBufferWidth;
  const h = gl.drawingBufferHeight;
  const px = new Uint8Array(w * h * 4);
  gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
  let nonWhite = 0;
  const colours = new Set();
  for (let i = 0; i < px.length; i += 4) {
    if (px[i] < 250 || px[i + 1] < 250 || px[i + 2] < 250) nonWhite++;
    if (i % 64 === 0) colours.add((px[i] << 16) | (px[i + 1] << 8) | px[i + 2]);
  }
  return { width: w, height: h, nonWhite, fraction: nonWhite / (w * h), colours: colours.size };
}

// ------------------------------------------------------------------ socket

let ws = null;
let seq = 0;
let opened = false;
const TOKEN = new URLSearchParams(location.search).get("token") || "";
const pending = new Map(); // seq -> performance.now() of the input that sent it

function send(msg, { timed = false } = {}) {
  if (!ws || ws.readyState !== WebSocket.OPEN) {
    say("error", "not connected to the server");
    return -1;
  }
  msg.seq = ++seq;
  if (timed) pending.set(msg.seq, performance.now());
  ws.send(JSON.stringify(msg));
  return msg.seq;
}

function connect() {
  if (!TOKEN) {
    $("status").textContent = "no token";
    $("status").className = "status bad";
    say("error", "open the link that `jaxhand gui` printed: it ends with ?token=... (a new one at each launch)");
    return;
  }
  ws = new WebSocket(`ws://${location.host}/ws?token=${encodeURIComponent(TOKEN)}`);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => {
    opened = true;
    $("status").textContent = "connected";
    $("status").className = "status ok";
  };
  ws.onclose = (ev) => {
    $("status").textContent = "disconnected (reload to reconnect)";
    $("status").className = "status bad";
    if (!opened) say("error", "the server refused the connection: open the link that `jaxhand gui` printed (its token changes at each launch)");
    else say("error", `connection to the server closed${ev.reason ? `: ${ev.reason}` : ""}`);
  };
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") onText(JSON.parse(ev.data));
    else onBinary(ev.data);
  };
}

function unpack(buf) {
  const n = new DataView(buf).getUint32(0, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  const start = 4 + n + ((4 - ((4 + n) % 4)) % 4);
  return [header, start];
}

function onText(msg) {
  switch (msg.type) {
    case "init":
      init = msg;
      buildPanel();
      defaultCamera = msg.camera;
      setCamera(msg.camera);
      break;
    case "error":
      say("error", msg.message);
      if (msg.seq != null) pending.delete(msg.seq);
      if (exportWaiting.has(msg.seq)) exportDone(msg.seq, null);
      break;
    case "notice":
      say(msg.level || "info", msg.message);
      break;
    case "ack":
      for (const s of [...pending.keys()]) if (s <= msg.ack) pending.delete(s);
      break;
    case "export":
      exportDone(msg.seq, msg);
      break;
    default:
      say("error", `unknown message from the server: ${msg.type}`);
  }
}

const onePixel = new Uint8Array(4);

function onBinary(buf) {
  const t0 = performance.now();
  const [header, start] = unpack(buf);
  if (header.type === "faces") {
    geometry.setIndex(new THREE.BufferAttribute(new Uint32Array(buf, start, header.count * 3), 1));
    return;
  }
  if (header.type !== "frame") return;
  const V = header.num_vertices;
  const vertices = new Float32Array(buf, start, V * 3);
  const normals = new Float32Array(buf, start + V * 12, V * 3);
  const keypoints = new Float32Array(buf, start + V * 24, 25 * 3);
  let pos = geometry.getAttribute("position");
  if (!pos || pos.count !== V) {
    geometry.setAttribute("position", new THREE.BufferAttribute(new Float32Array(V * 3), 3).setUsage(THREE.DynamicDrawUsage));
    geometry.setAttribute("normal", new THREE.BufferAttribute(new Float32Array(V * 3), 3).setUsage(THREE.DynamicDrawUsage));
    pos = geometry.getAttribute("position");
  }
  pos.array.set(vertices);
  pos.needsUpdate = true;
  const nrm = geometry.getAttribute("normal");
  nrm.array.set(normals);
  nrm.needsUpdate = true;
  updateSkeleton(keypoints);
  const t1 = performance.now();
  draw();
  if (hook.syncTiming) {
    const gl = renderer.getContext();
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, onePixel);
  }
  const now = performance.now();
  hook.stageMs.push([t1 - t0, now - t1]);
  if (hook.stageMs.length > 1000) hook.stageMs.splice(0, 500);
  if (header.ack != null) {
    for (const [s, t0] of [...pending.entries()]) {
      if (s <= header.ack) {
        hook.latencies.push(now - t0);
        pending.delete(s);
      }
    }
  }
  hook.header = header;
  hook.vertices = pos.array;
  hook.frames++;
  if (hook.playing && header.view_time != null) hook.playTimes.push(header.view_time);
  if (header.camera && applyCameraNext) setCamera(header.camera);
  applyCameraNext = false;
  updatePanel(header);
  hook.ready = true;
  if (playState) playStep();
}

function updateSkeleton(kp) {
  if (!boneIndex) {
    boneIndex = new THREE.BufferAttribute(new Uint16Array(init.bones.flat()), 1);
    boneGeometry.setIndex(boneIndex);
    boneGeometry.setAttribute("position", new THREE.BufferAttribute(new Float32Array(75), 3));
    jointGeometry.setAttribute("position", new THREE.BufferAttribute(new Float32Array(75), 3));
  }
  for (const g of [boneGeometry, jointGeometry]) {
    const a = g.getAttribute("position");
    a.array.set(kp);
    a.needsUpdate = true;
  }
}

// ------------------------------------------------------------------ sliders

const rows = {}; // name -> {row, pin, range, number, shown, band}
let mode = "pin";
let gesture = null; // id shared by all moves of one drag (one undo step)
let gestureCount = 0;
let dragging = null;

function rangeOf(name) {
  if (mode === "drive") return [init.tau_range[0], init.tau_range[1], 0.01];
  const d = init.dofs.find((x) => x.name === name);
  return [d.lower / DEG, d.upper / DEG, 0.1];
}

function buildPanel() {
  const box = $("sliders");
  box.textContent = "";
  for (const group of init.groups) {
    const fs = document.createElement("fieldset");
    const lg = document.createElement("legend");
    lg.textContent = group.label;
    fs.append(lg);
    for (const name of group.dofs) {
      const d = init.dofs.find((x) => x.name === name);
      const row = document.createElement("div");
      row.className = "dof free";
      row.title = `${d.label} (${name})`;
      const pin = document.createElement("input");
      pin.type = "checkbox";
      pin.dataset.pin = name;
      pin.title = "pinned (known); unpinned angles follow from the model";
      const label = document.createElement("span");
      label.className = "name";
      label.textContent = name;
      const range = document.createElement("input");
      range.type = "range";
      range.dataset.dof = name;
      const number = document.createElement("input");
      number.type = "number";
      number.dataset.num = name;
      const shown = document.createElement("span");
      shown.className = "shown";
      // The uncertainty cue: a faint band over the slider, ±2 standard deviations of a free
      // angle given the pinned ones (the model's Gaussian prior; hidden when pinned).
      const slider = document.createElement("span");
      slider.className = "slider";
      const band = document.createElement("span");
      band.className = "band";
      band.dataset.band = name;
      band.hidden = true;
      slider.append(range, band);
      row.append(pin, label, slider, number, shown);
      fs.append(row);
      rows[name] = { row, pin, range, number, shown, band };
      pin.addEventListener("change", () => send({ type: "pin", name, pinned: pin.checked }, { timed: true }));
      range.addEventListener("pointerdown", () => {
        gesture = `g${++gestureCount}`;
        dragging = name;
      });
      range.addEventListener("input", () => {
        if (gesture === null) gesture = `g${++gestureCount}`;
        dragging = name;
        number.value = range.value;
        sendValue(name, parseFloat(range.value), gesture);
      });
      range.addEventListener("change", () => {
        gesture = null;
        dragging = null;
      });
      number.addEventListener("change", () => {
        const v = parseFloat(number.value);
        if (!Number.isFinite(v)) {
          say("error", `${name}: "${number.value}" is not a number`);
          return;
        }
        sendValue(name, v, null);
      });
    }
    box.append(fs);
  }
  const presets = $("presets");
  presets.textContent = "presets:";
  for (const p of init.presets) {
    const b = document.createElement("button");
    b.textContent = p;
    b.dataset.preset = p;
    b.addEventListener("click", () => send({ type: "preset", name: p }, { timed: true }));
    presets.append(b);
  }
  setMode("pin");
}

function sendValue(name, v, g) {
  const value = mode === "drive" ? v : v * DEG;
  const msg = { type: "set", name, value };
  if (g !== null) msg.gesture = g;
  send(msg, { timed: true });
}

function setMode(m) {
  mode = m;
  for (const r of document.querySelectorAll("input[name=mode]")) r.checked = r.value === m;
  for (const [name, r] of Object.entries(rows)) {
    const [lo, hi, step] = rangeOf(name);
    r.range.min = r.number.min = lo;
    r.range.max = r.number.max = hi;
    r.range.step = r.number.step = step;
    r.pin.disabled = m === "drive";
  }
  $("mode-hint").textContent =
    m === "drive"
      ? "Sliders set direct inputs τ̂ [N·m]; the hand takes its natural posture (right column: angle in degrees)."
      : "Sliders set angles [deg]. Moving a slider pins it; unpinned angles follow from the model.";
}

function drawBand(band, dof, sd, theta) {
  if (!(sd > 0)) {
    band.hidden = true;
    return;
  }
  const span = dof.upper - dof.lower;
  const a = Math.max(dof.lower, theta - 2 * sd);
  const b = Math.min(dof.upper, theta + 2 * sd);
  band.hidden = false;
  // the thumb's centre travels over the slider's width less one thumb (about 16 px)
  band.style.left = `calc(8px + (100% - 16px) * ${(a - dof.lower) / span})`;
  band.style.width = `calc((100% - 16px) * ${Math.max(b - a, 0) / span})`;
  band.dataset.std = sd;
  band.title = `free: ±2σ = ±${fmt((2 * sd) / DEG, 1)}° given the pinned angles (the model's prior)`;
}

function fmt(x, digits) {
  return Number(x).toFixed(digits);
}

function updatePanel(h) {
  if (h.mode !== mode) setMode(h.mode);
  for (let i = 0; i < init.dofs.length; i++) {
    const name = init.dofs[i].name;
    const r = rows[name];
    const pinned = (h.shown_pinned || h.pinned)[i];
    r.pin.checked = pinned;
    r.row.classList.toggle("free", h.mode === "pin" && !pinned);
    const v = h.mode === "drive" ? h.tau[i] : h.theta[i] / DEG;
    if (dragging !== name) {
      r.range.value = v;
      if (document.activeElement !== r.number) r.number.value = fmt(v, h.mode === "drive" ? 2 : 1);
    }
    r.shown.textContent = `${fmt(h.theta[i] / DEG, 1)}°`;
    drawBand(r.band, init.dofs[i], h.mode === "pin" && !pinned && h.std ? h.std[i] : 0, h.theta[i]);
  }
  $("undo").disabled = !h.can_undo;
  $("redo").disabled = !h.can_redo;
  keys = h.keys;
  duration = h.duration;
  drawTimeline(h);
}

// ------------------------------------------------------------------ keyframes

let keys = [];
let duration = 0;
let selected = -1;
let playState = null; // {start, t0, waiting}
let scrubTime = 0;

function drawTimeline(h) {
  const track = $("track");
  const span = Math.max(duration, 1);
  track.textContent = "";
  if (selected >= keys.length) selected = keys.length - 1;
  keys.forEach((k, i) => {
    const m = document.createElement("div");
    m.className = "key" + (i === selected ? " selected" : "");
    m.style.left = `${(100 * k.time) / span}%`;
    m.title = `key ${i} at ${k.time.toFixed(2)} s: ${Object.keys(k.angles).length} pinned angles`;
    m.dataset.key = i;
    m.addEventListener("pointerdown", (ev) => startKeyDrag(ev, i));
    track.append(m);
  });
  const scrub = $("scrub");
  scrub.max = span;
  if (h.view_time != null) {
    scrubTime = h.view_time;
    scrub.value = h.view_time;
  }
  $("time-label").textContent = `t = ${scrubTime.toFixed(2)} s / ${duration.toFixed(2)} s` + (h.view_time != null ? " (animation)" : "");
  if (selected >= 0 && document.activeElement !== $("key-time")) $("key-time").value = keys[selected].time;
  $("key-replace").disabled = $("key-delete").disabled = selected < 0;
}

function startKeyDrag(ev, i) {
  ev.preventDefault();
  selected = i;
  const track = $("track");
  const rect = track.getBoundingClientRect();
  const span = Math.max(duration, 1);
  const marker = ev.target;
  let t = keys[i].time;
  let moved = false;
  const move = (e) => {
    t = Math.max(0, Math.round((((e.clientX - rect.left) / rect.width) * span) * 20) / 20);
    marker.style.left = `${(100 * t) / span}%`;
    moved = true;
  };
  const up = () => {
    window.removeEventListener("pointermove", move);
    window.removeEventListener("pointerup", up);
    if (moved && Math.abs(t - keys[i].time) > 1e-9) send({ type: "key_move", index: i, time: t });
    else drawTimeline(hook.header);
  };
  window.addEventListener("pointermove", move);
  window.addEventListener("pointerup", up);
}

function keyTime() {
  const v = $("key-time").value;
  return v === "" ? undefined : parseFloat(v);
}

$("key-add").addEventListener("click", () => {
  const msg = { type: "key_add" };
  const h = hook.header;
  if (h && h.view_time != null && !keys.some((k) => Math.abs(k.time - h.view_time) < 1e-9)) msg.time = h.view_time;
  selected = -1;
  send(msg, { timed: true });
});
$("key-replace").addEventListener("click", () => selected >= 0 && send({ type: "key_replace", index: selected }, { timed: true }));
$("key-delete").addEventListener("click", () => {
  if (selected < 0) return;
  send({ type: "key_delete", index: selected }, { timed: true });
  selected = -1;
});
$("key-time").addEventListener("change", () => {
  const t = keyTime();
  if (selected >= 0 && t !== undefined) send({ type: "key_move", index: selected, time: t }, { timed: true });
});
$("scrub").addEventListener("input", () => {
  scrubTime = parseFloat($("scrub").value);
  send({ type: "scrub", time: scrubTime }, { timed: true });
});
$("fps").addEventListener("change", () => send({ type: "fps", fps: parseFloat($("fps").value) }));

function play() {
  if (!keys.length) {
    say("error", "no keyframes to play: add keys first");
    return;
  }
  const from = scrubTime >= duration ? 0 : scrubTime;
  playState = { start: performance.now(), t0: from, waiting: false, last: false };
  hook.playing = true;
  hook.playTimes = [];
  $("play").textContent = "■ stop";
  playState.waiting = true;
  send({ type: "scrub", time: from });
}

function stop() {
  playState = null;
  hook.playing = false;
  $("play").textContent = "▶ play";
}

function playStep() {
  // Called when a frame arrives: request the next one (one frame in flight at a time).
  if (playState.last) {
    stop();
    return;
  }
  let t = playState.t0 + (performance.now() - playState.start) / 1000;
  if (t >= duration) {
    if ($("loop").checked && duration > 0) {
      t = t % duration;
    } else {
      t = duration;
      playState.last = true;
    }
  }
  send({ type: "scrub", time: t });
}
$("play").addEventListener("click", () => (playState ? stop() : play()));

// ------------------------------------------------------------------ other controls

for (const r of document.querySelectorAll("input[name=mode]")) {
  r.addEventListener("change", () => r.checked && send({ type: "mode", mode: r.value }, { timed: true }));
}
$("undo").addEventListener("click", () => send({ type: "undo" }, { timed: true }));
$("redo").addEventListener("click", () => send({ type: "redo" }, { timed: true }));
$("reset").addEventListener("click", () => send({ type: "reset" }, { timed: true }));
$("pin-all").addEventListener("click", () => send({ type: "pin", names: init.dofs.map((d) => d.name), pinned: true }));
$("free-all").addEventListener("click", () => send({ type: "pin", names: init.dofs.map((d) => d.name), pinned: false }));
$("show-skeleton").addEventListener("change", (e) => {
  bones.visible = joints.visible = e.target.checked;
  requestDraw();
});
$("show-wireframe").addEventListener("change", (e) => {
  wire.visible = e.target.checked;
  requestDraw();
});
$("reset-view").addEventListener("click", () => defaultCamera && setCamera(defaultCamera));
window.addEventListener("keydown", (e) => {
  if (!(e.ctrlKey || e.metaKey) || e.target.type === "number") return;
  if (e.key === "z" || e.key === "Z") {
    e.preventDefault();
    send({ type: e.shiftKey ? "redo" : "undo" }, { timed: true });
  } else if (e.key === "y") {
    e.preventDefault();
    send({ type: "redo" }, { timed: true });
  }
});

// ------------------------------------------------------------------ export and sessions

const exportWaiting = new Map(); // seq -> format
let applyCameraNext = false;

function download(href, filename) {
  const a = document.createElement("a");
  a.href = href;
  a.download = filename;
  document.body.append(a);
  a.click();
  a.remove();
}

function exportDone(s, msg) {
  const fmt = exportWaiting.get(s);
  exportWaiting.delete(s);
  const btn = fmt && $(`export-${fmt}`);
  if (btn) btn.disabled = false;
  if (!msg) return;
  hook.exports.push(msg);
  say("info", `exported ${msg.filename} (${msg.bytes} bytes${msg.frames ? `, ${msg.frames} frames` : ""})`);
  download(msg.url, msg.filename);
}

function requestExport(format) {
  const w = Math.min(1024, Math.max(16, Math.round(canvas.clientWidth / 2) * 2 || 480));
  const h = Math.min(1024, Math.max(16, Math.round(canvas.clientHeight / 2) * 2 || 480));
  const scale = Math.min(1, 640 / Math.max(w, h));
  const msg = { type: "export", format, camera: cameraState(), width: 2 * Math.round((w * scale) / 2), height: 2 * Math.round((h * scale) / 2) };
  if (format === "gif" || format === "mp4") msg.fps = parseFloat($("fps").value) || 24;
  const s = send(msg);
  if (s > 0) {
    exportWaiting.set(s, format);
    $(`export-${format}`).disabled = true;
    say("info", `exporting ${format}…`);
  }
}
for (const f of ["gif", "mp4", "obj", "glb", "session"]) $(`export-${f}`).addEventListener("click", () => requestExport(f));

$("export-png").addEventListener("click", () => {
  draw();
  canvas.toBlob((blob) => {
    const url = URL.createObjectURL(blob);
    download(url, "hand.png");
    setTimeout(() => URL.revokeObjectURL(url), 10000);
    hook.exports.push({ format: "png", filename: "hand.png", bytes: blob.size });
  }, "image/png");
});

$("load-session").addEventListener("change", (e) => {
  const file = e.target.files[0];
  if (!file) return;
  const limit = init && init.limits ? init.limits.message_bytes - 4096 : Infinity;
  if (file.size > limit) {
    say("error", `${file.name} is ${file.size} bytes; session files are at most ${limit} bytes`);
    e.target.value = "";
    return;
  }
  file.text().then((text) => {
    let data;
    try {
      data = JSON.parse(text);
    } catch (err) {
      say("error", `${file.name} is not a JSON session file: ${err.message}`);
      return;
    }
    applyCameraNext = true;
    send({ type: "load_session", session: data }, { timed: true });
    e.target.value = "";
  });
});

connect();
