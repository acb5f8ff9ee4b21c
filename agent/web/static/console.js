// magicmap operator's console. Plain JS, no build step, nothing vendored.
// Everything shown is pushed by the agent over /ws (docs/web.md); actions go to /api/operator/.
"use strict";

const COLOURS = ["#e6194b", "#3cb44b", "#f58231", "#911eb4", "#42d4f4", "#f032e6", "#808000",
  "#008080", "#9a6324", "#000075"];
const EDGE_COLOURS = { odometry: "#5c8ddb", loop: "#d81b9b", join: "#ff8f00", operator: "#00a152" };

const mm = {
  // view: fleet-frame point at the centre of the map area and pixels per metre
  view: { cx: 0, cy: 0, scale: 6, fitted: false, moved: false },
  tiles: new Map(),        // "x:y" -> {canvas, png, x, y, size, res}
  graph: null, robots: {}, agents: {}, faults: [], map: null, hello: null,
  latencies: [],           // ms from the agent's rebuild to the tile drawn here (last 200)
  latencyN: 0,             // how many were measured in all
  cutMs: [],               // of that, ms the agent took to cut and encode the tiles (last 200)
  tilesDrawn: 0, messages: 0,
  selected: null, selectedTo: null, placed: null,
};
window.mm = mm;

const $ = (id) => document.getElementById(id);
// one canvas for the tiles and the graph drawn over them: each full-size canvas is a backing
// store of its own (~5 MB at 1400 x 860), and both are redrawn together anyway
const mapEl = $("map"), canvas = $("tiles"), svg = $("markers");
let robotColour = {};

// ---------------------------------------------------------------- view transform
function size() { return [mapEl.clientWidth, mapEl.clientHeight]; }
mm.worldToScreen = function (x, y) {
  const [w, h] = size(), v = mm.view;
  return [(x - v.cx) * v.scale + w / 2, h / 2 - (y - v.cy) * v.scale];
};
mm.screenToWorld = function (sx, sy) {
  const [w, h] = size(), v = mm.view;
  return [(sx - w / 2) / v.scale + v.cx, (h / 2 - sy) / v.scale + v.cy];
};

function fitTo(bounds) {
  const [x0, y0, x1, y1] = bounds, [w, h] = size();
  mm.view.cx = (x0 + x1) / 2; mm.view.cy = (y0 + y1) / 2;
  mm.view.scale = Math.max(0.2, Math.min(60, 0.92 * Math.min(w / (x1 - x0), h / (y1 - y0))));
  mm.view.fitted = true;
}

let drawQueued = false;
function redraw() {
  if (drawQueued) return;
  drawQueued = true;
  requestAnimationFrame(() => { drawQueued = false; drawAll(); });
}

function resizeCanvas(c) {
  const [w, h] = size(), d = window.devicePixelRatio || 1;
  if (c.width !== Math.round(w * d) || c.height !== Math.round(h * d)) {
    c.width = Math.round(w * d); c.height = Math.round(h * d);
  }
  const ctx = c.getContext("2d");
  ctx.setTransform(d, 0, 0, d, 0, 0);
  return ctx;
}

function drawAll() {
  const ctx = resizeCanvas(canvas);
  drawTiles(ctx); drawOverlay(ctx); drawRobots();
}

// ---------------------------------------------------------------- map tiles
function drawTiles(ctx) {
  const [w, h] = size();
  ctx.fillStyle = "#c8c8c8"; ctx.fillRect(0, 0, w, h);
  ctx.imageSmoothingEnabled = mm.view.scale * 0.1 < 2;
  for (const t of mm.tiles.values()) {
    if (!t.canvas) continue;
    const m = t.size * t.res;                       // tile side in metres
    const [sx, sy] = mm.worldToScreen(t.x * m, (t.y + 1) * m);  // top-left (north-west)
    const side = m * mm.view.scale;
    if (sx > w || sy > h || sx + side < 0 || sy + side < 0) continue;
    ctx.drawImage(t.canvas, sx, sy, side, side);
  }
}

