// The prior server's page: prompt + constraints → POST /v1/samples → the G1 moving in 3D.
// Facts (keypoint names, skeleton tree, frame rate, limits) come from the server in
// #dreamctl-config, which renders them from protos; the robot's tree and meshes come from
// GET /v1/robot (robot.js); nothing here restates them.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { CSS2DObject, CSS2DRenderer } from "three/addons/renderers/CSS2DRenderer.js";
import { loadRobot } from "./robot.js";

const CONFIG = JSON.parse(document.getElementById("dreamctl-config").textContent);
const $ = (id) => document.getElementById(id);
const state = { result: null, frame: 0, playing: true, frames: 0, last: 0, robot: null };

// ---------------------------------------------------------------- frames
// Robot start frame is z up (x forward, y left); three.js is y up: (x, y, z) → (x, z, −y).
const toThree = ([x, y, z]) => new THREE.Vector3(x, z, -y);

// ---------------------------------------------------------------- form
function keypointSelect(value) {
  const sel = document.createElement("select");
  for (const name of CONFIG.keypoints) sel.add(new Option(name, name, false, name === value));
  return sel;
}

function numberInput(value, step) {
  const inp = document.createElement("input");
  inp.type = "number";
  inp.step = step;
  inp.value = value;
  return inp;
}

function addConstraint(c = { keypoint: "right_wrist", frame: 60, xyz: [0.5, -0.05, 1.0] }) {
  const tr = document.createElement("tr");
  const cells = [keypointSelect(c.keypoint), numberInput(c.frame, 1), ...c.xyz.map((v) => numberInput(v, 0.01))];
  for (const el of cells) tr.insertCell().append(el);
  const del = document.createElement("button");
  del.type = "button";
  del.textContent = "×";
  del.onclick = () => tr.remove();
  tr.insertCell().append(del);
  $("constraints").tBodies[0].append(tr);
}

function readConstraints() {
  return [...$("constraints").tBodies[0].rows].map((tr) => {
    const [kp, frame, x, y, z] = [...tr.querySelectorAll("select, input")].map((el) => el.value);
    return { keypoint: kp, frames: [Number(frame)], xyz: [Number(x), Number(y), Number(z)] };
  });
}

function setStatus(text, isError = false) {
  $("status").textContent = text;
  $("status").className = isError ? "error" : "";
}

async function getJSON(url) {
  // a server with DREAMCTL_API_READ_TOKEN wants a token on reads of its artifacts (/v1/models)
  const r = await fetch(url, $("token").value ? { headers: { Authorization: `Bearer ${$("token").value}` } } : {});
  if (r.status === 401) throw new Error(`${url}: this server wants its API token (enter it above)`);
  if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
  return r.json();
}

async function loadLists() {
  const [models, tasks] = await Promise.all([getJSON("/v1/models"), getJSON("/v1/tasks")]);
  $("model").length = 0;
  $("task").length = 1; // keep "(free prompt)"
  for (const m of models.models) $("model").add(new Option(m.id + (m.default ? " (default)" : ""), m.id, m.default, m.default));
  state.tasks = Object.fromEntries(tasks.tasks.map((t) => [t.name, t]));
  for (const t of tasks.tasks) $("task").add(new Option(t.name, t.name));
  $("task").onchange = () => {
    const t = state.tasks[$("task").value];
    if (!t) return;
    $("text").value = t.text;
    $("length").value = (t.num_frames / CONFIG.fps).toFixed(1);
  };
}

function errorMessage(body, status) {
  const e = body && body.error;
  return e ? `${e.field ? e.field + ": " : ""}${e.message}` : `HTTP ${status}`;
}

async function sample() {
  const body = {
    text: $("text").value,
    length_s: Number($("length").value),
    num_samples: Number($("num").value),
    guidance: $("guidance").value,
    constraints: readConstraints(),
    filters: [{ name: "root_height" }, { name: "foot_slip" }, { name: "joint_limits" }],
    return: ["trajectory", "keypoints"],
  };
  if ($("model").value) body.model = $("model").value;
  const headers = { "Content-Type": "application/json" };
  if ($("token").value) headers.Authorization = `Bearer ${$("token").value}`;
  setStatus("sampling…");
  document.body.dataset.state = "sampling";
  $("sample").disabled = true;
  try {
    const r = await fetch("/v1/samples", { method: "POST", headers, body: JSON.stringify(body) });
    const data = await r.json().catch(() => null);
    if (!r.ok) throw new Error(errorMessage(data, r.status));
    showResult(data, body.constraints);
  } catch (err) {
    setStatus(String(err.message || err), true);
    document.body.dataset.state = "error";
  } finally {
    $("sample").disabled = false;
  }
}

