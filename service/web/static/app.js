// travmap live page: one WebSocket to the monitor, a canvas per layer, no build step.
//
// The colour tables come from /colormaps.json (service.render): a layer value
// arrives as a colour code (0 unknown, 1..255 the ramp), and its colour is
// colors[code], exactly as in the PNGs. Grid row 0 is the southern edge:
// the map is drawn north up.
"use strict";

const S = {
  cm: null,            // colormaps.json
  layer: "traversability",
  grids: {},           // layer -> {spec, w, h, codes, interp, seq, pub_ns, canvas, img}
  pose: null,          // {x, y, yaw}
  path: [],            // [[x, y], ...] metres, map frame
  names: {},           // material id -> name
  health: null,
  ws: null,
  connected: false,
  everConnected: false,
  reconnects: 0,
  frames: 0,
  latencies: [],       // ms, publication -> drawn, traversability grids
  drawnSeq: {},        // layer -> seq drawn last
  view: null,          // {scale, ox, oy}: CSS px per metre and the canvas offset
  hoverCell: null,
  pinned: false,
  explainBusy: false,
  explainNext: null,
  explainEnabled: true,
  dirty: true,
  wholeMap: false,     // the view: false = the known cells, true = the whole grid
  pendingLatency: [],  // [pub_ns, seq] waiting for the next paint
  drawnPending: undefined,
  connectedAt: 0,      // ms since the epoch
  plan: null,          // the newest map/plan reply for a goal set here or on another page
  planEnabled: true,   // the monitor can ask the service to plan
  goalMode: false,     // "set goal" on: a plain click sets the goal (else it pins a cell)
  goalAsked: null,     // [x, y]: the goal asked for, until its plan comes
  planError: null,     // why the last goal got no plan from the monitor (HTTP error)
};
window.__travmap = S;

const $ = (id) => document.getElementById(id);
const mapCanvas = $("map");
const ctx = mapCanvas.getContext("2d");

function nowMs() { return performance.timeOrigin + performance.now(); }

// --- connection ------------------------------------------------------------------

