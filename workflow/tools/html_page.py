"""The page template of `preview --html` (workflow.tools.html_preview fills the __NAME__ slots)."""
from __future__ import annotations

PAGE_TEMPLATE = r"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>__TITLE__ - Tamaththul3D avatar preview</title>
<style>
  body { background: #202020; color: #ddd; font: 14px sans-serif; margin: 16px; }
  #panels { display: flex; gap: 12px; align-items: flex-start; }
  #video, #view { width: 480px; height: 360px; background: #111; object-fit: contain; }
  .novideo { display: flex; align-items: center; justify-content: center; color: #888; }
  #timeline { width: 972px; margin-top: 10px; }
  #legend span.chip { display: inline-block; width: 12px; height: 12px; margin: 0 4px 0 12px;
                      vertical-align: middle; border-radius: 2px; }
</style>
<script type="importmap">__IMPORT_MAP__</script>
<script type="application/json" id="page-data">__PAGE_DATA__</script>
<script type="text/plain" id="glb">__GLB_BASE64__</script>
</head>
<body>
<h3>__TITLE__</h3>
<div id="panels">__VIDEO__<canvas id="view" width="480" height="360"></canvas></div>
<div><button id="play">play</button> <input id="timeline" type="range" min="0" value="0" step="1"></div>
<div id="legend"><span id="frame"></span>
  <span class="chip" id="left-chip"></span>left hand: <b id="left-source"></b>
  <span class="chip" id="right-chip"></span>right hand: <b id="right-source"></b></div>
<script type="module">
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";

const data = JSON.parse(document.getElementById("page-data").textContent);
const glb = Uint8Array.from(atob(document.getElementById("glb").textContent.trim()), c => c.charCodeAt(0));
const video = document.querySelector("video#video");
const canvas = document.getElementById("view");
const slider = document.getElementById("timeline");
const k = data.intrinsics, near = 0.05, far = 100;
canvas.height = Math.round(canvas.width * k.height / k.width);   // the video's aspect
canvas.style.height = canvas.height + "px";
slider.max = data.frames - 1;
const preview = window.preview = { ready: false, frames: data.frames, frame: 0, error: null };

const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setSize(canvas.width, canvas.height, false);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x111111);
scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 2.0));
const sun = new THREE.DirectionalLight(0xffffff, 2.0);
sun.position.set(1, 2, 1);
scene.add(sun);
// The video's own camera: at the origin of the glTF frame, looking down -z, with the rows' pinhole (off-centre
// principal point included), so the avatar stands where the video shows the signer.
const camera = new THREE.PerspectiveCamera();
camera.projectionMatrix.makePerspective(-near * k.cx / k.fx, near * (k.width - k.cx) / k.fx, near * k.cy / k.fy,
                                        -near * (k.height - k.cy) / k.fy, near, far);
camera.projectionMatrixInverse.copy(camera.projectionMatrix).invert();
let mixer = null, action = null;

function show(i) {
  i = Math.max(0, Math.min(data.frames - 1, i));
  preview.frame = i;
  slider.value = i;
  action.time = data.times[i];
  mixer.update(0);
  renderer.render(scene, camera);
  const left = String(data.left_source[i]), right = String(data.right_source[i]);
  document.getElementById("frame").textContent = `frame ${data.frame_index[i]} (${data.times[i].toFixed(3)} s)`;
  document.getElementById("left-source").textContent = left;
  document.getElementById("right-source").textContent = right;
  document.getElementById("left-chip").style.background = data.colors[left];
  document.getElementById("right-chip").style.background = data.colors[right];
}

function frameAt(t) {  // the last frame whose timestamp is not after t (half a millisecond of slack)
  let lo = 0, hi = data.frames - 1;
  while (lo < hi) { const mid = (lo + hi + 1) >> 1; if (data.times[mid] <= t + 5e-4) lo = mid; else hi = mid - 1; }
  return lo;
}

preview.seekFrame = (i) => new Promise(resolve => {
  if (video) video.currentTime = data.times[Math.max(0, Math.min(data.frames - 1, i))];
  show(i);
  requestAnimationFrame(() => resolve(preview.frame));
});

new GLTFLoader().parse(glb.buffer, "", gltf => {
  scene.add(gltf.scene);
  mixer = new THREE.AnimationMixer(gltf.scene);
  action = mixer.clipAction(gltf.animations[0]);
  action.setLoop(THREE.LoopOnce, 1);
  action.clampWhenFinished = true;
  action.play();
  show(0);
  preview.ready = true;
}, error => { preview.error = String(error); console.error(error); });

slider.addEventListener("input", () => preview.seekFrame(Number(slider.value)));
let playing = false, startWall = 0, startTime = 0;
function tick() {
  if (!playing) return;
  const t = video ? video.currentTime : startTime + (performance.now() - startWall) / 1000;
  show(frameAt(t));
  if (preview.frame >= data.frames - 1 && (!video || video.ended)) { playing = false; return; }
  requestAnimationFrame(tick);
}
document.getElementById("play").addEventListener("click", () => {
  playing = !playing;
  if (!playing) { if (video) video.pause(); return; }
  if (preview.frame >= data.frames - 1) show(0);
  startWall = performance.now(); startTime = data.times[preview.frame];
  if (video) { video.currentTime = startTime; video.play(); }
  requestAnimationFrame(tick);
});
</script>
</body>
</html>
"""