function showResult(data, constraints) {
  const s = data.samples[0];
  state.result = { data, sample: s, constraints };
  const list = $("verdicts");
  list.replaceChildren();
  const item = (text, ok) => {
    const li = document.createElement("li");
    li.textContent = text;
    if (ok !== undefined) li.className = ok ? "pass" : "fail";
    list.append(li);
  };
  const cm = (m) => `${(m * 100).toFixed(1)} cm`;
  if (robotMeasured(s)) {
    if (s.constraint_error_m != null) item(`constraint error ${cm(s.constraint_error_m)} (robot, after F_post)`);
    item(`constraint error ${cm(s.decoded_constraint_error_m)} (decoded keypoints)`);
  } else {
    item(`constraint error ${cm(s.constraint_error_m)} (decoded keypoints)`);
  }
  if (s.f_post_error_m != null) item(`F_post tracking error ${(s.f_post_error_m * 100).toFixed(1)} cm`);
  for (const f of s.filters) item(`${f.name}: ${f.reason}`, f.passed);
  item(`sampled in ${data.timings.total_s.toFixed(2)} s (${data.timings.batch_samples} samples in the pass)`);
  showMotion(s, constraints);
  $("download").disabled = !s.trajectory;
  setStatus(`${data.samples.length} sample(s), ${data.num_frames} frames, model ${data.model}`);
  document.body.dataset.state = "rendered";
  document.body.dataset.frames = String(state.frames);
}

function download() {
  const s = state.result && state.result.sample;
  if (!s || !s.trajectory) return;
  const blob = new Blob([JSON.stringify(s.trajectory)], { type: "application/json" });
  const a = document.createElement("a");
  a.href = URL.createObjectURL(blob);
  a.download = "trajectory.json";
  a.click();
  URL.revokeObjectURL(a.href);
}

// ---------------------------------------------------------------- 3D
const scene = new THREE.Scene();
scene.background = new THREE.Color(0xf0f2f5);
const camera = new THREE.PerspectiveCamera(45, 1, 0.01, 100);
camera.position.set(2.2, 1.6, 2.6);
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
$("canvas").append(renderer.domElement);
const labels = new CSS2DRenderer();
labels.domElement.className = "labels";
$("canvas").append(labels.domElement);
const controls = new OrbitControls(camera, renderer.domElement);
controls.target.set(0, 0.7, 0);
scene.add(new THREE.HemisphereLight(0xffffff, 0x8899aa, 2.5));
const sun = new THREE.DirectionalLight(0xffffff, 1.5);
sun.position.set(2, 4, 3);
scene.add(sun);
scene.add(new THREE.GridHelper(6, 24, 0x99a0aa, 0xd0d4da));
scene.add(new THREE.AxesHelper(0.3));

const jointMat = new THREE.MeshStandardMaterial({ color: 0x2f6fd0 });
const targetMat = new THREE.MeshStandardMaterial({ color: 0xd03030 });
const joints = CONFIG.keypoints.map(() => {
  const m = new THREE.Mesh(new THREE.SphereGeometry(0.025, 12, 8), jointMat);
  m.visible = false;
  scene.add(m);
  return m;
});
const bonePairs = CONFIG.parents.map((p, k) => [p, k]).filter(([p]) => p >= 0);
const boneGeom = new THREE.BufferGeometry();
boneGeom.setAttribute("position", new THREE.Float32BufferAttribute(new Float32Array(bonePairs.length * 6), 3));
const bones = new THREE.LineSegments(boneGeom, new THREE.LineBasicMaterial({ color: 0x1d2330 }));
scene.add(bones);
let targets = [];

// A server that measures constraint errors on the robot (FK of the F_post trajectory) sends them as
// constraint_error_m / constraint_errors[i].mean_m (null without a trajectory) and the decoded
// keypoints' as decoded_constraint_error_m / decoded_mean_m; an older one sends only the decoded
// errors, as constraint_error_m / mean_m.
const robotMeasured = (sample) => "decoded_constraint_error_m" in sample;

// Constraint i's robot-measured error when the response carries one, else its decoded error.
function constraintError(sample, i) {
  const e = (sample.constraint_errors || []).find((c) => c.index === i);
  if (!e) return null;
  if (!robotMeasured(sample)) return { m: e.mean_m, source: "decoded" };
  if (e.mean_m != null) return { m: e.mean_m, source: "robot" };
  return { m: e.decoded_mean_m, source: "decoded" };
}

function targetLabel(c, err) {
  const div = document.createElement("div");
  div.className = "target-label";
  div.textContent = err ? `${c.keypoint} ${(err.m * 100).toFixed(1)} cm (${err.source})` : c.keypoint;
  return new CSS2DObject(div);
}

