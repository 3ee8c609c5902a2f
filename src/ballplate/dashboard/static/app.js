// ballplate dashboard: the camera view with its overlay, live plots, controls.
// Plain JavaScript, no library: the plots are drawn on canvases by plot() below.
"use strict";

const $ = (id) => document.getElementById(id);
const COLORS = {
  plate: "#00e5ff", axisX: "#ff9900", axisY: "#cc66ff", window: "#ffff00",
  detected: "#00ff00", estimate: "#3399ff", target: "#ff0000", reference: "#ff66cc",
};
const WINDOW_S = 10; // seconds of history on the plots

// what the tests and the benchmark read
window.__view = { frames: 0, latency: [], drawn: 0 };
window.__plots = { draws: 0, points: 0 };
window.__state = null;

function say(text, bad) {
  const m = $("msg");
  m.textContent = text;
  m.style.color = bad ? "#f77" : "#9c9";
}

async function api(path, body) {
  const init = body === undefined ? {} : {
    method: "POST", headers: { "content-type": "application/json" }, body: JSON.stringify(body),
  };
  const r = await fetch(path, init);
  let j = {};
  try { j = await r.json(); } catch (e) { j = { error: `HTTP ${r.status}` }; }
  if (!r.ok) {
    say(j.error || `HTTP ${r.status}`, true);
    throw new Error(j.error || `HTTP ${r.status}`);
  }
  return j;
}

// ---- the camera view -------------------------------------------------------------------
const view = $("view");
const vctx = view.getContext("2d");
let bitmap = null;
let meta = null;

function line(pts, color, width, close) {
  if (!pts || pts.length < 2) return;
  vctx.strokeStyle = color;
  vctx.lineWidth = width;
  vctx.beginPath();
  vctx.moveTo(pts[0][0], pts[0][1]);
  for (let i = 1; i < pts.length; i++) vctx.lineTo(pts[i][0], pts[i][1]);
  if (close) vctx.closePath();
  vctx.stroke();
}

function cross(p, color, r, width) {
  if (!p) return;
  line([[p[0] - r, p[1]], [p[0] + r, p[1]]], color, width);
  line([[p[0], p[1] - r], [p[0], p[1] + r]], color, width);
}

function circle(p, color, r, width) {
  if (!p) return;
  vctx.strokeStyle = color;
  vctx.lineWidth = width;
  vctx.beginPath();
  vctx.arc(p[0], p[1], r, 0, 2 * Math.PI);
  vctx.stroke();
}

function drawOverlay(o) {
  line(o.plate, COLORS.plate, 2, true);
  line([o.axes.o, o.axes.x], COLORS.axisX, 2);
  line([o.axes.o, o.axes.y], COLORS.axisY, 2);
  if (o.window) {
    vctx.setLineDash([4, 3]);
    const w = o.window;
    line([[w[0], w[1]], [w[0] + w[2], w[1]], [w[0] + w[2], w[1] + w[3]], [w[0], w[1] + w[3]]],
      COLORS.window, 1, true);
    vctx.setLineDash([]);
  }
  if (o.path) line(o.path, COLORS.reference, 2, true);
  if (o.trail) { vctx.globalAlpha = 0.7; line(o.trail, COLORS.estimate, 2); vctx.globalAlpha = 1; }
  circle(o.detected, COLORS.detected, 11, 2);
  cross(o.estimate, COLORS.estimate, 7, 2);
  if (o.reference) { vctx.fillStyle = COLORS.reference; vctx.fillRect(o.reference[0] - 3, o.reference[1] - 3, 6, 6); }
  cross(o.target, COLORS.target, 12, 3);
  circle(o.target, COLORS.target, 15, 2);
}

function drawView() {
  if (!bitmap) return;
  vctx.drawImage(bitmap, 0, 0);
  if ($("overlay").checked && meta) drawOverlay(meta.overlay);
  window.__view.drawn++;
}

let socket = null;
const answer = (kind) => { if (socket && socket.readyState === 1) socket.send(kind); };

// Frames are answered ("f") as they arrive, so the server's limit on frames in flight
// bounds what waits in the network, not the decoding; one frame is decoded at a time and
// a frame that arrives meanwhile replaces any older one still waiting (the newest wins).
let decoding = false;
let waiting = null;
window.__view.skipped = 0; // frames received but replaced before decoding

