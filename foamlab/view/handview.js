// foamlab's 3D view: meshcat's viewer (the three.js bundle that ships with
// meshcat-python) extended with what the workbook needs and meshcat lacks:
// in-place vertex updates (one binary message per pose), picking (the node, face and
// barycentric coordinates under the cursor, sent back to Python) and dragging (a
// stream of 3D points on the camera-facing plane through the picked point).
//
// The same module runs as an anywidget in JupyterLab and, through a small model
// shim, in a self-contained HTML page (foamlab/handview.py, static_html).
//
// Model state (set when a hand is added; see handview.py for the layout):
//   _meshcat_js  text of meshcat/viewer/dist/main.min.js
//   layers       [{id, nodes u32, faces u32, tendon_nodes u32, tendon_offsets u32,
//                  tip_nodes u32, tip_offsets u32, positions f32, tendon_rgb f32,
//                  color, tip_radius}]   (indices into the layer's transmitted nodes)
//   markers      [{name, points f32, color, radius}]
//   picked       [{layer, node}]
//   foam_opacity, height, status
//   _key (this model's name in the page), _serial (counts Python's changes of the above)
// Python -> JS custom messages: {type: "pose", layer, seq, t_send} + [positions, rgb];
//   {type: "reset_camera"}; {type: "resent", state, poses}
// JS -> Python (model.send): {type: "ready", serial, seq}, {type: "frame", seq, layer, t_send,
//   t_recv, t_drawn, bytes}, {type: "pick", layer, face, bary, node, face_nodes, point},
//   {type: "drag", phase: "start"|"move"|"end", layer, node, point}

function bytesOf(v) {            // ipywidgets gives a DataView, the page shim a Uint8Array
  if (v == null) return new Uint8Array(0);
  if (v instanceof ArrayBuffer) return new Uint8Array(v);
  if (ArrayBuffer.isView(v)) return new Uint8Array(v.buffer, v.byteOffset, v.byteLength);
  throw new Error("foamlab view: expected bytes, got " + typeof v);
}
const copyOf = v => { const b = bytesOf(v); return b.buffer.slice(b.byteOffset, b.byteOffset + b.byteLength); };
const f32 = v => new Float32Array(copyOf(v));
const u32 = v => new Uint32Array(copyOf(v));
const wallNow = () => performance.timeOrigin + performance.now();

function loadMeshCat(src) {
  // Evaluate the UMD bundle with a private `module`, so neither a global AMD `define`
  // nor an earlier `self.MeshCat` matters; one copy serves every view in the page.
  if (!globalThis.__foamlabMeshCat) {
    const module = { exports: {} };
    new Function("module", "exports", "define", src)(module, module.exports, undefined);
    globalThis.__foamlabMeshCat = module.exports;
  }
  return globalThis.__foamlabMeshCat;             // {Viewer, THREE}
}