function layers() {
  return { r: $("layer-r").checked, g: $("layer-g").checked, b: $("layer-b").checked };
}

// R occupancy (0 free, 128 unknown, 255 occupied), G navigation cost, B vertical cost
function colourise(rgba, L) {
  for (let i = 0; i < rgba.length; i += 4) {
    const r = rgba[i], g = rgba[i + 1], b = rgba[i + 2];
    let v = 200;
    if (L.r) v = r <= 128 ? 255 - r * 55 / 128 : 200 - (r - 128) * 200 / 127;
    let R = v, G = v, B = v;
    if (L.g && g > 0) { const a = 0.65 * g / 255; R = R * (1 - a) + 30 * a; G = G * (1 - a) + 90 * a; B = B * (1 - a) + 230 * a; }
    if (L.b && b > 0) { const a = 0.75 * b / 255; R = R * (1 - a) + 240 * a; G = G * (1 - a) + 120 * a; B = B * (1 - a) + 0 * a; }
    rgba[i] = R; rgba[i + 1] = G; rgba[i + 2] = B; rgba[i + 3] = 255;
  }
}

// Tiles are painted one at a time from a queue (newest request per tile): a page that joins
// gets every tile at once, and painting them all concurrently would hold every tile's decoded
// bitmap and pixel copy alive together (~0.75 MB each) until the next garbage collection.
const paintQueue = new Map();   // "x:y" -> {t, stamp}
let painting = false;

function queuePaint(t, stamp) {
  const k = t.x + ":" + t.y, prev = paintQueue.get(k);
  paintQueue.delete(k);         // re-queued at the end, keeping the older stamp to measure from
  paintQueue.set(k, { t, stamp: prev && prev.stamp ? prev.stamp : stamp });
  if (!painting) drainPaints();
}

async function drainPaints() {
  painting = true;
  try {
    while (paintQueue.size) {
      const [k, job] = paintQueue.entries().next().value;
      paintQueue.delete(k);
      if (mm.tiles.get(k) !== job.t || !job.t.png) continue;   // removed meanwhile
      try { await paintTile(job.t, job.stamp); } catch (e) { console.warn("tile", k, e); }
    }
  } finally { painting = false; }
}

async function paintTile(t, stamp) {
  const bytes = Uint8Array.from(atob(t.png), (c) => c.charCodeAt(0));
  const bmp = await createImageBitmap(new Blob([bytes], { type: "image/png" }));
  if (!t.canvas) { t.canvas = document.createElement("canvas"); }
  if (t.canvas.width !== bmp.width || t.canvas.height !== bmp.height) {
    t.canvas.width = bmp.width; t.canvas.height = bmp.height;
  }
  const ctx = t.canvas.getContext("2d", { willReadFrequently: true });
  ctx.drawImage(bmp, 0, 0); bmp.close();
  const img = ctx.getImageData(0, 0, t.canvas.width, t.canvas.height);
  colourise(img.data, layers());
  ctx.putImageData(img, 0, 0);
  if (stamp) {
    mm.latencies.push(Date.now() - stamp * 1000); mm.latencyN++;
    if (mm.latencies.length > 200) mm.latencies.shift();
  }
  mm.tilesDrawn++;
  redraw();
}

function onTile(msg) {
  const k = msg.x + ":" + msg.y;
  if (msg.png === null) { mm.tiles.delete(k); redraw(); return; }
  let t = mm.tiles.get(k);
  if (!t) { t = { x: msg.x, y: msg.y }; mm.tiles.set(k, t); }
  t.png = msg.png; t.size = msg.size; t.res = msg.resolution;
  queuePaint(t, msg.replay ? null : msg.stamp);
}

function recolourAll() { for (const t of mm.tiles.values()) if (t.png) queuePaint(t, null); }