async function decode(buf) {
  const n = new DataView(buf).getUint32(0);
  const m = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  const img = await createImageBitmap(new Blob([new Uint8Array(buf, 4 + n)], { type: "image/jpeg" }));
  if (view.width !== m.width || view.height !== m.height) { view.width = m.width; view.height = m.height; }
  if (bitmap) bitmap.close();
  bitmap = img;
  meta = m;
  window.__lastMeta = m;
  drawView();
  const v = window.__view;
  v.frames++;
  v.latency.push(Date.now() - m.capture_wall_ms);
  if (v.latency.length > 1000) v.latency.shift();
}

async function onFrame(buf) {
  answer("f");
  if (decoding) {
    if (waiting) window.__view.skipped++;
    waiting = buf;
    return;
  }
  decoding = true;
  try {
    let next = buf;
    while (next) {
      waiting = null;
      try { await decode(next); } catch (e) { /* a bad frame: the next one */ }
      next = waiting;
    }
  } finally {
    decoding = false;
  }
}

view.addEventListener("click", (e) => {
  const r = view.getBoundingClientRect();
  const u = (e.clientX - r.left) * view.width / r.width;
  const v = (e.clientY - r.top) * view.height / r.height;
  api("/api/target", { u_px: u, v_px: v })
    .then((j) => say(`target (${j.target_mm[0].toFixed(1)}, ${j.target_mm[1].toFixed(1)}) mm`))
    .catch(() => {});
});
$("overlay").addEventListener("change", drawView);

// ---- plots ---------------------------------------------------------------------------------
const hist = { t: [], x: [], y: [], xr: [], yr: [], a_cmd: [], b_cmd: [], a: [], b: [], err: [] };

function addRows(rows) {
  if (!rows || !rows.t.length) return;
  for (let i = 0; i < rows.t.length; i++) {
    for (const k of ["t", "x", "y", "xr", "yr", "a_cmd", "b_cmd", "a", "b"]) hist[k].push(rows[k][i]);
    const ex = rows.x[i] - rows.xr[i], ey = rows.y[i] - rows.yr[i];
    hist.err.push(rows.x[i] === null || rows.xr[i] === null ? null : Math.hypot(ex, ey));
  }
  const tEnd = hist.t[hist.t.length - 1];
  let cut = 0;
  while (cut < hist.t.length && hist.t[cut] < tEnd - WINDOW_S - 1) cut++;
  if (cut) for (const k in hist) hist[k].splice(0, cut);
}

// One scrolling plot: series [{key, color, label, dash}] over the last WINDOW_S seconds.
function plot(canvas, series, minSpan) {
  const c = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, L = 44, R = 8, T = 14, B = 16;
  c.fillStyle = "#0d0f12";
  c.fillRect(0, 0, W, H);
  const t = hist.t;
  if (t.length < 2) return;
  const t1 = t[t.length - 1], t0 = t1 - WINDOW_S;
  let lo = Infinity, hi = -Infinity;
  for (const s of series) for (const v of hist[s.key]) if (v !== null) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  if (!isFinite(lo)) { lo = -1; hi = 1; }
  const mid = (lo + hi) / 2, span = Math.max(hi - lo, minSpan) * 1.15;
  lo = mid - span / 2; hi = mid + span / 2;
  const X = (tt) => L + (tt - t0) / WINDOW_S * (W - L - R);
  const Y = (v) => T + (hi - v) / (hi - lo) * (H - T - B);
  c.strokeStyle = "#2a3038"; c.fillStyle = "#8899aa"; c.font = "10px sans-serif"; c.lineWidth = 1;
  const step = Math.pow(10, Math.floor(Math.log10(span / 4)));
  const tick = [1, 2, 5, 10].map((m) => m * step).find((s) => span / s <= 6);
  for (let v = Math.ceil(lo / tick) * tick; v <= hi; v += tick) {
    c.beginPath(); c.moveTo(L, Y(v)); c.lineTo(W - R, Y(v)); c.stroke();
    c.fillText(Math.abs(v) < 1e-9 ? "0" : v.toPrecision(3).replace(/\.?0+$/, ""), 2, Y(v) + 3);
  }
  for (let s = Math.ceil(t0); s <= t1; s += 2) c.fillText(`${s}s`, X(s) - 6, H - 3);
  let lx = L + 4;
  for (const s of series) {
    c.strokeStyle = s.color; c.lineWidth = 1.5; c.setLineDash(s.dash ? [5, 3] : []);
    c.beginPath();
    let pen = false;
    const ys = hist[s.key];
    for (let i = 0; i < t.length; i++) {
      if (t[i] < t0 || ys[i] === null) { pen = false; continue; }
      if (pen) c.lineTo(X(t[i]), Y(ys[i])); else c.moveTo(X(t[i]), Y(ys[i]));
      pen = true;
    }
    c.stroke();
    c.setLineDash([]);
    c.fillStyle = s.color; c.fillText(s.label, lx, 10); lx += c.measureText(s.label).width + 10;
  }
  window.__plots.points = t.length;
}