function buildLayer(THREE, viewer, spec) {
  const id = spec.id;
  const nodes = u32(spec.nodes), faces = u32(spec.faces);
  const tNodes = u32(spec.tendon_nodes), tOff = u32(spec.tendon_offsets);
  const kNodes = u32(spec.tip_nodes), kOff = u32(spec.tip_offsets);
  const nT = tOff.length - 1, nK = kOff.length - 1, nV = nodes.length;

  const geom = new THREE.BufferGeometry();
  geom.setAttribute("position", new THREE.BufferAttribute(new Float32Array(nV * 3), 3));
  geom.setIndex(new THREE.BufferAttribute(faces, 1));
  const mat = new THREE.MeshLambertMaterial({ color: spec.color ?? 0xe8b04a, side: THREE.DoubleSide });
  const foam = new THREE.Mesh(geom, mat);
  foam.userData.layer = id;
  viewer.set_object(["foamlab", id, "foam"], foam);

  let nSeg = 0;
  for (let t = 0; t < nT; t++) nSeg += Math.max(0, tOff[t + 1] - tOff[t] - 1);
  const segIdx = new Uint32Array(nSeg * 2), segTendon = new Uint16Array(nSeg * 2);
  for (let t = 0, s = 0; t < nT; t++)
    for (let i = tOff[t]; i < tOff[t + 1] - 1; i++, s++) {
      segIdx[2 * s] = tNodes[i]; segIdx[2 * s + 1] = tNodes[i + 1];
      segTendon[2 * s] = segTendon[2 * s + 1] = t;
    }
  const lineGeom = new THREE.BufferGeometry();
  lineGeom.setAttribute("position", new THREE.BufferAttribute(new Float32Array(nSeg * 6), 3));
  lineGeom.setAttribute("color", new THREE.BufferAttribute(new Float32Array(nSeg * 6), 3));
  // depthTest off: tendons run on and through the foam and are always seen
  const lines = new THREE.LineSegments(lineGeom, new THREE.LineBasicMaterial(
    { vertexColors: true, depthTest: false, transparent: true }));
  lines.renderOrder = 10;
  viewer.set_object(["foamlab", id, "tendons"], lines);

  const tipGeom = new THREE.SphereGeometry(spec.tip_radius ?? 0.003, 16, 12);
  const tipMat = new THREE.MeshLambertMaterial({ color: 0xd62728 });
  const tips = [];
  for (let k = 0; k < nK; k++) {
    const m = new THREE.Mesh(tipGeom, tipMat);
    tips.push(m);
    viewer.set_object(["foamlab", id, "tips", "" + k], m);
  }
  // positions: the drawn nodes, then any tendon points between nodes (extra vertices
  // that only the tendon lines use)
  const nAll = Math.max(nV, bytesOf(spec.positions).byteLength / 12);
  const layer = { id, nodes, nV, geom, foam, mat, lines, lineGeom, segIdx, segTendon, tips, kNodes, kOff,
                  X: new Float32Array(nAll * 3), localOf: new Map() };
  nodes.forEach((g, i) => layer.localOf.set(g, i));
  applyPose(layer, spec.positions, spec.tendon_rgb);
  return layer;
}

function applyPose(layer, posBytes, rgbBytes) {
  const X = f32(posBytes);
  if (X.length !== layer.X.length) throw new Error(`foamlab view: pose of ${X.length / 3} nodes for a layer of ${layer.X.length / 3}`);
  layer.X = X;
  layer.geom.attributes.position.array.set(X.subarray(0, 3 * layer.nV));
  layer.geom.attributes.position.needsUpdate = true;
  layer.geom.computeVertexNormals();
  layer.geom.computeBoundingSphere();           // raycasting and frustum culling use it
  layer.geom.computeBoundingBox();
  const lp = layer.lineGeom.attributes.position.array, lc = layer.lineGeom.attributes.color.array;
  const rgb = rgbBytes ? f32(rgbBytes) : null;
  const s = layer.segIdx;
  for (let v = 0; v < s.length; v++) {
    const j = 3 * s[v];
    lp[3 * v] = X[j]; lp[3 * v + 1] = X[j + 1]; lp[3 * v + 2] = X[j + 2];
    if (rgb) { const t = 3 * layer.segTendon[v]; lc[3 * v] = rgb[t]; lc[3 * v + 1] = rgb[t + 1]; lc[3 * v + 2] = rgb[t + 2]; }
  }
  layer.lineGeom.attributes.position.needsUpdate = true;
  layer.lineGeom.attributes.color.needsUpdate = true;
  layer.lineGeom.computeBoundingSphere();
  const { kNodes, kOff, tips } = layer;
  for (let k = 0; k < tips.length; k++) {
    let x = 0, y = 0, z = 0; const n = kOff[k + 1] - kOff[k];
    for (let i = kOff[k]; i < kOff[k + 1]; i++) { const j = 3 * kNodes[i]; x += X[j]; y += X[j + 1]; z += X[j + 2]; }
    tips[k].position.set(x / n, y / n, z / n);
  }
}