// ---------------------------------------------------------------- graph and paths
function colourOf(robot) {
  if (!(robot in robotColour)) robotColour[robot] = COLOURS[Object.keys(robotColour).length % COLOURS.length];
  return robotColour[robot];
}

function drawPaths(ctx) {
  if (!$("layer-paths").checked) return;
  for (const [robot, r] of Object.entries(mm.robots)) {
    if (!r.path || r.path.length < 2) continue;
    ctx.strokeStyle = colourOf(robot); ctx.lineWidth = 3; ctx.globalAlpha = 0.85;
    ctx.beginPath();
    r.path.forEach(([x, y], i) => { const [sx, sy] = mm.worldToScreen(x, y); i ? ctx.lineTo(sx, sy) : ctx.moveTo(sx, sy); });
    ctx.stroke(); ctx.globalAlpha = 1;
  }
}

function drawOverlay(ctx) {  // over the tiles just drawn
  const g = mm.graph;
  if (!g || !$("layer-graph").checked) { drawPaths(ctx); return; }
  const pts = g.nodes.map((n) => mm.worldToScreen(n.pose[0], n.pose[1]));
  for (const e of g.edges) {
    const a = pts[e.frm], b = pts[e.to];
    ctx.setLineDash(e.enabled ? [] : [4, 3]);
    ctx.strokeStyle = e.enabled ? (EDGE_COLOURS[e.class] || "#555") : "#888";
    ctx.lineWidth = e.class === "join" ? 3 : (e.class === "odometry" ? 1 : 1.6);
    ctx.globalAlpha = e.class === "loop" ? 0.55 : 0.9;
    ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
  }
  ctx.globalAlpha = 1;
  ctx.setLineDash([]);
  drawPaths(ctx);
  g.nodes.forEach((n, i) => {
    const [sx, sy] = pts[i];
    ctx.fillStyle = colourOf(n.robot);
    ctx.beginPath(); ctx.arc(sx, sy, 2.5, 0, 2 * Math.PI); ctx.fill();
    if (n.locked) { ctx.strokeStyle = "#222"; ctx.lineWidth = 1; ctx.beginPath(); ctx.arc(sx, sy, 4.5, 0, 2 * Math.PI); ctx.stroke(); }
  });
  for (const f of g.fixes) {   // operator-fixed poses: a green pin
    const [sx, sy] = mm.worldToScreen(f.pose[0], f.pose[1]);
    ctx.strokeStyle = f.enabled ? "#00a152" : "#888"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(sx, sy); ctx.lineTo(sx, sy - 14); ctx.stroke();
    ctx.fillStyle = f.enabled ? "#00a152" : "#888"; ctx.beginPath(); ctx.arc(sx, sy - 16, 4, 0, 2 * Math.PI); ctx.fill();
  }
  for (const [sid, style] of [[mm.selected, "#000"], [mm.selectedTo, "#00a152"]]) {
    const i = sid ? g.nodes.findIndex((n) => n.id === sid) : -1;
    if (i < 0) continue;
    ctx.strokeStyle = style; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.arc(pts[i][0], pts[i][1], 8, 0, 2 * Math.PI); ctx.stroke();
  }
  if (mm.placed) {
    const [sx, sy] = mm.worldToScreen(mm.placed[0], mm.placed[1]);
    ctx.strokeStyle = "#00a152"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(sx - 8, sy); ctx.lineTo(sx + 8, sy); ctx.moveTo(sx, sy - 8); ctx.lineTo(sx, sy + 8); ctx.stroke();
  }
}