function showMotion(sample, constraints) {
  for (const t of targets) {
    t.traverse((o) => o.element && o.element.remove());
    scene.remove(t);
  }
  targets = constraints.map((c, i) => {
    const m = new THREE.Mesh(new THREE.SphereGeometry(0.04, 16, 10), targetMat);
    m.name = `target ${i}`;
    m.position.copy(toThree(c.xyz));
    const label = targetLabel(c, constraintError(sample, i));
    label.position.set(0, 0.07, 0);
    m.add(label);
    scene.add(m);
    return m;
  });
  const traj = sample.trajectory;
  state.frames = traj ? traj.joint_pos.length : sample.keypoints.length;
  state.frame = 0;
  $("timeline").max = String(state.frames - 1);
  applyVisibility();
  pose(0);
}

function applyVisibility() {
  const s = state.result && state.result.sample;
  const showKeypoints = Boolean(s && s.keypoints && $("show-keypoints").checked);
  joints.forEach((j) => (j.visible = showKeypoints));
  bones.visible = showKeypoints;
  for (const t of targets) {
    t.visible = $("show-targets").checked;
    t.traverse((o) => o.element && (o.element.style.display = t.visible ? "" : "none"));
  }
  if (state.robot) state.robot.world.visible = Boolean(s && s.trajectory && $("show-robot").checked);
}

function pose(f) {
  const s = state.result.sample;
  if (s.keypoints) {
    const kp = s.keypoints[Math.min(f, s.keypoints.length - 1)];
    kp.forEach((p, k) => joints[k].position.copy(toThree(p)));
    const arr = boneGeom.attributes.position.array;
    bonePairs.forEach(([p, k], i) => {
      const a = toThree(kp[p]);
      const b = toThree(kp[k]);
      arr.set([a.x, a.y, a.z, b.x, b.y, b.z], i * 6);
    });
    boneGeom.attributes.position.needsUpdate = true;
  }
  if (state.robot && s.trajectory) {
    const t = s.trajectory;
    state.robot.setPose(t.root_pos[f], t.root_quat[f], t.joint_pos[f]);
  }
  $("timeline").value = String(f);
  $("frame-label").textContent = `frame ${f} (${(f / CONFIG.fps).toFixed(2)} s)`;
}

function resize() {
  const el = $("canvas");
  renderer.setSize(el.clientWidth, el.clientHeight);
  labels.setSize(el.clientWidth, el.clientHeight);
  camera.aspect = el.clientWidth / Math.max(1, el.clientHeight);
  camera.updateProjectionMatrix();
}

function loop(now) {
  requestAnimationFrame(loop);
  if (state.result && state.playing && now - state.last >= 1000 / CONFIG.fps) {
    state.last = now;
    state.frame = (state.frame + 1) % state.frames;
    pose(state.frame);
  }
  render();
}

function render() {
  controls.update();
  renderer.render(scene, camera);
  labels.render(scene, camera);
}

function showFrame(f) {
  state.playing = false;
  $("play").textContent = "play";
  state.frame = f;
  pose(f);
}

// ---------------------------------------------------------------- wiring
$("add-constraint").onclick = () => addConstraint();
$("sample").onclick = sample;
$("download").onclick = download;
$("play").onclick = () => {
  state.playing = !state.playing;
  $("play").textContent = state.playing ? "pause" : "play";
};
$("timeline").oninput = () => {
  if (state.result) showFrame(Number($("timeline").value));
};
for (const id of ["show-robot", "show-keypoints", "show-targets"]) $(id).onchange = applyVisibility;
// For the headless test and the console: the scene, the robot and a synchronous redraw.
window.dreamctl = { state, scene, camera, renderer, render, showFrame, applyVisibility };
window.addEventListener("resize", resize);
addConstraint();
resize();
requestAnimationFrame(loop);
document.body.dataset.robot = "loading";
loadRobot()
  .then((robot) => {
    state.robot = robot;
    robot.world.visible = false;
    scene.add(robot.world);
    document.body.dataset.robotMeshes = String(robot.meshes.length);
    document.body.dataset.robot = "loaded";
    if (state.result) {
      applyVisibility();
      pose(state.frame);
    }
  })
  .catch((err) => {
    document.body.dataset.robot = "error";
    $("robot-status").textContent = `robot model unavailable (${err.message || err}); showing keypoints only`;
    $("show-keypoints").checked = true;
    applyVisibility();
  });
function refreshLists() {
  return loadLists()
    .then(() => {
      document.body.dataset.state = "ready";
      setStatus("ready");
    })
    .catch((err) => {
      document.body.dataset.state = "error";
      setStatus(String(err.message || err), true);
    });
}
$("token").onchange = refreshLists; // a token typed after a 401 loads the lists again
refreshLists();