// anywidget (0.9 to 0.11) gives a widget's module 2 s to load and bind; past that (a busy
// page, a loaded machine) it gives up on the model ("[anywidget] Failed to initialize
// model.") and drops every later message from Python to it, so the view would freeze.
// Once the view is drawn the wait is over either way: hand the model's messages straight
// to ipywidgets' own handler. What was dropped before, Python sends again when the view
// says which state (serial) and pose (seq) it has (HandView._on_ready).
async function relinkModel(model) {
  const manager = model.widget_manager, key = model.get("_key");
  if (!manager || !manager._models || !key) return false;          // a static page: no kernel
  const settled = Promise.allSettled(Object.values(manager._models));
  const models = await Promise.race([settled, new Promise(done => setTimeout(() => done([]), 10000))]);
  const backbone = models.map(r => r.value).find(m => m && m.get && m.get("_key") === key);
  if (!backbone || !backbone.comm) return false;
  if (backbone.__foamlabRelinked) return true;
  let proto = Object.getPrototypeOf(backbone);
  const waiting = proto._handle_comm_msg;                          // anywidget's, which awaits
  while (proto && proto._handle_comm_msg === waiting) proto = Object.getPrototypeOf(proto);
  if (!proto || typeof proto._handle_comm_msg !== "function") return false;
  const direct = proto._handle_comm_msg;
  backbone.comm.on_msg(msg => direct.call(backbone, msg));
  backbone.__foamlabRelinked = true;
  return true;
}