// ---------------------------------------------------------------- robots (SVG markers)
const SVGNS = "http://www.w3.org/2000/svg";
function drawRobots() {
  const seen = new Set();
  for (const [robot, r] of Object.entries(mm.robots)) {
    if (!r.pose) continue;
    seen.add(robot);
    let g = svg.querySelector(`g.robot[data-robot="${CSS.escape(robot)}"]`);
    if (!g) {
      g = document.createElementNS(SVGNS, "g");
      g.setAttribute("class", "robot"); g.setAttribute("data-robot", robot);
      const heading = document.createElementNS(SVGNS, "path");
      heading.setAttribute("class", "robot-heading");
      const dot = document.createElementNS(SVGNS, "circle");
      dot.setAttribute("class", "robot-dot"); dot.setAttribute("r", "6");
      const label = document.createElementNS(SVGNS, "text");
      label.setAttribute("class", "robot-label"); label.textContent = robot;
      g.append(heading, dot, label); svg.append(g);
    }
    const [sx, sy] = mm.worldToScreen(r.pose[0], r.pose[1]);
    const th = r.pose[2], c = colourOf(robot);
    const dot = g.querySelector("circle");
    dot.setAttribute("cx", sx); dot.setAttribute("cy", sy);
    dot.setAttribute("fill", c); dot.setAttribute("stroke", "#fff"); dot.setAttribute("stroke-width", "2");
    const hx = sx + 16 * Math.cos(th), hy = sy - 16 * Math.sin(th);
    const p = g.querySelector("path");
    p.setAttribute("d", `M${sx},${sy}L${hx},${hy}`); p.setAttribute("stroke", c); p.setAttribute("stroke-width", "3");
    const t = g.querySelector("text");
    t.setAttribute("x", sx + 9); t.setAttribute("y", sy - 9); t.setAttribute("fill", "#111");
    g.dataset.x = r.pose[0]; g.dataset.y = r.pose[1];
  }
  for (const g of svg.querySelectorAll("g.robot")) if (!seen.has(g.dataset.robot)) g.remove();
}

function robotsTable() {
  const tb = $("robots").tBodies[0]; tb.textContent = "";
  for (const [robot, r] of Object.entries(mm.robots).sort()) {
    const tr = tb.insertRow();
    const sw = document.createElement("span"); sw.className = "swatch"; sw.style.background = colourOf(robot);
    const c0 = tr.insertCell(); c0.append(sw, robot);
    tr.insertCell().textContent = r.pose ? `${r.pose[0].toFixed(2)}, ${r.pose[1].toFixed(2)}, ${(r.pose[2] * 180 / Math.PI).toFixed(1)}°` : "not placed";
    tr.insertCell().textContent = r.submap;
  }
}

// ---------------------------------------------------------------- agents and faults
function agentsTable() {
  const tb = $("agents").tBodies[0]; tb.textContent = "";
  for (const [id, a] of Object.entries(mm.agents).sort()) {
    const tr = tb.insertRow();
    tr.className = a.link === "cut off" ? "cut" : a.link;
    tr.dataset.agent = id;
    tr.insertCell().textContent = id + (a.master ? " (master)" : "");
    const l = tr.insertCell(); l.className = "link"; l.textContent = a.link;
    tr.insertCell().textContent = a.last_heard_s == null ? "-" : `${a.last_heard_s.toFixed(1)} s`;
    const t = tr.insertCell();
    if (a.traffic_kbit_s) {
      const tot = a.traffic_kbit_s_total, bud = a.budget_kbit_s;
      const bar = document.createElement("span"); bar.className = "bar";
      const fill = document.createElement("i"); fill.style.width = Math.min(100, 100 * tot / bud) + "%";
      if (tot > bud) fill.className = "over";
      bar.append(fill);
      const tc = a.traffic_kbit_s;
      t.append(bar, ` ${tot.toFixed(1)}/${bud.toFixed(0)} (C ${tc.CONTROL.toFixed(1)} P ${tc.POSE.toFixed(1)} G ${tc.GRID.toFixed(1)})`);
    } else t.textContent = "-";
    tr.insertCell().textContent = a.store_bytes != null ? `${(a.store_bytes / 1e6).toFixed(1)} MB, ${a.store_items}` : "-";
    const c = a.cycle;
    tr.insertCell().textContent = c ? `opt ${c.optimize_s.median_ms} match ${c.match_s.median_ms} build ${c.build_s.median_ms}` : "-";
  }
}

