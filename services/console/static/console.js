// The lab console's page: draws what the console pushes over /ws (services/console/web.py)
// and sends the buttons' requests. Everything shown comes from the console; nothing is fetched
// from anywhere else. Text from the bus goes in with textContent only.
"use strict";

const WINDOW_S = 60;
const COLORS = { box: "#cc9959", robot1: "#3373e6", robot2: "#e65933", truth: "#bbbbbb", path: "#11aa11",
                 fix: "rgba(150, 50, 200, ", estimate: "#111", force: "#e11", workspace: "#999", geofence: "#d33" };
let series = [];
let geometry = null;
let points = [];       // per series: [[t, v], ...]
let frame = null;      // the latest push
let drawPending = false;

const $ = (id) => document.getElementById(id);

function connect() {
  const ws = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws");
  ws.onopen = () => { $("link").textContent = "live"; $("link").className = "link up"; };
  ws.onclose = () => {
    $("link").textContent = "no connection to the console: retrying"; $("link").className = "link down";
    setTimeout(connect, 1000);
  };
  ws.onmessage = (event) => {
    const msg = JSON.parse(event.data);
    if (msg.type === "hello") {
      series = msg.series; geometry = msg.geometry; points = series.map(() => []);
      return;
    }
    takeCharts(msg.charts);
    frame = msg;
    if (msg.health) showHealth(msg.health);
    if (msg.recordings) showRecordings(msg.recordings);
    showState(msg);
    if (!drawPending) { drawPending = true; requestAnimationFrame(draw); }
  };
}

function takeCharts(charts) {
  if (!charts) return;
  if (charts.reset) points = series.map(() => []);
  for (const [t, s, v] of charts.points) points[s].push([t, v]);
  const oldest = (frame ? frame.t : Date.now() / 1000) - WINDOW_S;
  for (const p of points) { let i = 0; while (i < p.length && p[i][0] < oldest) i++; if (i) p.splice(0, i); }
}

function showState(msg) {
  const c = msg.control || {};
  $("mode-name").textContent = c.mode || "—";
  $("mode-reason").textContent = c.reason ? `(${c.reason})` : "";
  const e = msg.estop || {};
  const el = $("estop-state");
  const holders = Object.entries(e.holders || {}).map(([h, on]) => `${h}: ${on ? "engaged" : "released"}`).join(", ");
  if (e.engaged === true) { el.className = "estop-state engaged"; el.textContent = `E-STOP ENGAGED: ${e.reason}`; }
  else if (e.engaged === false) { el.className = "estop-state released"; el.textContent = `e-stop released (${holders})`; }
  else { el.className = "estop-state unknown"; el.textContent = `e-stop unknown: ${e.reason || ""}`; }
  el.dataset.engaged = String(e.engaged);
}

function cell(row, text, cls) {
  const td = document.createElement("td");
  td.textContent = text === null || text === undefined ? "—" : String(text);
  if (cls) td.className = cls;
  row.appendChild(td);
  return td;
}

function showHealth(rows) {
  const body = $("health").tBodies[0];
  body.replaceChildren();
  for (const r of rows) {
    const tr = document.createElement("tr");
    tr.dataset.service = r.service;
    tr.dataset.up = String(r.up);
    if (!r.up) tr.className = "down";
    cell(tr, r.service);
    cell(tr, r.up ? "up" : "down");
    cell(tr, r.health ? r.health + (r.old ? " (old)" : "") : null, r.health || "");
    cell(tr, r.rate_hz === null ? null : `${r.rate_hz}/s`);
    cell(tr, r.uptime_s === null || r.uptime_s === undefined ? null : `${Math.round(r.uptime_s)} s`);
    cell(tr, r.secure === null || r.secure === undefined ? null : (r.secure ? "yes" : "NO"));
    cell(tr, Object.entries(r.counters || {}).filter(([, v]) => v).map(([k, v]) => `${k} ${v}`).join(", "));
    cell(tr, r.error);
    body.appendChild(tr);
  }
}

function link(td, href, text) {
  const a = document.createElement("a");
  a.href = href; a.textContent = text;
  td.appendChild(a);
  td.appendChild(document.createTextNode(" "));
}

function showRecordings(rows) {
  const body = $("recordings").tBodies[0];
  body.replaceChildren();
  for (const r of rows) {
    const tr = document.createElement("tr");
    tr.dataset.file = r.file;
    cell(tr, r.file);
    cell(tr, r.state);
    cell(tr, r.bytes === null || r.bytes === undefined ? null : (r.bytes / 1e6).toFixed(2));
    cell(tr, r.duration_s);
    cell(tr, r.messages);
    cell(tr, r.lost);
    const td = cell(tr, "");
    if (r.available) {
      link(td, "/recordings/" + encodeURIComponent(r.file), "download");
      link(td, "/reports/" + encodeURIComponent(r.file), "report");
    }
    body.appendChild(tr);
  }
}

// --- the map ---------------------------------------------------------------------------------