async function render({ model, el }) {
  const { Viewer, THREE } = loadMeshCat(model.get("_meshcat_js"));
  const height = model.get("height") || 420;
  const wrap = document.createElement("div");
  wrap.className = "foamlab-view";
  wrap.style.cssText = `position:relative;width:100%;height:${height}px;overflow:hidden`;
  const pane = document.createElement("div");
  pane.style.cssText = "width:100%;height:100%";
  wrap.appendChild(pane);
  el.appendChild(wrap);                         // the Viewer needs pane.parentElement (its GUI)

  const viewer = new Viewer(pane, false);       // animate=false: this module owns the frame loop
  // meshcat 0.3.2 sizes its canvas to window.innerHeight; size it to the pane instead
  const paneSize = viewer.set_3d_pane_size.bind(viewer);
  viewer.set_3d_pane_size = (w, h) => paneSize(w ?? pane.clientWidth, h ?? pane.clientHeight);
  viewer.set_property(["Grid"], "visible", false);
  viewer.set_property(["Axes"], "visible", false);
  if (viewer.gui && viewer.gui.close) viewer.gui.close();

  const layers = new Map();
  function syncLayers() {
    const specs = model.get("layers") || [];
    const byId = new Map(specs.map(s => [s.id, s]));
    // gone, or redrawn (a new revision: a routing edit changed its tendons).
    // SceneNode.delete takes a path; Viewer.delete_path disposes the subtree
    for (const [id, layer] of layers)
      if (!byId.has(id) || (byId.get(id).rev ?? 0) !== layer.rev) { viewer.delete_path(["foamlab", id]); layers.delete(id); }
    for (const spec of specs)
      if (!layers.has(spec.id)) {
        const layer = buildLayer(THREE, viewer, spec);
        layer.rev = spec.rev ?? 0;
        layers.set(spec.id, layer);
      }
    setOpacity(); placePicks(); viewer.set_dirty();
  }

  const markerMeshes = [];
  function syncMarkers() {
    markerMeshes.forEach(m => m.visible = false);
    let used = 0;
    for (const set of model.get("markers") || []) {
      const P = f32(set.points);
      const mat = new THREE.MeshLambertMaterial({ color: set.color ?? 0x2ca02c });
      const geo = new THREE.SphereGeometry(set.radius ?? 0.0025, 12, 8);
      for (let i = 0; i < P.length / 3; i++, used++) {
        let m = markerMeshes[used];
        if (!m) { m = new THREE.Mesh(geo, mat); markerMeshes.push(m); viewer.set_object(["foamlab", "markers", "" + used], m); }
        m.geometry = geo; m.material = mat; m.visible = true;
        m.position.set(P[3 * i], P[3 * i + 1], P[3 * i + 2]);
      }
    }
    viewer.set_dirty();
  }

  const pickGeom = new THREE.SphereGeometry(0.0022, 12, 8);
  const pickMat = new THREE.MeshLambertMaterial({ color: 0x2ca02c, depthTest: false });
  const pickMarks = [];
  function placePicks() {
    const picks = model.get("picked") || [];
    while (pickMarks.length < picks.length) {
      const m = new THREE.Mesh(pickGeom, pickMat); m.renderOrder = 11;
      viewer.set_object(["foamlab", "picked", "" + pickMarks.length], m); pickMarks.push(m);
    }
    pickMarks.forEach((m, i) => {
      const p = picks[i], layer = p && layers.get(p.layer), j = layer && layer.localOf.get(p.node);
      m.visible = j !== undefined && j !== null;
      if (m.visible) m.position.set(layer.X[3 * j], layer.X[3 * j + 1], layer.X[3 * j + 2]);
    });
    viewer.set_dirty();
  }
  const dragMark = new THREE.Mesh(pickGeom, new THREE.MeshLambertMaterial({ color: 0x1f77b4, depthTest: false }));
  dragMark.visible = false; dragMark.renderOrder = 12;
  viewer.set_object(["foamlab", "drag"], dragMark);

  let opacity = model.get("foam_opacity") ?? 1.0;
  function setOpacity() {
    for (const layer of layers.values()) {
      layer.mat.opacity = opacity; layer.mat.transparent = opacity < 1;
      layer.mat.depthWrite = opacity >= 1; layer.mat.needsUpdate = true;
    }
    viewer.set_dirty();
  }

  // Camera framing. meshcat rotates its scene -90 deg about x (z up); the camera's
  // parents rotate it back, so camera and controls live in three.js coordinates
  // (x, z, -y) of ours.
  function resetCamera() {
    const box = new THREE.Box3();
    for (const layer of layers.values()) { layer.geom.computeBoundingBox(); box.union(layer.geom.boundingBox); }
    if (box.isEmpty()) return;
    const size = box.getSize(new THREE.Vector3()), c = box.getCenter(new THREE.Vector3());
    const target = new THREE.Vector3(c.x, c.z, -c.y);
    // look from the front-right and above; a wide row of hands is seen more from the front
    const wide = size.x > 2 * Math.max(size.y, size.z);
    const dir = (wide ? new THREE.Vector3(0.2, 0.45, 0.87) : new THREE.Vector3(0.55, 0.5, 0.67)).normalize();
    const right = new THREE.Vector3(0, 1, 0).cross(dir).normalize(), up = dir.clone().cross(right);
    const aspect = Math.max(pane.clientWidth, 1) / Math.max(pane.clientHeight, 1);
    const tanV = Math.tan((viewer.camera.fov * Math.PI / 180) / 2), tanH = tanV * aspect;
    // the nearest distance at which all eight corners of the box are in the frustum
    let dist = 0;
    for (const sx of [box.min.x, box.max.x]) for (const sy of [box.min.y, box.max.y]) for (const sz of [box.min.z, box.max.z]) {
      const o = new THREE.Vector3(sx, sz, -sy).sub(target);
      const depth = o.dot(dir);
      dist = Math.max(dist, Math.abs(o.dot(right)) / tanH + depth, Math.abs(o.dot(up)) / tanV + depth);
    }
    dist *= 1.08;
    viewer.camera.position.copy(target).addScaledVector(dir, dist);
    viewer.camera.near = dist / 100; viewer.camera.far = dist * 100;
    viewer.camera.updateProjectionMatrix();
    viewer.controls.target.copy(target);
    viewer.controls.update();
    viewer.set_dirty();
  }

  const bar = document.createElement("div");
  bar.style.cssText = "position:absolute;left:6px;top:6px;z-index:2;font:12px sans-serif;display:flex;gap:4px;align-items:center";
  const button = (text, title, onclick) => {
    const b = document.createElement("button");
    b.textContent = text; b.title = title; b.onclick = onclick; bar.appendChild(b); return b;
  };
  button("reset view", "frame the hand again", resetCamera).className = "foamlab-reset";
  button("see-through", "make the foam semi-transparent (tendons are always drawn)", () => {
    opacity = opacity < 1 ? 1.0 : 0.35; setOpacity();
  }).className = "foamlab-xray";
  const hint = document.createElement("span");
  hint.textContent = "click: pick a node · shift+drag: pull it · drag: orbit · wheel: zoom";
  hint.style.cssText = "color:#445;background:rgba(255,255,255,.7);padding:1px 4px";
  bar.appendChild(hint);
  wrap.appendChild(bar);
  const statusLine = document.createElement("div");      // what went wrong in a callback
  statusLine.className = "foamlab-status";
  statusLine.style.cssText = "position:absolute;left:6px;bottom:6px;z-index:2;font:12px sans-serif;color:#a00;background:rgba(255,255,255,.8);padding:1px 4px";
  let viewError = "";                                     // a failure in this page's own code
  const showStatus = () => {
    statusLine.textContent = [viewError, model.get("status") || ""].filter(Boolean).join(" · ");
    statusLine.style.display = statusLine.textContent ? "" : "none";
  };
  showStatus();
  wrap.appendChild(statusLine);
  // every handler of a Python message: a failure is shown on the view and sent back to
  // Python (HandView.errors), never lost in the browser console
  const guarded = (what, f) => (...args) => {
    try { return f(...args); } catch (err) {
      viewError = `view: ${what} failed: ${err && err.message ? err.message : err}`;
      console.error(viewError, err);
      showStatus();
      try { model.send({ type: "error", message: viewError }); } catch (_) { /* closed */ }
    }
  };

  // frame loop; the first frame drawn after a pose is acknowledged (latency probe)
  let pending = null, rafId = 0, lastSeq = 0;
  const frameLog = [];
  function loop() {
    rafId = requestAnimationFrame(loop);
    if (!viewer.needs_render) return;
    viewer.render();
    if (pending) {
      pending.t_drawn = wallNow();
      frameLog.push(pending);
      if (frameLog.length > 1000) frameLog.shift();
      model.send({ type: "frame", ...pending });
      pending = null;
    }
  }
  function onPose(meta, posBytes, rgbBytes) {
    const t_recv = wallNow();
    lastSeq = Math.max(lastSeq, meta.seq);
    const layer = layers.get(meta.layer);
    if (!layer) return;
    applyPose(layer, posBytes, rgbBytes);
    placePicks();
    viewer.set_dirty();
    pending = { seq: meta.seq, layer: meta.layer, t_send: meta.t_send, t_recv,
                bytes: bytesOf(posBytes).byteLength + (rgbBytes ? bytesOf(rgbBytes).byteLength : 0) };
  }

  syncLayers();
  syncMarkers();
  const resize = new ResizeObserver(() => viewer.set_3d_pane_size());
  resize.observe(pane);
  viewer.set_3d_pane_size();
  resetCamera();
  loop();

  // frame the camera when the first hand arrives, not when a hand is redrawn (a routing
  // edit replaces its layer; the designer's view must stay where it was)
  let framed = layers.size > 0;
  const onLayers = guarded("drawing a new hand", () => {
    syncLayers(); if (!framed && layers.size > 0) { resetCamera(); framed = true; }
  });
  const onMarkers = guarded("drawing markers", syncMarkers);
  const onPicked = guarded("marking picked nodes", placePicks);
  const onOpacity = guarded("changing the opacity", () => { opacity = model.get("foam_opacity"); setOpacity(); });
  model.on("change:layers", onLayers);
  model.on("change:markers", onMarkers);
  model.on("change:picked", onPicked);
  model.on("change:foam_opacity", onOpacity);
  model.on("change:status", showStatus);
  const onCustom = guarded("drawing a pose", (msg, buffers) => {
    if (msg.type === "pose") onPose(msg, buffers[0], buffers[1]);
    else if (msg.type === "reset_camera") resetCamera();
    else if (msg.type === "resent") {
      console.info(`foamlab view: Python sent again what this view missed (state: ${msg.state}, poses: ${msg.poses})`);
      (globalThis.__foamlabResent ||= []).push(msg);
    }
  });
  model.on("msg:custom", onCustom);

  // picking (click) and dragging (shift + drag from a point of the surface)
  const canvas = viewer.renderer.domElement;
  const ray = new THREE.Raycaster();
  function rayAt(ev) {
    const r = canvas.getBoundingClientRect();
    ray.setFromCamera(new THREE.Vector2(((ev.clientX - r.left) / r.width) * 2 - 1,
                                        -((ev.clientY - r.top) / r.height) * 2 + 1), viewer.camera);
  }
  function hitAt(ev) {
    viewer.scene.updateMatrixWorld();
    rayAt(ev);
    return ray.intersectObjects([...layers.values()].map(l => l.foam), false)[0] || null;
  }
  function pickInfo(hit) {
    const layer = layers.get(hit.object.userData.layer);
    const local = hit.object.worldToLocal(hit.point.clone());      // our z-up frame
    const idx = layer.geom.index.array, pos = layer.geom.attributes.position;
    const f = hit.faceIndex, v = [idx[3 * f], idx[3 * f + 1], idx[3 * f + 2]];
    const P = v.map(i => new THREE.Vector3().fromBufferAttribute(pos, i));
    const bary = THREE.Triangle.getBarycoord(local, P[0], P[1], P[2], new THREE.Vector3());
    const b = [bary.x, bary.y, bary.z], best = b.indexOf(Math.max(...b));
    return { layer: layer.id, face: f, bary: b, node: layer.nodes[v[best]],
             face_nodes: v.map(i => layer.nodes[i]), point: [local.x, local.y, local.z] };
  }
  let down = null, drag = null, queued = null;
  const plane = new THREE.Plane(), tmp = new THREE.Vector3();
  canvas.addEventListener("pointerdown", ev => {
    down = { x: ev.clientX, y: ev.clientY };
    if (!(ev.shiftKey && ev.button === 0)) return;
    const hit = hitAt(ev);
    if (!hit) return;
    viewer.controls.enabled = false;                       // no orbiting while pulling
    plane.setFromNormalAndCoplanarPoint(viewer.camera.getWorldDirection(tmp), hit.point);
    drag = pickInfo(hit);
    model.send({ type: "drag", phase: "start", ...drag });
    ev.stopPropagation();
  });
  // pointermove/up are read on the pane: after OrbitControls' pointerdown Chromium
  // delivers them to the pane (its touch-action:none element), not to the canvas
  pane.addEventListener("pointermove", ev => {
    if (!drag) return;
    rayAt(ev);
    const w = ray.ray.intersectPlane(plane, new THREE.Vector3());
    if (!w) return;
    const layer = layers.get(drag.layer);
    if (!layer) return;                 // its hand was taken off the view: nothing to drag on
    const local = layer.foam.worldToLocal(w);
    dragMark.visible = true; dragMark.position.copy(local); viewer.set_dirty();
    if (!queued) requestAnimationFrame(flushDrag);    // at most one point per frame
    // and the surface point under the cursor, if any (to slide a point over the skin)
    const under = hitAt(ev), surface = under && under.object.userData.layer === drag.layer
      ? pickInfo(under).point : null;
    queued = { point: [local.x, local.y, local.z], surface };
  });
  function flushDrag() {
    if (queued && drag) model.send({ type: "drag", phase: "move", layer: drag.layer, node: drag.node, ...queued });
    queued = null;
  }
  pane.addEventListener("pointerup", ev => {
    if (drag) {
      flushDrag();
      model.send({ type: "drag", phase: "end", layer: drag.layer, node: drag.node });
      drag = null;
      dragMark.visible = false; viewer.controls.enabled = true; viewer.set_dirty();
    } else if (down && Math.hypot(ev.clientX - down.x, ev.clientY - down.y) < 4) {
      const hit = hitAt(ev);
      model.send(hit ? { type: "pick", ...pickInfo(hit) } : { type: "pick", face: -1 });
    }
    down = null;
  });

  // for tests and the benchmark: the page can reach each view
  (globalThis.__foamlabViews ||= []).push({ viewer, layers, frameLog, resetCamera, THREE, el: wrap });
  try { await relinkModel(model); } catch (err) { console.warn("foamlab view: could not relink its model", err); }
  model.send({ type: "ready", serial: model.get("_serial") ?? 0, seq: lastSeq });

  return () => {                                   // the view was removed
    cancelAnimationFrame(rafId); resize.disconnect();
    model.off("change:layers", onLayers); model.off("change:markers", onMarkers);
    model.off("change:picked", onPicked); model.off("change:foam_opacity", onOpacity);
    model.off("msg:custom", onCustom); model.off("change:status", showStatus);
    viewer.controls.dispose(); viewer.renderer.dispose();
    if (viewer.gui && viewer.gui.destroy) viewer.gui.destroy();
  };
}

export default { render };
