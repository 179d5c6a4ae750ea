// The jaxforce plan viewer: places the embedded link meshes at the embedded poses (computed by
// jaxforce.viewer in Python) with three.js. Hash parameters: #t=SECONDS or #frame=INDEX.
(function () {
  "use strict";
  const COLORS = { left: 0x2f6fd0, right: 0xe07b24, fixed: 0x8a8f98, object: 0x3fae49,
                   force: 0xd0213a, keepout: 0x8e5bd6, contact: 0x111111, approach: 0x222222,
                   table: 0xb9b4aa };
  const data = JSON.parse(document.getElementById("jaxforce-plan").textContent);

  function bytes(b64) {
    const s = atob(b64), out = new Uint8Array(s.length);
    for (let i = 0; i < s.length; i++) out[i] = s.charCodeAt(i);
    return out.buffer;
  }
  const f32 = (b64) => new Float32Array(bytes(b64));
  const u32 = (b64) => new Uint32Array(bytes(b64));
  const i32 = (b64) => new Int32Array(bytes(b64));

  const times = f32(data.times), linkPoses = f32(data.link_poses);
  const objectPoses = f32(data.object_poses), frameSteps = i32(data.frame_steps);
  const nFrames = data.n_frames, nLinks = data.links.length;
  const t0 = times[0], t1 = times[nFrames - 1];

  // Scene, camera, lights; z is up as in the plan's world frame.
  const view = document.getElementById("view");
  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setSize(view.clientWidth, view.clientHeight);
  renderer.setClearColor(0xf4f5f7);
  view.appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  const camera = new THREE.PerspectiveCamera(40, view.clientWidth / view.clientHeight, 0.01, 50);
  camera.up.set(0, 0, 1);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x777777, 1.6));
  const sun = new THREE.DirectionalLight(0xffffff, 1.6);
  sun.position.set(2, -1.5, 3);
  scene.add(sun);
  const grid = new THREE.GridHelper(4, 40, 0xc8cbd0, 0xdde0e4);
  grid.rotation.x = Math.PI / 2;
  scene.add(grid);

  function geometry(vertices, faces) {
    const g = new THREE.BufferGeometry();
    g.setAttribute("position", new THREE.BufferAttribute(vertices, 3));
    g.setIndex(new THREE.BufferAttribute(faces, 1));
    g.computeVertexNormals();
    return g;
  }
  // Lambert shading: software WebGL (a machine without a GPU) compiles and draws it quickly.
  const solid = (color) => new THREE.MeshLambertMaterial({ color, flatShading: true });
  const faint = (color, opacity) => new THREE.MeshBasicMaterial(
    { color, transparent: true, opacity, depthWrite: false, side: THREE.DoubleSide });

  // Robot links.
  const links = data.links.map((name, i) => {
    const m = data.meshes[name];
    const mesh = new THREE.Mesh(geometry(f32(m.vertices), u32(m.faces)),
                                solid(COLORS[data.link_arms[i]]));
    mesh.matrixAutoUpdate = false;
    scene.add(mesh);
    return mesh;
  });

  // The object and everything attached to it, in the object frame.
  const object = new THREE.Group();
  object.matrixAutoUpdate = false;
  scene.add(object);
  const obj = data.object;
  const objectGeometry = obj.shape === "box"
    ? new THREE.BoxGeometry(obj.extents[0], obj.extents[1], obj.extents[2])
    : geometry(f32(obj.vertices), u32(obj.faces));
  object.add(new THREE.Mesh(objectGeometry, solid(COLORS.object)));
  const v3 = (a) => new THREE.Vector3(a[0], a[1], a[2]);

  const maxForce = Math.max(1e-9, ...data.operations.map((op) => v3(op.force).length()));
  const operations = data.operations.map((op) => {
    const group = new THREE.Group();
    const point = v3(op.point), force = v3(op.force);
    const dir = (force.length() > 0 ? force : v3(op.direction)).clone().normalize();
    const length = 0.06 + 0.10 * force.length() / maxForce;
    const arrow = new THREE.ArrowHelper(dir, point.clone().addScaledVector(dir, -length), length,
                                        COLORS.force, 0.025, 0.014);
    for (const m of [arrow.line.material, arrow.cone.material]) m.transparent = true;
    group.add(arrow);
    let cone = null;
    if (op.primitives.length >= 3) {  // the conic model's primitive forces as a faint fan
      const p = [point.x, point.y, point.z];
      for (const f of op.primitives) {
        const u = v3(f).normalize();
        p.push(point.x - u.x * length, point.y - u.y * length, point.z - u.z * length);
      }
      const index = [];
      const n = op.primitives.length;
      for (let k = 0; k < n; k++) index.push(0, 1 + k, 1 + (k + 1) % n);
      const g = new THREE.BufferGeometry();
      g.setAttribute("position", new THREE.Float32BufferAttribute(p, 3));
      g.setIndex(index);
      cone = new THREE.Mesh(g, faint(COLORS.force, 0.16));
      group.add(cone);
    }
    let keepout = null;
    if (op.keepout) {  // the keep-out cylinder on the tool axis, as the collision checks place it
      const a = v3(op.keepout[0]), b = v3(op.keepout[1]), r = data.scene.tool_radius;
      const axis = b.clone().sub(a);
      keepout = new THREE.Mesh(new THREE.CylinderGeometry(r, r, axis.length(), 32, 1, true),
                               faint(COLORS.keepout, 0.10));
      keepout.quaternion.setFromUnitVectors(new THREE.Vector3(0, 1, 0), axis.clone().normalize());
      keepout.position.copy(a).add(b).multiplyScalar(0.5);
      group.add(keepout);
    }
    object.add(group);
    return { arrow, cone, keepout };
  });

  // Grasp markers: contact points and the approach axis, per grasp index.
  const grasps = {};
  for (const [key, g] of Object.entries(data.grasps)) {
    const group = new THREE.Group();
    for (const p of g.points) {
      const s = new THREE.Mesh(new THREE.SphereGeometry(0.008, 12, 8),
                               new THREE.MeshBasicMaterial({ color: COLORS.contact }));
      s.position.copy(v3(p));
      group.add(s);
    }
    const approach = v3(g.approach).normalize();
    group.add(new THREE.ArrowHelper(approach, v3(g.origin).addScaledVector(approach, -0.12), 0.12,
                                    COLORS.approach, 0.02, 0.01));
    group.visible = false;
    object.add(group);
    grasps[key] = group;
  }

  if (data.scene.table) {
    const tb = data.scene.table;
    const table = new THREE.Mesh(new THREE.BoxGeometry(tb.size[0], tb.size[1], 0.03),
                                 solid(COLORS.table));
    table.position.set(tb.center[0], tb.center[1], tb.center[2] - 0.015);
    scene.add(table);
  }

  // The panels.
  document.getElementById("title").textContent = data.title;
  document.getElementById("legend").innerHTML = [["left arm", COLORS.left],
    ["right arm", COLORS.right], ["object", COLORS.object], ["force", COLORS.force],
    ["tool keep-out", COLORS.keepout]].map(([label, c]) =>
    `<span class="key" style="background:#${c.toString(16).padStart(6, "0")}"></span>${label}`)
    .join("");
  // "operation 3: cut", "release right (for operation 9)", "approach left".
  function label(s) {
    const op = data.operations.find((o) => o.index === s.op);
    if (s.kind === "operation") return `operation ${s.op}` + (op && op.kind ? `: ${op.kind}` : "");
    return s.kind.replace("_", " ") + (s.arm ? ` ${s.arm}` : "")
      + (s.op !== null ? ` (for op ${s.op})` : "");
  }
  const stepButtons = data.steps.map((s, i) => {
    const b = document.createElement("button");
    b.type = "button";
    b.textContent = `${i}. ${label(s)}`;
    if (s.kind === "operation") b.classList.add("op");
    if (s.first === null) b.disabled = true;
    b.addEventListener("click", () => { playing = false; setFrame(s.first); });
    document.getElementById("step-list").appendChild(b);
    return b;
  });
  const focusOp = data.steps.map((s, i) => {
    const next = data.steps.slice(i).find((n) => n.kind === "operation")
      || data.steps.slice(0, i).reverse().find((n) => n.kind === "operation");
    return s.op !== null ? s.op : next ? next.op : null;
  });
  const slider = document.getElementById("slider");
  slider.min = t0;
  slider.max = t1 > t0 ? t1 : t0 + 1;
  const playButton = document.getElementById("play");
  if (nFrames < 2) document.getElementById("controls").style.display = "none";

  // Placing everything at a moment of the plan, between two frames.
  const pa = new THREE.Vector3(), pb = new THREE.Vector3();
  const qa = new THREE.Quaternion(), qb = new THREE.Quaternion(), one = new THREE.Vector3(1, 1, 1);
  function place(matrix, poses, stride, offset, i, j, alpha) {
    const a = i * stride + offset, b = j * stride + offset;
    pa.set(poses[a], poses[a + 1], poses[a + 2]);
    pb.set(poses[b], poses[b + 1], poses[b + 2]);
    qa.set(poses[a + 3], poses[a + 4], poses[a + 5], poses[a + 6]);
    qb.set(poses[b + 3], poses[b + 4], poses[b + 5], poses[b + 6]);
    pa.lerp(pb, alpha);
    qa.slerp(qb, alpha);
    matrix.compose(pa, qa, one);
  }
  let current = { t: t0, step: -1 };
  function setTime(t) {
    t = Math.min(Math.max(Number(t) || 0, t0), t1);
    let lo = 0, hi = nFrames - 1;
    while (hi - lo > 1) { const mid = (lo + hi) >> 1; if (times[mid] <= t) lo = mid; else hi = mid; }
    if (nFrames === 1 || times[hi] <= t) lo = hi;
    const span = times[hi] - times[lo];
    show(lo, hi, lo === hi || span <= 0 ? 0 : (t - times[lo]) / span, t);
  }
  // A frame by its index: a step of no duration shares its time with the next step's start.
  const setFrame = (i) => show(i, i, 0, times[i]);
  function show(lo, hi, alpha, t) {
    for (let k = 0; k < nLinks; k++) {
      place(links[k].matrix, linkPoses, nLinks * 7, k * 7, lo, hi, alpha);
      links[k].matrixWorldNeedsUpdate = true;
    }
    place(object.matrix, objectPoses, 7, 0, lo, hi, alpha);
    object.matrixWorldNeedsUpdate = true;
    current.t = t;
    const step = frameSteps[lo];
    if (step !== current.step) showStep(step);
    slider.value = t;
    document.getElementById("time").textContent = `${(t - t0).toFixed(2)} / ${(t1 - t0).toFixed(2)} s`;
  }
  function showStep(index) {
    current.step = index;
    const s = data.steps[index];
    stepButtons.forEach((b, i) => b.classList.toggle("active", i === index));
    stepButtons[index].scrollIntoView({ block: "nearest" });
    const c = s.configuration;
    for (const g of Object.values(grasps)) g.visible = false;
    for (const key of [c.left, c.right]) if (key !== null && grasps[key]) grasps[key].visible = true;
    // The operation in focus (its step's, or the next one's) in full; the others as faint arrows.
    const focus = focusOp[index];
    operations.forEach((o, i) => {
      const active = data.operations[i].index === focus;
      o.arrow.line.material.opacity = o.arrow.cone.material.opacity = active ? 1 : 0.25;
      if (o.cone) o.cone.visible = active;
      if (o.keepout) o.keepout.visible = active;
    });
    document.getElementById("status").textContent = `step ${index}: ${label(s)}`;
    document.getElementById("margin").textContent = c.margin === null || c.margin === undefined
      ? "" : `configuration: pose ${c.pose}, left grasp ${c.left}, right grasp ${c.right}; `
             + `safety margin ${Number(c.margin).toFixed(3)}`;
  }

  // Camera on everything at the first frame.
  setTime(t0);
  scene.updateMatrixWorld(true);
  const box = new THREE.Box3();
  links.forEach((l, i) => { if (data.link_arms[i] !== "fixed") box.expandByObject(l); });
  box.expandByObject(object);
  const centre = box.getCenter(new THREE.Vector3());
  const radius = Math.max(0.3, box.getSize(new THREE.Vector3()).length() / 2);
  camera.position.copy(centre).add(new THREE.Vector3(1.95, -0.95, 0.8).multiplyScalar(radius));
  const controls = new THREE.OrbitControls(camera, renderer.domElement);
  controls.target.copy(centre);
  controls.update();

  function fromHash() {
    const h = new URLSearchParams(location.hash.slice(1));
    if (h.has("t")) setTime(t0 + Number(h.get("t")));
    else if (h.has("frame")) setFrame(Math.min(Math.max(0, Number(h.get("frame")) | 0), nFrames - 1));
  }
  window.addEventListener("hashchange", fromHash);
  fromHash();

  let playing = false, last = null;
  playButton.addEventListener("click", () => {
    playing = !playing;
    if (playing && current.t >= t1) setTime(t0);
  });
  slider.addEventListener("input", () => { playing = false; setTime(Number(slider.value)); });
  window.addEventListener("resize", () => {
    camera.aspect = view.clientWidth / view.clientHeight;
    camera.updateProjectionMatrix();
    renderer.setSize(view.clientWidth, view.clientHeight);
  });
  let rendered = 0;
  function frame(now) {
    if (playing && last !== null) {
      setTime(current.t + (now - last) / 1000);
      if (current.t >= t1) playing = false;
    }
    last = now;
    playButton.textContent = playing ? "Pause" : "Play";
    controls.update();
    renderer.render(scene, camera);
    if (++rendered === 1) {
      window.jaxforceViewer.loadMs = performance.now();
      document.body.dataset.ready = "1";
    }
    requestAnimationFrame(frame);
  }
  // For scripts and tests: t is seconds from the start of the plan.
  window.jaxforceViewer = {
    setTime: (t) => { playing = false; setTime(t0 + t); renderer.render(scene, camera); },
    setFrame: (i) => { playing = false; setFrame(i); renderer.render(scene, camera); },
    duration: t1 - t0, nFrames, steps: data.steps.length, time: () => current.t - t0,
    step: () => current.step,
  };
  requestAnimationFrame(frame);
})();