function faultsList(msg) {
  mm.faults = msg.rules;
  const ul = $("faults"); ul.textContent = "";
  if (!msg.rules.length) { const li = document.createElement("li"); li.className = "none"; li.textContent = "none"; ul.append(li); }
  const outages = [];
  for (const r of msg.rules) {
    const li = document.createElement("li");
    li.className = r.active ? "active" : "";
    li.textContent = `${r.kind}: ${r.what}, ${r.start_s}-${r.end_s == null ? "end" : r.end_s} s${r.active ? " (ACTIVE)" : ""}`;
    ul.append(li);
    if (r.active && (r.kind === "link_down" || r.kind === "partition")) outages.push(r.what);
  }
  const b = $("banner");
  b.hidden = outages.length === 0;
  b.textContent = outages.length ? "OUTAGE: " + outages.join("; ") + ` (t = ${msg.clock.toFixed(0)} s)` : "";
}

// ---------------------------------------------------------------- graph side panel
function graphPanel() {
  const g = mm.graph;
  const c = g.classes;
  $("graph-counts").textContent = `${g.nodes.length} submaps, odometry ${c.odometry || 0}, loop closures ${c.loop || 0}, joins ${c.join || 0}, operator ${(c.operator || 0) + g.fixes.length}, gps ${g.gps}, lockdowns ${g.lockdowns}, disabled ${g.disabled.length}`;
  for (const sel of [$("op-submap"), $("op-to")]) {
    const keep = sel.value;
    const ids = g.nodes.map((n) => n.id);
    if (sel.options.length !== ids.length || [...sel.options].some((o, i) => o.value !== ids[i])) {
      sel.textContent = "";
      for (const id of ids) { const o = document.createElement("option"); o.value = o.textContent = id; sel.append(o); }
      if (ids.includes(keep)) sel.value = keep;
    }
  }
  const ul = $("constraints"); ul.textContent = "";
  const showOdo = $("list-odometry").checked;
  const rows = g.edges.filter((e) => showOdo || e.class !== "odometry").map((e) => ({ id: e.id, cls: e.class, enabled: e.enabled }))
    .concat(g.fixes.map((f) => ({ id: f.id, cls: "operator fix", enabled: f.enabled })));
  for (const r of rows) {
    const li = document.createElement("li"); li.className = r.enabled ? "" : "off"; li.dataset.id = r.id;
    const s = document.createElement("span"); s.textContent = `${r.id} (${r.cls})`;
    const btn = document.createElement("button"); btn.textContent = r.enabled ? "disable" : "enable";
    btn.addEventListener("click", () => switchConstraint(r.id, !r.enabled));
    li.append(s, btn); ul.append(li);
  }
}

// ---------------------------------------------------------------- operator actions
function token() {
  const t = $("token").value.trim();
  if (t) sessionStorage.setItem("mm-token", t);
  return t;
}

function result(text, ok, id) {
  const el = $("op-result"); el.textContent = text; el.className = ok ? "ok" : "err";
  if (id) el.dataset.id = id; else delete el.dataset.id;
}

async function post(path, body) {
  const resp = await fetch(path, {
    method: "POST", headers: { "Content-Type": "application/json", "Authorization": "Bearer " + token() },
    body: body === undefined ? "{}" : JSON.stringify(body),
  });
  let data = {};
  try { data = await resp.json(); } catch (e) { data = { error: resp.statusText }; }
  return [resp, data];
}

function nodeById(id) { return mm.graph ? mm.graph.nodes.find((n) => n.id === id) : null; }

function tool() { return $("tool-between").checked ? "between" : "fix"; }

