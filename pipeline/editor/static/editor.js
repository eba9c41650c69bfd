// scan3dmm browser face editor (classic script; three.js comes as window.THREE from
// vendor/three.bundle.js). Data: data/<group>.js calls SCAN3DMM_EDITOR.register(group, {...})
// with the group's model GLB (base64) and its measurement definitions (contract:
// pipeline/export/README.md, "Live measuring").
//
// Model: the GLB's eigenvector morph targets are linear, x(w) = x0 + sum_k w_k d_k, weights in
// standard deviations (whitened prior N(0, I); thesis eq. 4.1 per part, exported as the exact
// blended +1 sigma shapes). Measurements m(x) are evaluated here on positions x 1000 (mm) with the
// formulas of pipeline/measure/definitions.py (Farkas 1994).
// A measurement edit m_e(w) = t solves, by Gauss-Newton with a finite-difference Jacobian,
//   min_w  sum_rows (rho_r (m_r(w) - t_r) / s_r)^2 + ||w - w0||^2
// (the edit near-hard, rho 1000; measurements propagated by correlation, eq. 4.11: t_k = m_k +
// Cor_ke dt_e, rho 30; the other selected measurements held, rho 3; s_r the spread), over the
// eigenvectors the mode allows: local, the parts of the edited (and propagated) measurements;
// global, also every part whose selected set (eq. 4.10) holds one of them. The same sets and
// weights as pipeline/measure/edit.py (thesis 4.4-4.5), solved on the exported linear targets,
// so the asked value is met exactly on the head the page shows and downloads.
// Hand-written because three.js has no linear algebra beyond 4x4 (the systems are tiny: one row
// per constraint).
// "GLB sliders" (checkbox #linear): a measurement slider instead sets the weight t of the model
// GLB's own measurement morph target <name>@<mode> (pipeline/export/model_glb.py: Python's
// measure.api.edit_directions, the linear edit per unit), x = x0 + sum w_k d_k + sum t_j s_j, as
// a game engine blends it; t is the slider's value minus the measurement without that target, and
// the other measurements (the followers) update live from the same head.
(function () {
  'use strict';
  const THREE = window.THREE;
  const E = window.SCAN3DMM_EDITOR = window.SCAN3DMM_EDITOR || {};
  E.ready = false; E.errors = []; E.groups = E.groups || {}; E.renders = 0;
  const pending = {};
  const TOP = 8;   // eigenvector sliders shown per part (the largest modes); the rest on request
  E.register = function (name, data) {
    E.groups[name] = data;
    if (pending[name]) { pending[name](data); delete pending[name]; }
  };
  window.addEventListener('error', (ev) => { E.errors.push(String(ev.message)); setStatus('error: ' + ev.message); });

  const $ = (id) => document.getElementById(id);
  const setStatus = (t) => { const s = $('status'); if (s) s.textContent = t; };
  const fmt = (v, d = 2) => (Number.isFinite(v) ? v.toFixed(d) : 'n/a');

  // ---- data loading (classic <script src>, works from file://) -----------------------------
  function loadGroupData(name) {
    return new Promise((resolve, reject) => {
      if (E.groups[name]) { resolve(E.groups[name]); return; }
      const info = window.SCAN3DMM_GROUPS[name];
      if (!info) { reject(new Error('unknown group ' + name)); return; }
      pending[name] = resolve;
      const s = document.createElement('script');
      s.src = info.script;
      s.onerror = () => reject(new Error('cannot load ' + info.script));
      document.head.appendChild(s);
    });
  }
  function b64ToBuffer(b64) {
    const bin = atob(b64); const u = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) u[i] = bin.charCodeAt(i);
    return u.buffer;
  }
  function parseGLB(buffer) {
    return new Promise((resolve, reject) => new THREE.GLTFLoader().parse(buffer, '', resolve, reject));
  }

  // ---- viewer --------------------------------------------------------------------------------
  const canvas = $('c');
  const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0xe8ebef);
  const camera = new THREE.PerspectiveCamera(30, 1, 0.001, 100);
  const controls = new THREE.OrbitControls(camera, canvas);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x8d8070, 1.6));
  const key = new THREE.DirectionalLight(0xffffff, 1.8); key.position.set(0.4, 0.6, 1.0); scene.add(key);
  const fill = new THREE.DirectionalLight(0xffffff, 0.6); fill.position.set(-0.8, 0.1, 0.4); scene.add(fill);
  function render() { renderer.render(scene, camera); E.renders++; }
  function resize() {
    const v = $('view'); const w = Math.max(v.clientWidth, 1), h = Math.max(v.clientHeight, 1);
    renderer.setSize(w, h, false); camera.aspect = w / h; camera.updateProjectionMatrix(); render();
  }
  window.addEventListener('resize', resize);
  controls.addEventListener('change', render);

  // ---- model state ---------------------------------------------------------------------------
  let S = null;   // the loaded group

  function eigenTargets(mesh, names) {
    const meta = (mesh.userData && mesh.userData.targets) || [];
    const out = [];
    names.forEach((n, i) => {
      const m = meta[i];
      if ((m && m.kind && m.kind !== 'eigenvector') || (!m && n.includes('@'))) return;   // measurement / expression targets
      const mt = n.match(/^(.*)_(\d+)$/) || [null, 'all', '0'];
      const part = m && m.part ? m.part : mt[1];
      const mode = m && Number.isInteger(m.mode_index) ? m.mode_index : Number(mt[2]);
      out.push({ name: n, index: i, part, mode });
    });
    return out;
  }

  function measurementTargets(mesh, names) {   // the GLB's measurement sliders <name>@<mode>
    const meta = (mesh.userData && mesh.userData.targets) || [];
    const out = [];
    names.forEach((n, i) => {
      const m = meta[i];
      if (m && m.kind === 'measurement') out.push({ name: n, index: i, measurement: m.measurement, mode: n.split('@')[1] });
    });
    return out;
  }

  function buildGroup(name, data, gltf) {
    let src = null;
    gltf.scene.traverse((o) => { if (!src && o.isMesh) src = o; });
    if (!src) throw new Error(name + ': the GLB has no mesh');
    const g = src.geometry;
    const n = g.attributes.position.count;
    const x0 = Float32Array.from(g.attributes.position.array);
    const names = (src.userData && src.userData.targetNames) ||
      Object.keys(src.morphTargetDictionary || {}).sort((a, b) => src.morphTargetDictionary[a] - src.morphTargetDictionary[b]);
    const morph = (g.morphAttributes && g.morphAttributes.position) || [];
    const eig = eigenTargets(src, names).filter((t) => t.index < morph.length);
    const delta = (t) => {   // deltas (GLTFLoader keeps glTF's relative targets)
      const a = morph[t.index].array;
      if (g.morphTargetsRelative) return Float32Array.from(a);
      const d = new Float32Array(a.length); for (let i = 0; i < a.length; i++) d[i] = a[i] - x0[i]; return d;
    };
    const D = eig.map(delta);
    const lin = measurementTargets(src, names).filter((t) => t.index < morph.length);
    const LD = lin.map(delta);
    const geom = new THREE.BufferGeometry();
    geom.setAttribute('position', new THREE.BufferAttribute(Float32Array.from(x0), 3));
    if (g.attributes.uv) geom.setAttribute('uv', g.attributes.uv.clone());
    geom.setAttribute('color', new THREE.BufferAttribute(new Float32Array(n * 3).fill(1), 3));
    if (g.index) geom.setIndex(g.index.clone());
    geom.computeVertexNormals();
    const skin = src.material && src.material.clone ? src.material.clone() : new THREE.MeshStandardMaterial();
    skin.vertexColors = true; skin.side = THREE.DoubleSide; skin.needsUpdate = true;
    const mesh = new THREE.Mesh(geom, skin);
    mesh.name = 'head';
    const meas = data.measurements;
    const P = prepareMeasurements(meas, x0, D.concat(LD));
    return { name, data, src, mesh, n, x0, D, eig, lin, LD, t: new Float64Array(lin.length), skinColor: skin.color.clone(),
             w: new Float64Array(eig.length), meas, P, hold: null, holdFor: null, targets: {} };
  }

  // ---- measurements (mm), same formulas as pipeline/measure/definitions.py ----------------------
  function prepareMeasurements(meas, x0, D) {
    const pnames = Object.keys(meas.points);
    const idx = {}; pnames.forEach((p, i) => { idx[p] = i; });
    const p0 = new Float64Array(pnames.length * 3);
    const dp = D.map(() => new Float64Array(pnames.length * 3));
    pnames.forEach((p, i) => {
      const vs = meas.points[p]; const f = 1000 / vs.length;
      for (const v of vs) for (let c = 0; c < 3; c++) {
        p0[3 * i + c] += f * x0[3 * v + c];
        D.forEach((d, k) => { dp[k][3 * i + c] += f * d[3 * v + c]; });
      }
    });
    const list = meas.measurements.map((m) => ({ ...m, pts: (m.points || []).map((p) => idx[p]),
      parts: Array.isArray(m.parts) ? m.parts : String(m.parts || '').split('+').filter(Boolean) }));
    const byName = {}; list.forEach((m, j) => { byName[m.name] = j; });
    list.forEach((m) => { m.ofIdx = (m.of || []).map((o) => byName[o]); });
    return { pnames, p0, dp, list, byName };
  }
  function pointsAt(w) {   // landmark points of the head with eigenvector weights w and the GLB sliders' S.t
    const p = Float64Array.from(S.P.p0);
    for (let k = 0; k < w.length; k++) if (w[k] !== 0) { const d = S.P.dp[k]; for (let i = 0; i < p.length; i++) p[i] += w[k] * d[i]; }
    for (let k = 0; k < S.t.length; k++) if (S.t[k] !== 0) { const d = S.P.dp[S.eig.length + k]; for (let i = 0; i < p.length; i++) p[i] += S.t[k] * d[i]; }
    return p;
  }
  function evaluate(p) {
    const L = S.P.list, out = new Float64Array(L.length);
    const v = (i) => [p[3 * i], p[3 * i + 1], p[3 * i + 2]];
    const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    const norm = (a) => Math.hypot(a[0], a[1], a[2]);
    L.forEach((m, j) => {
      const q = m.pts;
      if (m.type === 'distance') out[j] = norm(sub(v(q[0]), v(q[1])));
      else if (m.type === 'arc') { let s = 0; for (let i = 1; i < q.length; i++) s += norm(sub(v(q[i]), v(q[i - 1]))); out[j] = s; }
      else if (m.type === 'angle') {
        const a = sub(v(q[0]), v(q[1])), c = sub(v(q[2]), v(q[1]));
        const cs = (a[0] * c[0] + a[1] * c[1] + a[2] * c[2]) / (norm(a) * norm(c));
        out[j] = Math.acos(Math.min(1, Math.max(-1, cs))) * 180 / Math.PI;
      } else if (m.type === 'inclination') { const d = sub(v(q[1]), v(q[0])); out[j] = Math.atan2(d[1], Math.abs(d[0])) * 180 / Math.PI; }
      else if (m.type === 'index') out[j] = 100 * out[m.ofIdx[0]] / out[m.ofIdx[1]];
      else out[j] = NaN;
    });
    return out;
  }
  const measure = (w) => evaluate(pointsAt(w));
  function jacobian(w, rows, cols, eps = 1e-3) {   // central differences, rows x cols
    const J = rows.map(() => new Float64Array(cols.length));
    const wp = Float64Array.from(w);
    cols.forEach((k, c) => {
      wp[k] = w[k] + eps; const fp = measure(wp);
      wp[k] = w[k] - eps; const fm = measure(wp);
      wp[k] = w[k];
      rows.forEach((j, r) => { J[r][c] = (fp[j] - fm[j]) / (2 * eps); });
    });
    return J;
  }
  function solveSPD(A, b) {   // Gaussian elimination with partial pivoting (small systems)
    const n = b.length, M = A.map((r, i) => [...r, b[i]]);
    for (let i = 0; i < n; i++) {
      let p = i; for (let r = i + 1; r < n; r++) if (Math.abs(M[r][i]) > Math.abs(M[p][i])) p = r;
      [M[i], M[p]] = [M[p], M[i]];
      const piv = M[i][i] || 1e-300;
      for (let r = i + 1; r < n; r++) { const f = M[r][i] / piv; for (let c = i; c <= n; c++) M[r][c] -= f * M[i][c]; }
    }
    const x = new Array(n).fill(0);
    for (let i = n - 1; i >= 0; i--) { let s = M[i][n]; for (let c = i + 1; c < n; c++) s -= M[i][c] * x[c]; x[i] = s / (M[i][i] || 1e-300); }
    return x;
  }
  function spreadOf(j) {   // the measurement's prior spread: given (contract std) or ||dm/dw|| (linearised)
    const m = S.P.list[j];
    if (m.std && m.std > 0) return m.std;
    const J = jacobian(new Float64Array(S.w.length), [j], S.eig.map((_, k) => k))[0];
    return Math.hypot(...J);
  }
  function partColumns(parts) {
    const P = new Set(parts);
    return S.eig.map((t, k) => k).filter((k) => P.has(S.eig[k].part));
  }
  // Correlation propagation (eq. 4.11, as pipeline/measure/edit.py): every other measurement of
  // the same unit with |Cor_kj| >= 0.5 over the training heads is asked to change by Cor_kj * df_j
  // (not an index built on the edited one, nor a component of an edited index).
  function linked(k, j) { const L = S.P.list; return (L[k].ofIdx || []).includes(j) || (L[j].ofIdx || []).includes(k); }
  function propagated(j) {
    const B = S.data.binding;
    if (!$('correlate').checked || !B) return [];
    const L = S.P.list;
    return L.map((m, k) => k).filter((k) => k !== j && !linked(k, j) && L[k].unit === L[j].unit &&
      Math.abs(B.correlation[k][j]) >= 0.5);
  }
  // Which eigenvectors move (thesis 4.4): local, the parts of the edited (and propagated)
  // measurements; global, also every part whose selected set (eq. 4.10) holds one of them
  // (every part when the binding does not say).
  function columnsFor(j, prop) {
    const L = S.P.list, moving = [j, ...(prop || [])];
    const parts = new Set(moving.flatMap((k) => L[k].parts || []));
    if (document.querySelector('input[name=mode]:checked').value === 'global') {
      const B = S.data.binding;
      if (!B || !B.part_selected) return S.eig.map((t, k) => k);
      const names = new Set(moving.map((k) => L[k].name));
      Object.entries(B.part_selected).forEach(([p, sel]) => { if (sel.some((n) => names.has(n))) parts.add(p); });
    }
    return partColumns([...parts]);
  }
  // Edit measurement j to value t (see the header): returns {ok, achieved, iterations, cols}.
  function editMeasurement(j, t) {
    const prop = propagated(j);
    const cols = columnsFor(j, prop);
    if (!cols.length) return { ok: false, reason: 'no eigenvectors in its parts (' + (S.P.list[j].parts || []).join('+') + '): use global' };
    if (S.holdFor !== j || !S.hold) { S.hold = measure(S.w); S.holdFor = j; S.w0 = Float64Array.from(S.w); }
    const L = S.P.list, C = S.data.binding && S.data.binding.correlation;
    const held = L.map((m, k) => k).filter((k) => k !== j && L[k].selected && !prop.includes(k) && !linked(k, j));
    const rows = [j, ...prop, ...held];
    const spread = rows.map((k) => spreadOf(k) || 1);
    const wt = rows.map((k, r) => (r === 0 ? 1000 : r <= prop.length ? 30 : 3) / spread[r]);
    const dj = t - S.hold[j];
    const goal = rows.map((k, r) => (r === 0 ? t : r <= prop.length ? S.hold[k] + C[k][j] * dj : S.hold[k]));
    let it = 0, res = Infinity;
    for (; it < 25; it++) {
      const m = measure(S.w);
      const r = rows.map((k, i) => wt[i] * (goal[i] - m[k]));
      res = Math.abs(goal[0] - m[j]);
      if (res < 1e-6 && it > 0) break;
      // Gauss-Newton step of  sum_rows r_i^2 + ||w - w0||^2  (the prior term of edit.py) in its
      // dual form (one row per constraint): with d = w - w0 and u = dw + d,
      // u = A^T (A A^T + I)^-1 (r + A d), dw = u - d.
      const A = jacobian(S.w, rows, cols).map((row, i) => row.map((x) => x * wt[i]));
      const d = cols.map((k) => S.w[k] - S.w0[k]);
      const rhs = r.map((ri, i) => ri + A[i].reduce((s, x, c) => s + x * d[c], 0));
      const G = A.map((a) => A.map((b) => a.reduce((s, x, c) => s + x * b[c], 0)));
      G.forEach((row, i) => { row[i] += 1; });
      const y = solveSPD(G, rhs);
      let step = 0;
      cols.forEach((k, c) => {
        let u = 0; for (let i = 0; i < rows.length; i++) u += A[i][c] * y[i];
        const dw = u - d[c]; S.w[k] += dw; step = Math.max(step, Math.abs(dw));
      });
      if (step < 1e-10) break;   // converged to the weighted compromise (more rows than the columns can meet)
    }
    return { ok: res < 1e-3, achieved: measure(S.w)[j], iterations: it, cols: cols.length, held: held.length,
             propagated: prop.map((k) => L[k].name) };
  }

  // GLB slider of measurement j (header): its target's weight t = v - m_j(head without it).
  function linearSlider(j, v) {
    const L = S.P.list;
    const mode = document.querySelector('input[name=mode]:checked').value + ($('correlate').checked ? '+corr' : '');
    const k = S.lin.findIndex((t) => t.measurement === L[j].name && t.mode === mode);
    if (k < 0) return { ok: false, linear: true, reason: 'the model GLB has no slider ' + L[j].name + '@' + mode };
    S.t[k] = 0;
    const t = v - measure(S.w)[j];
    S.t[k] = t;
    return { ok: true, linear: true, slider: S.lin[k].name, weight: t, achieved: measure(S.w)[j], cols: 0, held: 0, iterations: 0 };
  }

  // ---- geometry update ---------------------------------------------------------------------------
  const STOPS = [[0.267, 0.005, 0.329], [0.229, 0.322, 0.546], [0.128, 0.567, 0.551], [0.369, 0.789, 0.383], [0.993, 0.906, 0.144]];
  function viridis(t) {
    t = Math.min(1, Math.max(0, t)) * (STOPS.length - 1); const i = Math.min(Math.floor(t), STOPS.length - 2), f = t - i;
    return STOPS[i].map((a, c) => a + f * (STOPS[i + 1][c] - a));
  }
  $('legend-bar').style.background = 'linear-gradient(to right,' +
    [0, .25, .5, .75, 1].map((t) => 'rgb(' + viridis(t).map((c) => Math.round(255 * c)).join(',') + ')').join(',') + ')';
  function currentPositions() {
    const x = Float32Array.from(S.x0);
    S.w.forEach((wk, k) => { if (wk !== 0) { const d = S.D[k]; for (let i = 0; i < x.length; i++) x[i] += wk * d[i]; } });
    S.t.forEach((tk, k) => { if (tk !== 0) { const d = S.LD[k]; for (let i = 0; i < x.length; i++) x[i] += tk * d[i]; } });
    return x;
  }
  function update() {
    const x = currentPositions();
    const g = S.mesh.geometry;
    g.attributes.position.array.set(x); g.attributes.position.needsUpdate = true;
    g.computeVertexNormals();
    const col = g.attributes.color.array;
    let dmax = 0; const dist = new Float32Array(S.n);
    for (let i = 0; i < S.n; i++) {
      const d = 1000 * Math.hypot(x[3 * i] - S.x0[3 * i], x[3 * i + 1] - S.x0[3 * i + 1], x[3 * i + 2] - S.x0[3 * i + 2]);
      dist[i] = d; if (d > dmax) dmax = d;
    }
    const scale = Math.max(1, Math.ceil(dmax));
    const on = $('colour').checked;
    for (let i = 0; i < S.n; i++) {
      const c = on ? viridis(dist[i] / scale) : [1, 1, 1];
      col[3 * i] = c[0]; col[3 * i + 1] = c[1]; col[3 * i + 2] = c[2];
    }
    g.attributes.color.needsUpdate = true;
    S.mesh.material.color.copy(on ? new THREE.Color(1, 1, 1) : S.skinColor);   // true colours for the map
    $('legend').style.display = on ? '' : 'none';
    $('legend-mid').textContent = fmt(scale / 2, 1); $('legend-max').textContent = fmt(scale, 1);
    E.maxDistanceMm = dmax;
    syncControls(); updateTable(); render();
  }
  function syncControls() {
    S.eig.forEach((t, k) => {
      const r = $('e-' + t.name), nb = $('ev-' + t.name);
      if (r) r.value = String(S.w[k]); if (nb) nb.value = S.w[k].toFixed(3);
    });
    const m = measure(S.w);
    S.P.list.forEach((mm, j) => {
      if (S.editing === j) return;
      const r = $('m-' + mm.name), nb = $('mv-' + mm.name);
      if (r) r.value = String(m[j]); if (nb) nb.value = m[j].toFixed(3);
    });
  }
  function updateTable() {
    const m = measure(S.w), all = $('showall').checked;
    const rows = S.P.list.map((mm, j) => ((mm.selected || all) ?
      '<tr class="' + (mm.selected ? 'sel' : '') + '"><td>' + mm.name + '</td><td>' + fmt(m[j]) + ' ' + mm.unit +
      '</td><td>' + (m[j] - S.start[j] >= 0 ? '+' : '') + fmt(m[j] - S.start[j]) + '</td></tr>' : ''));
    $('mtable').innerHTML = '<tr><th>measurement</th><th>value</th><th>change</th></tr>' + rows.join('');
    E.values = Object.fromEntries(S.P.list.map((mm, j) => [mm.name, m[j]]));
  }

  // ---- controls -------------------------------------------------------------------------------
  function sliderRow(id, label, lo, hi, step, value, title) {
    const div = document.createElement('div'); div.className = 'row'; if (title) div.title = title;
    div.innerHTML = '<label for="' + id + '">' + label + '</label>' +
      '<input type="range" id="' + id + '" min="' + lo + '" max="' + hi + '" step="' + step + '" value="' + value + '">' +
      '<input type="number" id="' + id.replace(/^(.)-/, '$1v-') + '" step="' + step + '" value="' + value + '">';
    return div;
  }
  function buildControls() {
    const es = $('esliders'); es.innerHTML = '';
    let part = null;
    S.eig.forEach((t, k) => {
      if (t.part !== part) { part = t.part; const h = document.createElement('div'); h.className = 'part'; h.textContent = part; es.appendChild(h); }
      const row = sliderRow('e-' + t.name, t.name, -3, 3, 0.01, 0);
      if (t.mode >= TOP && !$('alleig').checked) row.style.display = 'none';   // weights still apply
      es.appendChild(row);
      const set = (v) => { S.w[k] = Number(v); S.hold = null; S.editing = null; update(); };
      $('e-' + t.name).addEventListener('input', (ev) => set(ev.target.value));
      $('ev-' + t.name).addEventListener('change', (ev) => set(ev.target.value));
    });
    if (!S.eig.length) es.textContent = 'this model has no eigenvector targets';
    const ms = $('msliders'); ms.innerHTML = '';
    const all = $('showall').checked;
    S.P.list.forEach((m, j) => {
      if (!m.selected && !all) return;
      const sd = spreadOf(j), v0 = S.start[j];
      const lo = v0 - 3 * (sd || 1), hi = v0 + 3 * (sd || 1), step = Math.max((hi - lo) / 600, 1e-4);
      const row = sliderRow('m-' + m.name, m.name + ' (' + m.unit + ', parts ' + (m.parts || []).join('+') + ')',
        lo.toFixed(4), hi.toFixed(4), step.toPrecision(3), v0.toFixed(4), m.farkas ? 'Farkas ' + m.farkas : '');
      if (!sd) row.classList.add('disabled');
      ms.appendChild(row);
      const go = (v) => {
        S.editing = j;
        const r = $('linear').checked ? linearSlider(j, Number(v)) : editMeasurement(j, Number(v));
        E.lastEdit = { name: m.name, target: Number(v), ...r };
        setStatus(r.ok && r.linear ? m.name + ' = ' + fmt(r.achieved, 3) + ' ' + m.unit + ' (GLB slider ' + r.slider + ' at ' + fmt(r.weight, 3) + ')'
          : r.ok ? m.name + ' = ' + fmt(r.achieved, 3) + ' ' + m.unit + ' (' + r.cols + ' eigenvectors, ' + r.held + ' held, ' + r.iterations + ' steps)'
          : m.name + ': ' + (r.reason || ('reached ' + fmt(r.achieved, 3) + ' of ' + fmt(Number(v), 3))));
        update(); S.editing = null;
        $('mv-' + m.name).value = Number(v).toFixed(3);
      };
      $('m-' + m.name).addEventListener('input', (ev) => go(ev.target.value));
      $('mv-' + m.name).addEventListener('change', (ev) => { $('m-' + m.name).value = ev.target.value; go(ev.target.value); });
    });
    if (!ms.children.length) ms.textContent = 'no selected measurements for this group (tick "show every measurement")';
  }

  // ---- downloads (three.js GLTFExporter / OBJExporter) -------------------------------------------
  function exportMesh(scaleToMm) {
    const g = new THREE.BufferGeometry();
    const x = currentPositions();
    if (scaleToMm) for (let i = 0; i < x.length; i++) x[i] *= 1000;
    g.setAttribute('position', new THREE.BufferAttribute(x, 3));
    if (S.mesh.geometry.attributes.uv) g.setAttribute('uv', S.mesh.geometry.attributes.uv.clone());
    if (S.mesh.geometry.index) g.setIndex(S.mesh.geometry.index.clone());
    g.computeVertexNormals();
    const mat = S.src.material && S.src.material.clone ? S.src.material.clone() : new THREE.MeshStandardMaterial();
    const mesh = new THREE.Mesh(g, mat); mesh.name = 'head';
    mesh.userData = { scan3dmm: { group: S.name, units: scaleToMm ? 'millimetres' : 'metres',
      weights: Object.fromEntries(S.eig.map((t, k) => [t.name, S.w[k]])), sliders: E.sliderWeights(), measurements: E.values } };
    return mesh;
  }
  function save(blob, name) {
    const a = document.createElement('a'); a.href = URL.createObjectURL(blob); a.download = name;
    document.body.appendChild(a); a.click(); a.remove();
    setTimeout(() => URL.revokeObjectURL(a.href), 10000);
  }
  function downloadGLB() {
    return new Promise((resolve, reject) => new THREE.GLTFExporter().parse(exportMesh(false), (buf) => {
      save(new Blob([buf], { type: 'model/gltf-binary' }), S.name + '_edited.glb'); resolve(buf.byteLength);
    }, reject, { binary: true }));
  }
  function downloadOBJ() {
    const text = '# scan3dmm face editor, group ' + S.name + ': millimetres, y up\n' + new THREE.OBJExporter().parse(exportMesh(true));
    save(new Blob([text], { type: 'text/plain' }), S.name + '_edited.obj'); return text.length;
  }

  // ---- group selection -------------------------------------------------------------------------
  async function selectGroup(name) {
    setStatus('loading ' + name + '...');
    const data = await loadGroupData(name);
    const gltf = await parseGLB(b64ToBuffer(data.glb));
    if (S) scene.remove(S.mesh);
    S = buildGroup(name, data, gltf);
    S.start = measure(S.w);
    scene.add(S.mesh);
    const sph = new THREE.Box3().setFromObject(S.mesh).getBoundingSphere(new THREE.Sphere());
    controls.target.copy(sph.center);
    camera.position.set(sph.center.x, sph.center.y, sph.center.z + 3.2 * sph.radius);
    camera.near = sph.radius / 50; camera.far = sph.radius * 50; camera.updateProjectionMatrix();
    controls.update();
    buildControls(); update();
    setStatus(name + ': ' + S.eig.length + ' eigenvector targets, ' + S.P.list.filter((m) => m.selected).length +
      ' selected measurements (' + data.measurement_source + ')');
    syncCorrelate();
    E.group = name; E.ready = true;
  }

  // Inspect any GLB (the browser test loads the head GLBs with it): morph targets per mesh.
  E.inspectGLB = async function (url) {
    const buf = await (await fetch(url)).arrayBuffer();
    const gltf = await parseGLB(buf);
    const meshes = {};
    gltf.scene.traverse((o) => {
      if (o.isMesh) {
        const n = (o.geometry.morphAttributes.position || []).length;
        meshes[o.name || o.uuid] = Math.max(meshes[o.name || o.uuid] || 0, n);
      }
    });
    return meshes;
  };
  E.downloadGLB = downloadGLB; E.downloadOBJ = downloadOBJ; E.selectGroup = selectGroup;
  E.measurementInfo = () => S.P.list.map((m, j) => ({ name: m.name, type: m.type, unit: m.unit, selected: !!m.selected,
    parts: m.parts || [], start: S.start[j], spread: spreadOf(j), localColumns: partColumns(m.parts || []).length }));
  E.weights = () => Object.fromEntries(S.eig.map((t, k) => [t.name, S.w[k]]));
  E.sliderWeights = () => Object.fromEntries(S.lin.map((t, k) => [t.name, S.t[k]]).filter(([, v]) => v !== 0));

  // ---- wiring ----------------------------------------------------------------------------------
  const sel = $('group');
  Object.keys(window.SCAN3DMM_GROUPS).forEach((g) => { const o = document.createElement('option'); o.value = g; o.textContent = g; sel.appendChild(o); });
  sel.addEventListener('change', () => selectGroup(sel.value).catch(fail));
  $('reset').addEventListener('click', () => { S.w.fill(0); S.t.fill(0); S.hold = null; update(); });
  $('dl-glb').addEventListener('click', () => downloadGLB().catch(fail));
  $('dl-obj').addEventListener('click', downloadOBJ);
  function syncCorrelate() {
    const has = !!(S && S.data.binding && S.data.binding.correlation);
    $('correlate').disabled = !has; if (!has) $('correlate').checked = false;
    $('correlate').parentElement.title = has ? 'eq. 4.11: measurements correlated (|Cor| >= 0.5, training heads) with the edited one follow it'
      : 'this group has no measurement correlation (no binding.npz with one)';
  }
  $('colour').addEventListener('change', update);
  $('showall').addEventListener('change', () => { buildControls(); update(); });
  $('alleig').addEventListener('change', () => { buildControls(); update(); });
  document.querySelectorAll('input[name=mode], #correlate').forEach((el) => el.addEventListener('change', () => { S.hold = null; }));
  function fail(err) { E.errors.push(String(err && err.message || err)); setStatus('error: ' + (err && err.message || err)); console.error(err); }
  resize();
  const first = Object.keys(window.SCAN3DMM_GROUPS)[0];
  if (first) selectGroup(first).catch(fail); else setStatus('this build has no model GLB');
})();
