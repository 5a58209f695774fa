// textmesh4d viewer: loads an animated GLB (one morph target per frame and a weights
// animation, or a skinned mesh with a joint animation: `textmesh4d rig`) and plays it.
// Controls: play/pause, frame slider, orbit, wireframe toggle, bones toggle (skins only),
// and a clip list when the file holds several named animations (one per clip). Playback
// loops; a looping clip's last keyframe is its frame 0 again, so the wrap has no hitch.
// The page is served by `textmesh4d view`; `files.json` names the GLB to open, and
// `?file=NAME` picks another one in the served folder.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";

const ui = {
  view: document.getElementById("view"),
  status: document.getElementById("status"),
  play: document.getElementById("play"),
  frame: document.getElementById("frame"),
  counter: document.getElementById("counter"),
  wireframe: document.getElementById("wireframe"),
  bones: document.getElementById("bones"),
  clip: document.getElementById("clip"),
};

const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
ui.view.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0xd8d8d8);
scene.add(new THREE.HemisphereLight(0xffffff, 0x666666, 1.5));
const camera = new THREE.PerspectiveCamera(40, 1, 0.01, 1000);
const headlight = new THREE.DirectionalLight(0xffffff, 1.5);
headlight.position.set(0.5, 1, 1);
camera.add(headlight);
scene.add(camera);
const controls = new OrbitControls(camera, renderer.domElement);
controls.enableDamping = true;

const state = {
  mixer: null, action: null, frames: 1, fps: 24, playing: false, timer: new THREE.Timer(),
  skinned: false, skeleton: null, clips: [], clip: null, loop: false, meshExtras: {},
};

function resize() {
  const { clientWidth: w, clientHeight: h } = ui.view;
  renderer.setSize(w, h, false);
  camera.aspect = w / Math.max(h, 1);
  camera.updateProjectionMatrix();
}
window.addEventListener("resize", resize);

function currentFrame() {
  if (!state.action) return 0;
  const i = Math.round(state.action.time * state.fps);
  return state.loop ? i % state.frames : Math.min(state.frames - 1, i);
}

function showFrame() {
  const i = currentFrame();
  ui.frame.value = String(i);
  ui.counter.textContent = `frame ${i + 1} / ${state.frames}`;
}

function setPlaying(playing) {
  state.playing = playing && state.action !== null;
  if (state.action) state.action.paused = !state.playing;
  ui.play.textContent = state.playing ? "Pause" : "Play";
}

function setFrame(i) {
  setPlaying(false);
  if (state.action) {
    state.action.time = Math.max(0, Math.min(state.frames - 1, i)) / state.fps;
    state.mixer.update(0); // a paused action is still evaluated at its time
  }
  showFrame();
}

function skinnedBox(root) {
  // a skinned mesh's box at every keyframe of every clip: the bones posed by the mixer
  const box = new THREE.Box3();
  const clips = state.clips.length ? state.clips : [null];
  clips.forEach((clip, index) => {
    const action = clip ? state.mixer.clipAction(clip) : null;
    const { frames, fps } = clip ? clipInfo(clip, index) : state;
    if (action) {
      state.mixer.stopAllAction();
      action.play();
    }
    for (let i = 0; i < frames; i++) {
      if (action) {
        action.time = i / fps;
        state.mixer.update(0);
      }
      root.updateMatrixWorld(true);
      root.traverse((obj) => {
        if (!obj.isSkinnedMesh) return;
        obj.skeleton.update();
        obj.computeBoundingBox(); // applies the bone transforms, in the mesh's space
        box.union(obj.boundingBox.clone().applyMatrix4(obj.matrixWorld));
      });
    }
  });
  if (state.action) {
    state.mixer.stopAllAction();
    state.action.play();
    state.action.time = 0;
    state.mixer.update(0);
  }
  return box;
}

function skinnedPositions() {
  // world positions of the first skinned mesh's vertices as three.js skins them now
  // (for the end-to-end test), with each vertex's _CANONICAL_INDEX
  let mesh = null;
  scene.traverse((obj) => { if (!mesh && obj.isSkinnedMesh) mesh = obj; });
  if (!mesh) return null;
  scene.updateMatrixWorld(true);
  mesh.skeleton.update();
  const { position, _canonical_index: canonical } = mesh.geometry.attributes;
  const p = new THREE.Vector3();
  const out = [];
  for (let v = 0; v < position.count; v++) {
    mesh.getVertexPosition(v, p).applyMatrix4(mesh.matrixWorld);
    out.push([p.x, p.y, p.z]);
  }
  return { positions: out, canonical: canonical ? Array.from(canonical.array) : null };
}

function frameCamera(root) {
  // the bounding box of every frame in world space (three's own box adds up all morph
  // deltas, which overestimates it), so the mesh stays in view while it moves
  const box = state.skinned ? skinnedBox(root) : new THREE.Box3();
  const p = new THREE.Vector3();
  root.updateMatrixWorld(true);
  root.traverse((obj) => {
    if (!obj.isMesh || obj.isSkinnedMesh) return;
    const base = obj.geometry.attributes.position;
    const targets = obj.geometry.morphAttributes.position ?? [];
    const relative = obj.geometry.morphTargetsRelative;
    for (let v = 0; v < base.count; v++) {
      box.expandByPoint(p.fromBufferAttribute(base, v).applyMatrix4(obj.matrixWorld));
      for (const t of targets) {
        p.fromBufferAttribute(t, v);
        if (relative) p.x += base.getX(v), p.y += base.getY(v), p.z += base.getZ(v);
        box.expandByPoint(p.applyMatrix4(obj.matrixWorld));
      }
    }
  });
  const center = box.getCenter(new THREE.Vector3());
  const radius = Math.max(box.getSize(new THREE.Vector3()).length() / 2, 1e-6);
  const distance = (1.2 * radius) / Math.sin(THREE.MathUtils.degToRad(camera.fov / 2));
  camera.position.copy(center).add(new THREE.Vector3(0, 0.35, 1).normalize().multiplyScalar(distance));
  camera.near = distance / 100;
  camera.far = distance * 10;
  camera.updateProjectionMatrix();
  controls.target.copy(center);
  controls.update();
}