function fillRelative() {
  const a = nodeById($("op-submap").value), b = nodeById($("op-to").value);
  if (!a || !b) return;
  const [xa, ya, ta] = a.pose, [xb, yb, tb] = b.pose, c = Math.cos(ta), s = Math.sin(ta);
  const dx = xb - xa, dy = yb - ya;
  $("op-x").value = (c * dx + s * dy).toFixed(3); $("op-y").value = (-s * dx + c * dy).toFixed(3);
  $("op-t").value = (((tb - ta) * 180 / Math.PI + 540) % 360 - 180).toFixed(2);
}

async function sendConstraint() {
  const n = (id) => Number($(id).value);
  const common = { sigma_m: n("op-sigma"), sigma_deg: n("op-sigma-deg") };
  const body = tool() === "fix"
    ? { type: "fix", submap: $("op-submap").value, pose: [n("op-x"), n("op-y"), n("op-t")], ...common }
    : { type: "between", from: $("op-submap").value, to: $("op-to").value, z: [n("op-x"), n("op-y"), n("op-t")], ...common };
  const [resp, data] = await post("/api/operator/constraints", body);
  if (resp.ok) { result(`sent ${data.id}`, true, data.id); mm.placed = null; redraw(); }
  else result(`${resp.status}: ${data.error}`, false);
}

async function switchConstraint(id, enabled) {
  const [resp, data] = await post(`/api/operator/constraints/${encodeURIComponent(id)}/${enabled ? "enable" : "disable"}`);
  if (resp.ok) result(`${id} ${enabled ? "enabled" : "disabled"}`, true, id);
  else result(`${resp.status}: ${data.error}`, false);
}

// ---------------------------------------------------------------- input: pan, zoom, pick
let drag = null;
mapEl.addEventListener("mousedown", (ev) => { drag = { x: ev.clientX, y: ev.clientY, moved: false }; });
window.addEventListener("mousemove", (ev) => {
  const r = mapEl.getBoundingClientRect();
  const [wx, wy] = mm.screenToWorld(ev.clientX - r.left, ev.clientY - r.top);
  $("cursor").textContent = `${wx.toFixed(2)}, ${wy.toFixed(2)} m`;
  if (!drag) return;
  const dx = ev.clientX - drag.x, dy = ev.clientY - drag.y;
  if (Math.abs(dx) + Math.abs(dy) > 3) { drag.moved = true; mapEl.classList.add("dragging"); }
  if (drag.moved) {
    mm.view.cx -= dx / mm.view.scale; mm.view.cy += dy / mm.view.scale; mm.view.moved = true;
    drag.x = ev.clientX; drag.y = ev.clientY; redraw();
  }
});
window.addEventListener("mouseup", (ev) => {
  if (drag && !drag.moved && ev.target.closest && ev.target.closest("#map")) pick(ev);
  drag = null; mapEl.classList.remove("dragging");
});
mapEl.addEventListener("wheel", (ev) => {
  ev.preventDefault();
  const r = mapEl.getBoundingClientRect(), sx = ev.clientX - r.left, sy = ev.clientY - r.top;
  const [wx, wy] = mm.screenToWorld(sx, sy);
  mm.view.scale = Math.max(0.2, Math.min(200, mm.view.scale * Math.exp(-ev.deltaY * 0.0015)));
  const [nx, ny] = mm.screenToWorld(sx, sy);
  mm.view.cx += wx - nx; mm.view.cy += wy - ny; mm.view.moved = true; redraw();
}, { passive: false });