let backoff = 250;
function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/ws`);
  ws.binaryType = "arraybuffer";
  S.ws = ws;
  ws.onopen = () => {
    S.connected = true;
    S.connectedAt = nowMs();
    if (S.everConnected) S.reconnects += 1;
    S.everConnected = true;
    backoff = 250;
    ws.send(JSON.stringify({ type: "select", layer: S.layer }));
    showConn();
  };
  ws.onmessage = (ev) => {
    S.frames += 1;
    if (typeof ev.data === "string") onJson(JSON.parse(ev.data));
    else onLayer(ev.data);
  };
  ws.onclose = () => {
    S.connected = false;
    showConn();
    // The monitor went away (or restarted): try again, a little slower each time.
    setTimeout(connect, backoff);
    backoff = Math.min(backoff * 2, 4000);
  };
  ws.onerror = () => ws.close();
}

function showConn() {
  const el = $("conn");
  const svc = S.health ? S.health.service : "waiting";
  if (!S.connected) {
    el.textContent = "monitor unreachable, reconnecting…";
    el.className = "conn down";
  } else if (svc === "up") {
    el.textContent = "live";
    el.className = "conn up";
  } else if (svc === "silent") {
    el.textContent = "service silent (restarting?)";
    el.className = "conn warn";
  } else {
    el.textContent = "waiting for the service";
    el.className = "conn warn";
  }
}

function onJson(m) {
  switch (m.type) {
    case "hello":
      S.cm = m.colormaps;
      S.names = Object.assign({}, m.colormaps.materials);
      S.explainEnabled = m.explain;
      S.planEnabled = m.plan;
      showPlan();
      $("robot").textContent = m.robot;
      buildLayerButtons(m.layers);
      drawLegend();
      break;
    case "pose": S.pose = m; S.dirty = true; break;
    case "path": S.path = m.points; S.dirty = true; break;
    case "path_append": S.path.push(...m.points); S.dirty = true; break;
    case "plan": S.plan = m.plan; S.planError = null; S.goalAsked = null; showPlan(); S.dirty = true; break;
    case "health": S.health = m; showHealth(); showConn(); break;
    case "materials": S.names = m.names; drawLegend(); break;
    default: break;
  }
}

// --- layers ----------------------------------------------------------------------

function onLayer(buf) {
  const dv = new DataView(buf);
  const hl = dv.getUint32(0, true);
  const h = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, hl)));
  const [i0, i1, j0, j1] = h.window;
  const ww = j1 - j0, wh = i1 - i0, n = ww * wh;
  const spec = h.spec;
  let g = S.grids[h.layer];
  const sameSpec = g && g.spec.width === spec.width && g.spec.height === spec.height &&
    g.spec.origin_x === spec.origin_x && g.spec.origin_y === spec.origin_y &&
    g.spec.resolution === spec.resolution;
  if (!sameSpec || h.full) {
    if (!sameSpec) g = newGrid(spec);
    S.grids[h.layer] = g;
  }
  const plane = (name) => {
    const k = h.planes.indexOf(name);
    return k < 0 ? null : new Uint8Array(buf, 4 + hl + k * n, n);
  };
  const codes = plane("codes"), interp = plane("interpolated"), assumed = plane("assumed");
  for (let r = 0; r < wh; r++) {
    const at = (i0 + r) * g.w + j0;
    g.codes.set(codes.subarray(r * ww, (r + 1) * ww), at);
    if (interp) g.interp.set(interp.subarray(r * ww, (r + 1) * ww), at);
    if (assumed) g.assumed.set(assumed.subarray(r * ww, (r + 1) * ww), at);
  }
  g.seq = h.seq;
  g.pub_ns = h.pub_ns;
  if (h.full) g.bbox = null;
  growBBox(g, i0, i1, j0, j1);
  paintWindow(h.layer, g, i0, i1, j0, j1);
  // Latency counts grids published while connected (not the current map sent on connect).
  if (h.layer === "traversability" && h.pub_ns / 1e6 >= S.connectedAt) {
    S.pendingLatency.push([h.pub_ns, h.seq]);
  }
  if (h.layer === "traversability") S.drawnPending = h.seq;
  S.dirty = true;
  $("waiting").style.display = "none";
}

// The known cells' bounding box (grows with each window; the view zooms to it).
function growBBox(g, i0, i1, j0, j1) {
  let b = g.bbox;
  for (let i = i0; i < i1; i++) {
    const row = g.codes.subarray(i * g.w + j0, i * g.w + j1);
    let first = -1, last = -1;
    for (let k = 0; k < row.length; k++) if (row[k]) { if (first < 0) first = k; last = k; }
    if (first < 0) continue;
    if (!b) b = { i0: i, i1: i + 1, j0: j0 + first, j1: j0 + last + 1 };
    b.i0 = Math.min(b.i0, i); b.i1 = Math.max(b.i1, i + 1);
    b.j0 = Math.min(b.j0, j0 + first); b.j1 = Math.max(b.j1, j0 + last + 1);
  }
  g.bbox = b;
}

function newGrid(spec) {
  const w = spec.width, h = spec.height;
  const canvas = document.createElement("canvas");
  canvas.width = 2 * w;   // 2 x 2 pixels a cell: one of them marks an interpolated cell
  canvas.height = 2 * h;
  const c2 = canvas.getContext("2d");
  return { spec, w, h, codes: new Uint8Array(w * h), interp: new Uint8Array(w * h),
           assumed: new Uint8Array(w * h),
           seq: -1, pub_ns: 0, canvas, c2, img: c2.createImageData(2 * w, 2 * h) };
}

function colorsOf(layer) {
  return S.cm.layers[layer].colors;
}

// Per layer, the colour table as packed RGBA words (and lightened, for interpolated cells).
const packed = {};
function packedColors(layer) {
  if (packed[layer]) return packed[layer];
  const colors = colorsOf(layer);
  const little = new Uint8Array(new Uint32Array([1]).buffer)[0] === 1;
  const pack = (r, g, b) => (little ? ((255 << 24) | (b << 16) | (g << 8) | r) >>> 0
                                    : ((r << 24) | (g << 16) | (b << 8) | 255) >>> 0);
  const n = colors.length;
  const plain = new Uint32Array(n), light = new Uint32Array(n), dark = new Uint32Array(n);
  colors.forEach((c, k) => {
    plain[k] = pack(c[0], c[1], c[2]);
    light[k] = pack((c[0] + 255) >> 1, (c[1] + 255) >> 1, (c[2] + 255) >> 1);
    dark[k] = pack(c[0] >> 1, c[1] >> 1, c[2] >> 1);
  });
  packed[layer] = { plain, light, dark };
  return packed[layer];
}

// Colour the window's cells into the layer's offscreen image (north up), 2 x 2 pixels a
// cell; an interpolated cell has its top-left pixel lightened (a dotted texture), a cell
// whose friction is assumed its bottom-right pixel darkened.
function paintWindow(layer, g, i0, i1, j0, j1) {
  if (!S.cm) return;
  const { plain, light, dark } = packedColors(layer);
  if (!g.px32) g.px32 = new Uint32Array(g.img.data.buffer);
  const px = g.px32, W2 = 2 * g.w;
  const markInterp = layer === "traversability";
  for (let i = i0; i < i1; i++) {
    const top = 2 * (g.h - 1 - i) * W2, bottom = top + W2;
    const base = i * g.w;
    for (let j = j0; j < j1; j++) {
      const code = g.codes[base + j];
      const c = plain[code];
      const o = 2 * j;
      px[top + o] = markInterp && code !== 0 && g.interp[base + j] ? light[code] : c;
      px[top + o + 1] = c;
      px[bottom + o] = c;
      px[bottom + o + 1] = markInterp && code !== 0 && g.assumed[base + j] ? dark[code] : c;
    }
  }
  const x0 = 2 * j0, y0 = 2 * (g.h - i1);
  g.c2.putImageData(g.img, 0, 0, x0, y0, 2 * (j1 - j0), 2 * (i1 - i0));
}

function buildLayerButtons(names) {
  const nav = $("layers");
  nav.textContent = "";
  const shown = ["traversability", "slope", "friction", "material", "confidence"];
  const fit = document.createElement("button");
  fit.id = "fit";
  fit.textContent = S.wholeMap ? "zoom: whole grid" : "zoom: known cells";
  fit.title = "show the known cells or the whole grid";
  fit.onclick = () => { S.wholeMap = !S.wholeMap; fit.textContent = S.wholeMap ? "zoom: whole grid" : "zoom: known cells"; S.dirty = true; };
  for (const name of shown.filter((n) => names.includes(n))) {
    const b = document.createElement("button");
    b.textContent = name;
    b.dataset.layer = name;
    b.className = name === S.layer ? "on" : "";
    b.onclick = () => selectLayer(name);
    nav.appendChild(b);
  }
  nav.appendChild(fit);
  const goal = document.createElement("button");
  goal.id = "goal-mode";
  goal.className = "goal" + (S.goalMode ? " on" : "");
  goal.textContent = "set goal";
  goal.title = "on: a click on the map sets the goal and plans from the robot (shift-click always does)";
  goal.onclick = () => { S.goalMode = !S.goalMode; goal.className = "goal" + (S.goalMode ? " on" : ""); };
  nav.appendChild(goal);
}

function selectLayer(name) {
  S.layer = name;
  for (const b of $("layers").children) b.className = b.dataset.layer === name ? "on" : "";
  if (S.ws && S.connected) S.ws.send(JSON.stringify({ type: "select", layer: name }));
  drawLegend();
  S.dirty = true;
}

// --- drawing ---------------------------------------------------------------------

// The view: the known cells (and the robot) with a margin, or the whole grid.
function fitView(g) {
  const r = mapCanvas.getBoundingClientRect();
  const res = g.spec.resolution;
  const t = S.grids.traversability || g;
  let xmin = g.spec.origin_x, ymin = g.spec.origin_y;
  let xmax = xmin + g.spec.width * res, ymax = ymin + g.spec.height * res;
  if (!S.wholeMap && t.bbox) {
    const b = t.bbox, m = 2;  // metres of margin
    xmin = t.spec.origin_x + b.j0 * res - m; xmax = t.spec.origin_x + b.j1 * res + m;
    ymin = t.spec.origin_y + b.i0 * res - m; ymax = t.spec.origin_y + b.i1 * res + m;
    if (S.pose) {
      xmin = Math.min(xmin, S.pose.x - m); xmax = Math.max(xmax, S.pose.x + m);
      ymin = Math.min(ymin, S.pose.y - m); ymax = Math.max(ymax, S.pose.y + m);
    }
  }
  const pad = 12;
  const scale = Math.max(1e-6, Math.min((r.width - 2 * pad) / (xmax - xmin),
                                         (r.height - 2 * pad) / (ymax - ymin)));
  // The centre of the box at the centre of the canvas.
  const cx = (xmin + xmax) / 2, cy = (ymin + ymax) / 2;
  return { scale, cx, cy, spec: g.spec, cssW: r.width, cssH: r.height };
}

// world (m) -> CSS pixels in the canvas; and back. North (+y) is up.
function w2c(v, x, y) {
  return [v.cssW / 2 + (x - v.cx) * v.scale, v.cssH / 2 - (y - v.cy) * v.scale];
}
function c2w(v, cx, cy) {
  return [v.cx + (cx - v.cssW / 2) / v.scale, v.cy - (cy - v.cssH / 2) / v.scale];
}

// For tests and tools: where world point (x, y) is on the page (CSS px).
S.worldToPage = (x, y) => {
  if (!S.view) return null;
  const r = mapCanvas.getBoundingClientRect();
  const [cx, cy] = w2c(S.view, x, y);
  return [r.left + cx, r.top + cy];
};

function draw() {
  requestAnimationFrame(draw);
  if (!S.dirty) return;
  S.dirty = false;
  const dpr = window.devicePixelRatio || 1;
  const r = mapCanvas.getBoundingClientRect();
  if (mapCanvas.width !== Math.round(r.width * dpr) || mapCanvas.height !== Math.round(r.height * dpr)) {
    mapCanvas.width = Math.round(r.width * dpr);
    mapCanvas.height = Math.round(r.height * dpr);
  }
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, r.width, r.height);
  const g = S.grids[S.layer] || S.grids.traversability;
  if (!g) return;
  const v = fitView(g);
  S.view = v;
  ctx.imageSmoothingEnabled = false;
  const [x0, y0] = w2c(v, g.spec.origin_x, g.spec.origin_y + g.spec.height * g.spec.resolution);
  ctx.drawImage(g.canvas, x0, y0, g.spec.width * g.spec.resolution * v.scale,
                g.spec.height * g.spec.resolution * v.scale);
  drawPath(v);
  drawPlan(v);
  drawPose(v);
  drawHover(v);
  drawScaleBar(v);
  const t = nowMs();
  for (const [pub] of S.pendingLatency) S.latencies.push(t - pub / 1e6);
  if (S.drawnPending !== undefined) S.drawnSeq.traversability = S.drawnPending;
  if (S.latencies.length > 500) S.latencies.splice(0, S.latencies.length - 500);
  S.pendingLatency = [];
  S.drawnSeq[S.layer] = g.seq;
  document.body.dataset.seq = String(S.drawnSeq.traversability ?? -1);
  showPageStats();
}

function drawPath(v) {
  if (S.path.length < 2) return;
  ctx.beginPath();
  S.path.forEach(([x, y], k) => {
    const [cx, cy] = w2c(v, x, y);
    if (k === 0) ctx.moveTo(cx, cy); else ctx.lineTo(cx, cy);
  });
  ctx.strokeStyle = "#ffffff";
  ctx.lineWidth = 4;
  ctx.stroke();
  ctx.strokeStyle = "#1565c0";
  ctx.lineWidth = 2;
  ctx.stroke();
}

// The plan: a magenta line from the robot to the goal over a white one; the goal a ring.
const PLAN_COLOR = "#ff00ff";
function drawPlan(v) {
  const pts = S.plan && S.plan.found ? S.plan.waypoints : [];
  if (pts.length >= 2) {
    ctx.beginPath();
    pts.forEach(([x, y], k) => {
      const [cx, cy] = w2c(v, x, y);
      if (k === 0) ctx.moveTo(cx, cy); else ctx.lineTo(cx, cy);
    });
    ctx.lineJoin = "round";
    ctx.strokeStyle = "#ffffff";
    ctx.lineWidth = 7;
    ctx.stroke();
    ctx.strokeStyle = PLAN_COLOR;
    ctx.lineWidth = 4;
    ctx.stroke();
  }
  const goal = S.goalAsked || (S.plan && S.plan.goal);
  if (!goal) return;
  const [gx, gy] = w2c(v, goal[0], goal[1]);
  ctx.beginPath();
  ctx.arc(gx, gy, 7, 0, 2 * Math.PI);
  ctx.strokeStyle = "#ffffff";
  ctx.lineWidth = 5;
  ctx.stroke();
  ctx.strokeStyle = S.plan && S.plan.found && !S.goalAsked ? PLAN_COLOR : "#b71c1c";
  ctx.lineWidth = 2.5;
  ctx.stroke();
}

function drawPose(v) {
  if (!S.pose) return;
  const [cx, cy] = w2c(v, S.pose.x, S.pose.y);
  const a = -S.pose.yaw;  // canvas y points down
  const L = 14;
  ctx.save();
  ctx.translate(cx, cy);
  ctx.rotate(a);
  ctx.beginPath();
  ctx.moveTo(L, 0);
  ctx.lineTo(-L * 0.6, L * 0.55);
  ctx.lineTo(-L * 0.3, 0);
  ctx.lineTo(-L * 0.6, -L * 0.55);
  ctx.closePath();
  ctx.fillStyle = "#1565c0";
  ctx.strokeStyle = "#fff";
  ctx.lineWidth = 2;
  ctx.fill();
  ctx.stroke();
  ctx.restore();
}

function drawHover(v) {
  if (!S.hoverCell) return;
  const { i, j } = S.hoverCell;
  const res = v.spec.resolution;
  const [cx, cy] = w2c(v, v.spec.origin_x + j * res, v.spec.origin_y + (i + 1) * res);
  ctx.strokeStyle = S.pinned ? "#e91e63" : "#000";
  ctx.lineWidth = 2;
  ctx.strokeRect(cx, cy, Math.max(res * v.scale, 3), Math.max(res * v.scale, 3));
}

function niceLength(x) {
  const d = Math.pow(10, Math.floor(Math.log10(x)));
  for (const m of [5, 2, 1]) if (m * d <= x) return m * d;
  return d;
}

function drawScaleBar(v) {
  const m = niceLength((v.cssW / 5) / v.scale);
  const px = m * v.scale;
  const x = 14, y = v.cssH - 16;
  ctx.fillStyle = "#fffc";
  ctx.fillRect(x - 6, y - 20, px + 12, 28);
  ctx.strokeStyle = "#000";
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.moveTo(x, y - 5); ctx.lineTo(x, y); ctx.lineTo(x + px, y); ctx.lineTo(x + px, y - 5);
  ctx.stroke();
  ctx.fillStyle = "#000";
  ctx.font = "12px system-ui, sans-serif";
  ctx.fillText(`${m} m`, x + 2, y - 7);
}

function drawLegend() {
  if (!S.cm) return;
  const L = S.cm.layers[S.layer];
  const c = $("legend");
  const g2 = c.getContext("2d");
  g2.clearRect(0, 0, c.width, c.height);
  $("legend-title").textContent = `legend: ${L.title}${L.unit ? " (" + L.unit + ")" : ""}`;
  const extra = $("legend-extra");
  extra.textContent = "";
  const unk = `rgb(${S.cm.unknown.join(",")})`;
  if (L.categorical) {
    c.height = 4;
    const ids = Object.keys(S.names).map(Number).sort((a, b) => a - b);
    const rows = [`<span class="sw" style="background:${unk}"></span>none / unknown`];
    for (const id of ids) {
      const col = L.colors[1 + (id % S.cm.palette_size)];
      rows.push(`<span class="sw" style="background:rgb(${col.join(",")})"></span>${escapeHtml(S.names[id])} (id ${id})`);
    }
    if (!ids.length) rows.push('<span class="muted">names appear as the map learns them</span>');
    extra.innerHTML = rows.join("<br>");
    return;
  }
  c.height = 44;
  // One pixel per colour code: the bar is the table itself.
  const x0 = 2, w = S.cm.steps;
  for (let k = 0; k < w; k++) {
    const code = 1 + k;
    g2.fillStyle = `rgb(${L.colors[code].join(",")})`;
    g2.fillRect(x0 + k, 4, 1, 16);
  }
  g2.fillStyle = "#000";
  g2.font = "11px system-ui, sans-serif";
  g2.fillText(`${L.vmin}`, x0, 34);
  const right = `${L.vmax} ${L.unit}`;
  g2.fillText(right, x0 + w - g2.measureText(right).width, 34);
  const mid = (L.vmin + L.vmax) / 2;
  g2.fillText(`${mid}`, x0 + w / 2 - 8, 34);
  let html = `<span class="sw" style="background:${unk}"></span>unknown`;
  if (S.layer === "traversability") {
    html += ` &nbsp; <span class="sw interp"></span>interpolated (light dots)`;
    html += `<br><span class="sw assumed"></span>friction assumed, not seen (dark dots)`;
  }
  extra.innerHTML = html;
}

function escapeHtml(s) {
  return String(s).replace(/[&<>"]/g, (ch) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" })[ch]);
}

// --- hover and explain -------------------------------------------------------------

mapCanvas.addEventListener("mousemove", (ev) => { if (!S.pinned) hoverAt(ev); });
mapCanvas.addEventListener("click", (ev) => {
  if (ev.shiftKey || S.goalMode) { setGoal(ev); return; }  // a plain click still pins a cell
  S.pinned = false; hoverAt(ev); S.pinned = true; S.dirty = true;
});
mapCanvas.addEventListener("mouseleave", () => { if (!S.pinned) { S.hoverCell = null; S.dirty = true; } });

function hoverAt(ev) {
  const v = S.view;
  if (!v) return;
  const r = mapCanvas.getBoundingClientRect();
  const [x, y] = c2w(v, ev.clientX - r.left, ev.clientY - r.top);
  const j = Math.floor((x - v.spec.origin_x) / v.spec.resolution);
  const i = Math.floor((y - v.spec.origin_y) / v.spec.resolution);
  if (i < 0 || j < 0 || i >= v.spec.height || j >= v.spec.width) return;
  if (S.hoverCell && S.hoverCell.i === i && S.hoverCell.j === j) return;
  S.hoverCell = { i, j, x, y };
  S.dirty = true;
  explain(x, y);
}

// --- plan ---------------------------------------------------------------------------

// The clicked point (metres, map frame) is the goal; the monitor plans from the robot's
// pose (map/plan) and sends the reply to every page, this one included.
function setGoal(ev) {
  const v = S.view;
  if (!v) return;
  const r = mapCanvas.getBoundingClientRect();
  const [x, y] = c2w(v, ev.clientX - r.left, ev.clientY - r.top);
  if (!S.planEnabled) { S.planError = "this monitor cannot ask the service to plan"; showPlan(); return; }
  S.goalAsked = [x, y];
  S.planError = null;
  S.dirty = true;
  showPlan();
  fetch(`/api/plan?x=${x}&y=${y}`)
    .then((resp) => resp.json())
    .then((a) => {
      if (a && a.error) { S.planError = a.error; S.goalAsked = null; }
      else { S.plan = a; S.goalAsked = null; }
    })
    .catch((e) => { S.planError = `plan failed: ${e}`; S.goalAsked = null; })
    .finally(() => { showPlan(); S.dirty = true; });
}

function clearPlan() {
  S.plan = null; S.planError = null; S.goalAsked = null; S.dirty = true;
  showPlan();
  fetch("/api/plan?clear=1").catch(() => {});
}

function showPlan() {
  const el = $("plan");
  const p = S.plan;
  if (!S.planEnabled) { el.className = "muted"; el.textContent = "this monitor cannot plan (no map/plan)"; return; }
  el.className = "";
  let html;
  if (S.planError) html = `<span class="bad">${escapeHtml(S.planError)}</span>`;
  else if (S.goalAsked) html = `<span class="muted">planning to (${S.goalAsked[0].toFixed(2)}, ${S.goalAsked[1].toFixed(2)}) m…</span>`;
  else if (!p) { el.className = "muted"; el.textContent = "no goal set"; return; }
  else if (!p.found) html = `<span class="bad" data-field="reason">no path (${escapeHtml(p.code)}): ${escapeHtml(p.reason)}</span>`;
  else {
    const w = p.worst_cell;
    const rows = [
      ["goal", `(${fmt(p.goal[0], 2)}, ${fmt(p.goal[1], 2)}) m`],
      ["from", `(${fmt(p.start[0], 2)}, ${fmt(p.start[1], 2)}) m, the robot`],
      ["length", fmt(p.length_m, 2, " m")],
      ["cost", fmt(p.cost, 2)],
      ["worst cell", w ? `O ${w.occupancy} at (${fmt(w.x, 2)}, ${fmt(w.y, 2)})` : "-"],
      ["cells", String(p.waypoints.length)],
      ["radius", fmt(p.params.radius_m, 2, " m")],
      ["planned in", fmt(p.planning_ms, 1, " ms")],
    ];
    html = "<table>" + rows.map(([k, val]) => `<tr><td>${k}</td><td data-field="${k}">${val}</td></tr>`).join("") + "</table>" +
      '<div class="muted">cost: metres of free ground the path is worth (1 + w O / 100 a metre)</div>';
  }
  el.innerHTML = html + '<br><button id="plan-clear" type="button">clear</button>';
  $("plan-clear").onclick = clearPlan;
}

function explain(x, y) {
  if (!S.explainEnabled) {
    $("explain").textContent = "this monitor cannot ask the service (no map/explain)";
    return;
  }
  S.explainNext = [x, y];
  if (S.explainBusy) return;  // one question at a time; the newest waits
  S.explainBusy = true;
  const [qx, qy] = S.explainNext;
  S.explainNext = null;
  fetch(`/api/explain?x=${qx}&y=${qy}`)
    .then((r) => r.json())
    .then((a) => showExplain(a))
    .catch((e) => { $("explain").textContent = `explain failed: ${e}`; })
    .finally(() => {
      S.explainBusy = false;
      if (S.explainNext) explain(...S.explainNext);
    });
}

function fmt(v, digits, unit) {
  if (v === null || v === undefined) return '<span class="muted">unknown</span>';
  if (typeof v === "string") return escapeHtml(v);
  return v.toFixed(digits) + (unit || "");
}

function showExplain(a) {
  const el = $("explain");
  el.className = "";
  if (a.error) { el.innerHTML = `<span class="bad">${escapeHtml(a.error)}</span>`; return; }
  const f = a.fields;
  const rows = [
    ["cell", `i=${f.i} j=${f.j} (x ${fmt(f.x, 2)}, y ${fmt(f.y, 2)} m)`],
    ["cost O_trav", fmt(f.o_trav, 1) + ' <span class="muted">(0 free .. 100 lethal)</span>'],
    ["source", fmt(f.source)],
    ["alpha", fmt(f.alpha_deg, 1, " deg")],
    ["O_slope", fmt(f.o_slope, 1)],
    ["mu", fmt(f.mu, 3)],
    ["material", fmt(f.material)],
    ["O_friction", fmt(f.o_friction, 1)],
    ["confidence", fmt(f.confidence, 3)],
    ["age", fmt(f.age_s, 1, " s")],
  ];
  if (f.mu_assumed !== undefined && f.mu_assumed !== null) rows.push(["mu assumed", fmt(f.mu_assumed, 3)]);
  // Fields a newer service adds are shown as they are.
  const known = new Set(["i", "j", "x", "y", "o_trav", "source", "alpha_deg", "o_slope", "mu",
                         "material", "o_friction", "confidence", "age_s", "mu_assumed"]);
  for (const [k, v] of Object.entries(f)) {
    if (!known.has(k)) rows.push([escapeHtml(k), typeof v === "number" ? fmt(v, 3) : fmt(v)]);
  }
  el.innerHTML = "<table>" + rows.map(([k, v]) => `<tr><td>${k}</td><td data-field="${k}">${v}</td></tr>`).join("") + "</table>";
}

// --- health ------------------------------------------------------------------------

function showHealth() {
  const h = S.health;
  const el = $("health");
  el.className = "";
  const svc = h.nodes.travmap || Object.values(h.nodes)[0];
  const rows = [];
  const state = h.service === "up" ? '<span class="ok">up</span>' : `<span class="bad">${h.service}</span>`;
  rows.push(["service", `${state}${h.restarts ? ` &middot; restarted ${h.restarts}x` : ""}`]);
  if (svc) {
    const r = svc.rates, c = svc.counters, g = svc.gauges;
    const rate = (k) => (r[k] === undefined ? "-" : r[k].toFixed(1));
    rows.push(["rates /s", `scans ${rate("scans")} &middot; cam ${rate("frames_camera")} &middot; seg ${rate("frames_segmented")} &middot; grids ${rate("trav_updates")}`]);
    rows.push(["latency", `p50 ${fmt(g.scan_to_grid_ms_p50, 1, " ms")} &middot; p99 ${fmt(g.scan_to_grid_ms_p99, 1, " ms")}`]);
    rows.push(["drops", `${svc.drops} &middot; bad msgs ${c.bad_messages ?? "-"} &middot; errors ${c.errors ?? "-"}`]);
  }
  const v = h.vlm;
  const mats = v.materials.map((m) => `${escapeHtml(m.name)} ${m.mu.toFixed(2)}`).join(", ");
  rows.push(["VLM", `${v.requests ?? "-"} asked, ${v.failures ?? "-"} failed; last ${fmt(v.last_age_s, 0, " s")} ago (${fmt(v.last_latency_s, 1, " s")})`]);
  if (mats) rows.push(["materials", mats]);
  const fr = h.friction;
  rows.push(["friction", fr.stale ? '<span class="bad">stale</span>' : `fresh (map ${fmt(fr.map_age_s, 0, " s")} old)`]);
  const w = h.workers;
  const wl = Object.entries(w.items).map(([n, x]) => `${escapeHtml(n)}${x.alive ? "" : " (gone)"}${x.load === null ? "" : " load " + x.load.toFixed(2)}`).join(", ");
  rows.push(["workers", `${w.alive} alive${wl ? ": " + wl : ""}`]);
  el.innerHTML = "<table>" + rows.map(([k, val]) => `<tr><td>${k}</td><td>${val}</td></tr>`).join("") + "</table>";
}

function showPageStats() {
  const lat = S.latencies.slice(-100).sort((a, b) => a - b);
  const p = (q) => (lat.length ? lat[Math.min(lat.length - 1, Math.floor(q * lat.length))].toFixed(0) : "-");
  const g = S.grids.traversability;
  $("pagestats").className = "";
  $("pagestats").innerHTML = `grid seq ${g ? g.seq : "-"} &middot; publication &rarr; screen p50 ${p(0.5)} ms, p99 ${p(0.99)} ms` +
    (S.reconnects ? ` &middot; reconnected ${S.reconnects}x` : "");
}

window.addEventListener("resize", () => { S.dirty = true; });
setInterval(() => { showConn(); }, 1000);
fetch("/colormaps.json").then((r) => r.json()).then((cm) => { if (!S.cm) { S.cm = cm; drawLegend(); } });
connect();
requestAnimationFrame(draw);