function drawPlots() {
  plot($("plot-pos"), [
    { key: "x", color: "#ff9900", label: "x" }, { key: "xr", color: "#ff9900", label: "x ref", dash: true },
    { key: "y", color: "#33aaff", label: "y" }, { key: "yr", color: "#33aaff", label: "y ref", dash: true },
  ], 5);
  plot($("plot-tilt"), [
    { key: "a_cmd", color: "#ff6666", label: "alpha cmd", dash: true }, { key: "a", color: "#ff6666", label: "alpha" },
    { key: "b_cmd", color: "#66dd66", label: "beta cmd", dash: true }, { key: "b", color: "#66dd66", label: "beta" },
  ], 0.5);
  plot($("plot-err"), [{ key: "err", color: "#dddd55", label: "error" }], 1);
  window.__plots.draws++;
}

// ---- status --------------------------------------------------------------------------------
const fmt = (v, d = 1) => (v === null || v === undefined ? "-" : Number(v).toFixed(d));
const pair = (p, d = 1) => (p ? `(${fmt(p[0], d)}, ${fmt(p[1], d)})` : "-");

let shownAlarms = -1;

function onState(s) {
  window.__state = s;
  const board = Object.entries(s.board || {}).map(([k, v]) => `${k}: ${v}`).join(", ");
  const rows = [
    ["loop", `${s.loop}${s.message ? " - " + s.message : ""}`],
    ["run time", `${fmt(s.t_s, 2)} s, ${s.frames} frames`],
    ["estimator", s.status], ["ball", `${pair(s.ball_mm)} mm`],
    ["target", `${pair(s.target_mm)} mm`], ["reference", `${pair(s.reference_mm)} mm`],
    ["tilt", `${pair(s.tilt_deg, 2)} deg (cmd ${pair(s.tilt_cmd_deg, 2)})`],
    ["fps", fmt(s.fps, 1)], ["latency", `${fmt(s.latency_ms, 1)} ms`],
    ["loop time", `p50 ${fmt(s.loop_ms_p50, 2)} ms, p99 ${fmt(s.loop_ms_p99, 2)} ms`],
    ["dropped", s.dropped_frames], ["controller", s.controller],
    ["trajectory", s.trajectory ? `${s.trajectory.kind} ${fmt(s.trajectory.size_mm, 0)} mm, ${fmt(s.trajectory.period_s, 1)} s` : "-"],
    ["board", board], ["viewers", s.viewers], ["recording", s.recording || "-"],
  ];
  const table = $("status");
  if (table.rows.length !== rows.length) { // built once; then only the values change
    table.innerHTML = "";
    for (const [k] of rows) {
      const tr = table.insertRow();
      tr.insertCell().textContent = k;
      tr.insertCell();
    }
  }
  rows.forEach(([, v], i) => {
    const cell = table.rows[i].cells[1];
    const text = String(v);
    if (cell.textContent !== text) cell.textContent = text;
  });
  if (s.alarm_count !== shownAlarms) {
    shownAlarms = s.alarm_count;
    $("alarm-count").textContent = s.alarm_count ? `(${s.alarm_count})` : "";
    const ul = $("alarms"); ul.innerHTML = "";
    for (const a of s.alarms.slice().reverse()) {
      const li = document.createElement("li");
      li.textContent = `${fmt(a.t_s, 2)} s ${a.kind}: ${a.message}`;
      ul.append(li);
    }
  }
  $("mode").textContent = s.mode;
  $("mode").className = "pill " + (s.mode === "running" ? "ok" : "bad");
  const rec = $("btn-record");
  rec.textContent = s.recording ? "Stop recording" : "Record";
  rec.classList.toggle("on", !!s.recording);
}