function draw() {
  drawPending = false;
  if (!frame || !geometry) return;
  drawMap(frame.map);
  drawCharts();
}

function drawMap(map) {
  const canvas = $("map");
  const g = canvas.getContext("2d");
  const [hx, hy] = geometry.workspace_half_m;
  const margin = map.geofence_m + 0.3;
  const scale = Math.min(canvas.width / (2 * (hx + margin)), canvas.height / (2 * (hy + margin)));
  g.setTransform(1, 0, 0, 1, 0, 0);
  g.clearRect(0, 0, canvas.width, canvas.height);
  g.setTransform(scale, 0, 0, -scale, canvas.width / 2, canvas.height / 2);  // metres, y up
  const px = 1 / scale;
  g.lineWidth = px;
  g.strokeStyle = "#eee";
  for (let x = -Math.floor(hx); x <= hx; x++) line(g, [[x, -hy], [x, hy]]);
  for (let y = -Math.floor(hy); y <= hy; y++) line(g, [[-hx, y], [hx, y]]);
  g.strokeStyle = COLORS.workspace; g.lineWidth = 2 * px;
  g.strokeRect(-hx, -hy, 2 * hx, 2 * hy);
  g.strokeStyle = COLORS.geofence; g.setLineDash([6 * px, 4 * px]); g.lineWidth = px;
  g.strokeRect(-hx - map.geofence_m, -hy - map.geofence_m, 2 * (hx + map.geofence_m), 2 * (hy + map.geofence_m));
  g.setLineDash([]);
  if (map.path) { g.strokeStyle = COLORS.path; g.lineWidth = 3 * px; line(g, map.path.points, map.path.closed); }
  for (const [name, trail] of Object.entries(map.trails)) {
    const body = name.split("/").pop();
    g.strokeStyle = name.startsWith("truth/") ? COLORS.truth : (COLORS[body] || "#888");
    g.lineWidth = 1.5 * px;
    line(g, trail);
  }
  for (const [x, y, age] of map.fixes) {
    g.fillStyle = COLORS.fix + Math.max(0.15, 0.8 * (1 - age)) + ")";
    dot(g, x, y, 3 * px);
  }
  g.fillStyle = COLORS.estimate;
  for (const [x, y] of map.estimates) dot(g, x, y, 2 * px);
  const names = Object.keys(map.bodies).sort((a, b) => (b.startsWith("truth/") - a.startsWith("truth/")));
  for (const name of names) {
    const p = map.bodies[name];
    const body = name.split("/").pop();
    const truth = name.startsWith("truth/");
    const size = body === "box" ? geometry.box_m : geometry.robot_m;
    g.save();
    g.translate(p.x, p.y); g.rotate(p.theta);
    if (truth) { g.strokeStyle = "#777"; g.lineWidth = 1.5 * px; g.setLineDash([3 * px, 2 * px]); g.strokeRect(-size[0] / 2, -size[1] / 2, size[0], size[1]); }
    else {
      g.fillStyle = COLORS[body] || "#888"; g.globalAlpha = p.stale ? 0.35 : 0.9;
      g.fillRect(-size[0] / 2, -size[1] / 2, size[0], size[1]);
      if (body !== "box") { g.fillStyle = "#fff"; dot(g, size[0] / 3, 0, 3 * px); }  // its front
    }
    g.restore();
  }
  for (const plate of Object.values(map.plates)) {
    g.save();
    g.translate(plate.x, plate.y); g.rotate(plate.theta);
    g.strokeStyle = "#333"; g.lineWidth = 4 * px;
    line(g, [[0, -geometry.plate_width_m / 2], [0, geometry.plate_width_m / 2]]);
    if (plate.force_n !== null && plate.force_n !== undefined) {
      const len = plate.force_n / 100;  // a 50 N push: half a metre, as in the Foxglove scene
      g.strokeStyle = COLORS.force; g.fillStyle = COLORS.force; g.lineWidth = 3 * px;
      line(g, [[0, 0], [len, 0]]);
      const head = Math.sign(len) * Math.min(0.12, Math.abs(len) / 2);
      g.beginPath(); g.moveTo(len, 0); g.lineTo(len - head, 0.06); g.lineTo(len - head, -0.06); g.closePath(); g.fill();
    }
    g.restore();
  }
}

function line(g, pts, closed) {
  if (!pts || pts.length < 2) return;
  g.beginPath();
  g.moveTo(pts[0][0], pts[0][1]);
  for (let i = 1; i < pts.length; i++) g.lineTo(pts[i][0], pts[i][1]);
  if (closed) g.closePath();
  g.stroke();
}

function dot(g, x, y, r) { g.beginPath(); g.arc(x, y, r, 0, 2 * Math.PI); g.fill(); }

// --- the strip charts ------------------------------------------------------------------------