function clipInfo(clip, index) {
  // fps, loop and frame count of an animation: its extras (several clips), else the mesh's
  // (one clip), else its key times; a loop's last key repeats frame 0 and is not a frame
  const json = state.gltf.parser.json.animations?.[index] ?? {};
  const ours = json.extras?.textmesh4d ?? (index === 0 ? state.meshExtras : {});
  const keys = Math.max(1, ...clip.tracks.map((t) => t.times.length));
  const loop = Boolean(ours.loop) && keys > 1;
  const frames = loop ? keys - 1 : keys;
  const fps = ours.fps ?? (clip.duration > 0 && keys > 1 ? (keys - 1) / clip.duration : 24);
  return { frames, fps, loop };
}

function selectClip(name) {
  // play the named clip from its first frame (the previous one stops)
  const index = state.clips.findIndex((c) => c.name === name);
  if (index < 0) throw new Error(`no clip ${name}`);
  const clip = state.clips[index];
  const playing = state.playing || state.action === null;
  if (state.action) state.action.stop();
  state.action = state.mixer.clipAction(clip);
  state.action.setLoop(THREE.LoopRepeat, Infinity);
  state.action.play();
  Object.assign(state, clipInfo(clip, index));
  state.clip = clip.name;
  ui.clip.value = clip.name;
  ui.frame.max = String(state.frames - 1);
  state.action.time = 0;
  state.mixer.update(0);
  setPlaying(playing);
  showFrame();
}

async function load() {
  const listing = await (await fetch("files.json")).json();
  const file = new URLSearchParams(location.search).get("file") ?? listing.default;
  if (!file) throw new Error("no .glb file in the served folder");
  const url = "files/" + file.split("/").map(encodeURIComponent).join("/");
  const gltf = await new GLTFLoader().loadAsync(url);
  state.gltf = gltf;
  state.meshExtras = gltf.parser.json.meshes?.[0]?.extras?.textmesh4d ?? {};
  scene.add(gltf.scene);
  let morphCount = 0;
  gltf.scene.traverse((obj) => {
    if (obj.isMesh && obj.morphTargetInfluences) morphCount = Math.max(morphCount, obj.morphTargetInfluences.length);
    if (obj.isSkinnedMesh) {
      state.skinned = true;
      obj.frustumCulled = false; // the bones move it out of its rest-pose bounds
    }
  });
  state.clips = gltf.animations;
  const clip = gltf.animations[0] ?? null;
  // a clip's frames are its keyframes (less a loop's repeated frame 0)
  if (clip) {
    Object.assign(state, clipInfo(clip, 0));
  } else {
    state.frames = Math.max(1, morphCount);
    state.fps = state.meshExtras.fps ?? 24;
  }
  for (const c of state.clips) ui.clip.add(new Option(c.name, c.name));
  ui.clip.hidden = state.clips.length < 2;
  if (state.skinned) {
    state.skeleton = new THREE.SkeletonHelper(gltf.scene);
    state.skeleton.visible = ui.bones.checked;
    scene.add(state.skeleton);
  }
  ui.bones.disabled = !state.skinned;
  if (clip) {
    state.mixer = new THREE.AnimationMixer(gltf.scene);
    state.action = state.mixer.clipAction(clip);
    state.action.setLoop(THREE.LoopRepeat, Infinity);
    state.action.play();
    state.clip = clip.name;
  }
  frameCamera(gltf.scene);
  ui.frame.max = String(state.frames - 1);
  ui.frame.disabled = ui.play.disabled = state.action === null;
  document.title = `${file} – textmesh4d viewer`;
  ui.status.textContent = file;
  setPlaying(true);
  showFrame();
}

ui.play.addEventListener("click", () => setPlaying(!state.playing));
ui.clip.addEventListener("change", () => selectClip(ui.clip.value));
ui.frame.addEventListener("input", () => setFrame(Number(ui.frame.value)));
ui.bones.addEventListener("change", () => {
  if (state.skeleton) state.skeleton.visible = ui.bones.checked;
});
ui.wireframe.addEventListener("change", () => {
  scene.traverse((obj) => {
    if (obj.isMesh) for (const m of [obj.material].flat()) m.wireframe = ui.wireframe.checked;
  });
});

function tick() {
  state.timer.update();
  const dt = state.timer.getDelta();
  if (state.mixer && state.playing) {
    state.mixer.update(dt);
    showFrame();
  }
  controls.update();
  renderer.render(scene, camera);
}

resize();
renderer.setAnimationLoop(tick);
// For scripted use (the end-to-end test): the frame count, the rate and a frame setter.
window.viewer = {
  setFrame, setPlaying,
  get frames() { return state.frames; }, get fps() { return state.fps; },
  get skinned() { return state.skinned; },
  get clips() { return state.clips.map((c) => c.name); }, get clip() { return state.clip; },
  get loop() { return state.loop; }, get time() { return state.action ? state.action.time : 0; },
  selectClip,
  get bones() { return state.skeleton ? state.skeleton.bones.length : 0; },
  skinnedPositions,
};
load().then(
  () => { document.body.dataset.state = "ready"; },
  (err) => {
    document.body.dataset.state = "error";
    ui.status.textContent = `cannot open the animation: ${err.message}`;
    console.error(err);
  },
);