// ---- controls --------------------------------------------------------------------------------
const act = (path, body, text) => () => api(path, body === undefined ? {} : body).then((j) => say(text(j))).catch(() => {});
$("btn-start").onclick = act("/api/start", {}, () => "control started");
$("btn-stop").onclick = act("/api/stop", {}, (j) => "stopped" + (j.recorded ? `; recorded ${j.recorded}` : ""));
$("btn-level").onclick = act("/api/level", {}, () => "levelling");
$("btn-record").onclick = () => {
  const on = !(window.__state && window.__state.recording);
  api("/api/record", { on }).then((j) => say(on ? `recording to ${j.recording}` : `recorded ${j.recorded}`)).catch(() => {});
};
$("btn-traj").onclick = () => api("/api/trajectory", {
  kind: $("traj-kind").value, size_mm: Number($("traj-size").value), period_s: Number($("traj-period").value),
}).then((j) => say(`trajectory ${j.trajectory.kind}`)).catch(() => {});
$("btn-traj-stop").onclick = act("/api/trajectory", { kind: "none" }, () => "holding");

let gainInfo = null;
async function loadGains() {
  gainInfo = await api("/api/gains");
  const sel = $("ctl");
  sel.innerHTML = "";
  for (const name of gainInfo.controllers) {
    const o = document.createElement("option"); o.value = o.textContent = name;
    if (name === gainInfo.controller) o.selected = true;
    sel.append(o);
  }
  const box = $("gains"); box.innerHTML = "";
  for (const t of gainInfo.tables) {
    const h = document.createElement("h2"); h.textContent = `[${t.name}] ${t.title}`; box.append(h);
    const table = document.createElement("table");
    for (const k of t.keys) {
      const tr = document.createElement("tr");
      const a = document.createElement("td"); a.textContent = k.name;
      const b = document.createElement("td");
      const inp = document.createElement("input");
      inp.id = `gain-${t.name}-${k.name}`; inp.dataset.table = t.name; inp.dataset.key = k.name;
      inp.value = Array.isArray(k.value) ? k.value.map((v) => +v.toPrecision(6)).join(", ") : +k.value.toPrecision(6);
      b.append(inp);
      const c = document.createElement("td"); c.className = "unit"; c.textContent = `${k.unit} ${k.description}`;
      tr.append(a, b, c); table.append(tr);
    }
    box.append(table);
  }
}
$("ctl").onchange = () => api("/api/gains", { controller: $("ctl").value })
  .then((j) => { say(`controller ${j.controller}`); return loadGains(); }).catch(() => loadGains());
$("btn-gains").onclick = () => {
  const gains = {};
  for (const inp of document.querySelectorAll("#gains input")) {
    const parts = inp.value.split(",").map((s) => Number(s.trim()));
    (gains[inp.dataset.table] = gains[inp.dataset.table] || {})[inp.dataset.key] = parts.length === 1 ? parts[0] : parts;
  }
  api("/api/gains", { controller: $("ctl").value, gains })
    .then((j) => { say(`gains applied (${j.bumpless})`); return loadGains(); }).catch(() => {});
};

// ---- the WebSocket -----------------------------------------------------------------------------
let plotPending = false;

function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  socket = ws;
  ws.binaryType = "arraybuffer";
  ws.onopen = () => { $("conn").textContent = "live"; $("conn").className = "pill ok"; };
  ws.onclose = () => {
    $("conn").textContent = "disconnected"; $("conn").className = "pill bad";
    setTimeout(connect, 1000);
  };
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") {
      const m = JSON.parse(ev.data);
      addRows(m.rows);
      onState(m.state);
      answer("s");
      if (!plotPending) { // redrawn once per animation frame at most
        plotPending = true;
        requestAnimationFrame(() => { plotPending = false; drawPlots(); });
      }
    } else {
      onFrame(ev.data);
    }
  };
}
loadGains().catch(() => {});
connect();