const CHARTS = [
  ["chart-crosstrack", [["crosstrack_m", "#000"]]],
  ["chart-force1", [["force_desired_n/robot1", "#999"], ["force_measured_n/robot1", COLORS.robot1]]],
  ["chart-force2", [["force_desired_n/robot2", "#999"], ["force_measured_n/robot2", COLORS.robot2]]],
  ["chart-v", [["v_m_s/robot1", COLORS.robot1], ["v_m_s/robot2", COLORS.robot2]]],
  ["chart-omega", [["omega_rad_s/robot1", COLORS.robot1], ["omega_rad_s/robot2", COLORS.robot2]]],
];

function drawCharts() {
  const now = frame.t;
  for (const [id, lines] of CHARTS) {
    const canvas = $(id);
    const g = canvas.getContext("2d");
    const w = canvas.width, h = canvas.height, left = 44, top = 16, bottom = 14;
    g.clearRect(0, 0, w, h);
    const data = lines.map(([name]) => points[series.indexOf(name)] || []);
    let lo = Infinity, hi = -Infinity;
    for (const d of data) for (const [, v] of d) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
    if (!isFinite(lo)) { lo = -1; hi = 1; }
    if (hi - lo < 1e-6) { lo -= 0.5; hi += 0.5; }
    const pad = (hi - lo) * 0.08; lo -= pad; hi += pad;
    const X = (t) => left + (w - left - 4) * (1 - (now - t) / WINDOW_S);
    const Y = (v) => top + (h - top - bottom) * (hi - v) / (hi - lo);
    g.fillStyle = "#333"; g.font = "11px sans-serif";
    g.fillText(canvas.dataset.title, left, 11);
    g.fillText(hi.toPrecision(3), 2, top + 8); g.fillText(lo.toPrecision(3), 2, h - bottom);
    g.fillText("−60 s", left, h - 2); g.fillText("now", w - 26, h - 2);
    g.strokeStyle = "#ddd"; g.lineWidth = 1;
    if (lo < 0 && hi > 0) { g.beginPath(); g.moveTo(left, Y(0)); g.lineTo(w - 4, Y(0)); g.stroke(); }
    lines.forEach(([, color], i) => {
      g.strokeStyle = color; g.lineWidth = 1.5; g.beginPath();
      data[i].forEach(([t, v], j) => (j ? g.lineTo(X(t), Y(v)) : g.moveTo(X(t), Y(v))));
      g.stroke();
    });
  }
}

// --- requests --------------------------------------------------------------------------------

function say(text, ok) { const m = $("message"); m.textContent = text; m.className = "message " + (ok ? "ok" : "error"); }

async function post(path, body) {
  try {
    const r = await fetch(path, { method: "POST", headers: { "Content-Type": "application/json" },
                                  body: JSON.stringify(body || {}), credentials: "same-origin" });
    const text = await r.text();
    let doc;
    try { doc = JSON.parse(text); } catch (e) { doc = { ok: false, error: text || r.statusText }; }
    say(doc.ok ? (doc.message || "done") : (doc.error || r.statusText), doc.ok);
    return doc;
  } catch (e) {
    say("no answer from the console: " + e, false);
    return { ok: false };
  }
}

async function whoami() {
  const r = await fetch("/api/me", { credentials: "same-origin" });
  const me = await r.json();
  $("login-form").hidden = !!me.name;
  $("whoami").hidden = !me.name;
  $("whoami-text").textContent = me.name ? `logged in as ${me.name} (${me.role})` : "";
  if (!me.logins) $("login-name").placeholder = "log-ins are off";
}

function onSubmit(id, handler) { $(id).addEventListener("submit", (e) => { e.preventDefault(); handler(); }); }

function wire() {
  $("estop").addEventListener("click", () => post("/api/estop", {}));
  $("release").addEventListener("click", () => post("/api/release", {}));
  onSubmit("login-form", async () => {
    const doc = await post("/api/login", { name: $("login-name").value, password: $("login-password").value });
    $("login-password").value = "";
    if (doc.ok) say(`logged in as ${doc.name} (${doc.role})`, true);
    whoami();
  });
  $("logout").addEventListener("click", async () => { await post("/api/logout", {}); whoami(); });
  onSubmit("path-form", async () => {
    const kind = $("path-kind").value, text = $("path-points").value, file = $("path-file").files[0];
    if (kind === "scenario" && !file) { say("choose a scenario file (.toml) first", false); return; }
    post("/api/path", kind === "line" ? { kind, points: text }
                    : kind === "scenario" ? { kind, name: file.name, text: await file.text() }
                    : { kind, radius: text, center: $("path-center").value || "0,0", cw: $("path-cw").checked });
  });
  onSubmit("params-form", () => post("/api/params", { assignments: $("params-assignments").value }));
  for (const robot of ["robot1", "robot2"]) $("tare-" + robot).addEventListener("click", () => post("/api/tare", { robot }));
  onSubmit("record-form", () => post("/api/record", { action: "start", name: $("record-name").value }));
  $("record-stop").addEventListener("click", () => post("/api/record", { action: "stop" }));
}

wire();
whoami();
connect();