function pick(ev) {
  const r = mapEl.getBoundingClientRect(), sx = ev.clientX - r.left, sy = ev.clientY - r.top;
  const g = mm.graph;
  let best = null, bestD = 8;
  if (g) g.nodes.forEach((n) => {
    const [px, py] = mm.worldToScreen(n.pose[0], n.pose[1]);
    const d = Math.hypot(px - sx, py - sy);
    if (d < bestD) { bestD = d; best = n; }
  });
  if (best && !ev.shiftKey) {   // a node: select it (second pick = "to" for a relative one)
    if (tool() === "between" && mm.selected && mm.selected !== best.id) { mm.selectedTo = best.id; $("op-to").value = best.id; fillRelative(); }
    else { mm.selected = best.id; $("op-submap").value = best.id; if (tool() === "fix") { $("op-t").value = (best.pose[2] * 180 / Math.PI).toFixed(2); } }
    redraw(); return;
  }
  if (tool() === "fix") {        // empty map: place the marker where the submap truly is
    const [wx, wy] = mm.screenToWorld(sx, sy);
    mm.placed = [wx, wy];
    $("op-x").value = wx.toFixed(3); $("op-y").value = wy.toFixed(3);
    const n = nodeById($("op-submap").value);
    if (n && $("op-t").value === "") $("op-t").value = (n.pose[2] * 180 / Math.PI).toFixed(2);
    redraw();
  }
}

for (const id of ["layer-r", "layer-g", "layer-b"]) $(id).addEventListener("change", recolourAll);
for (const id of ["layer-graph", "layer-paths"]) $(id).addEventListener("change", redraw);
$("list-odometry").addEventListener("change", () => mm.graph && graphPanel());
$("op-send").addEventListener("click", sendConstraint);
$("op-submap").addEventListener("change", () => { mm.selected = $("op-submap").value; if (tool() === "between") fillRelative(); redraw(); });
$("op-to").addEventListener("change", () => { mm.selectedTo = $("op-to").value; fillRelative(); redraw(); });
for (const id of ["tool-fix", "tool-between"]) $(id).addEventListener("change", () => {
  document.body.classList.toggle("tool-between", tool() === "between");
  $("op-hint").textContent = tool() === "fix"
    ? "Pick a submap (or click a node), then click the map where its origin truly is."
    : "Pick two submaps (click two nodes); edit the relative pose of the second in the first's frame.";
  if (tool() === "between") fillRelative();
});
window.addEventListener("resize", redraw);

// ---------------------------------------------------------------- the push channel
function handle(msg) {
  mm.messages++;
  switch (msg.type) {
    case "hello":
      mm.hello = msg;
      $("who").textContent = `${msg.agent} · fleet ${msg.fleet}`; break;
    case "map":
      mm.map = msg;
      if (msg.cut_s != null && !msg.replay) { mm.cutMs.push(msg.cut_s * 1000); if (mm.cutMs.length > 200) mm.cutMs.shift(); }
      if (!mm.view.moved) { fitTo(msg.bounds); redraw(); }  // follow the map until panned
      break;
    case "tile": onTile(msg); break;
    case "graph": mm.graph = msg; graphPanel(); redraw(); break;
    case "robots":  // poses often; paths with some of them (a robot without one keeps its own)
      for (const [r, v] of Object.entries(msg.robots)) {
        if (!v.path && mm.robots[r]) v.path = mm.robots[r].path;
      }
      mm.robots = msg.robots; robotsTable(); redraw(); break;
    case "agents": mm.agents = msg.agents; mm.console = msg.console; agentsTable(); break;
    case "faults": faultsList(msg); break;
  }
}

let backoff = 500;
function connect() {
  const ws = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws");
  ws.onopen = () => { backoff = 500; $("conn").textContent = "live"; $("conn").className = "up"; };
  ws.onmessage = (ev) => { try { handle(JSON.parse(ev.data)); } catch (e) { console.error(e); } };
  ws.onclose = () => {
    $("conn").textContent = "disconnected, retrying"; $("conn").className = "down";
    setTimeout(connect, backoff); backoff = Math.min(10000, backoff * 2);
  };
}

(function init() {
  const m = /(?:^|[#&])token=([^&]+)/.exec(location.hash);
  if (m) {
    sessionStorage.setItem("mm-token", decodeURIComponent(m[1]));
    history.replaceState(null, "", location.pathname + location.search);
  }
  $("token").value = sessionStorage.getItem("mm-token") || "";
  connect();
})();
