// QuadSwarm web view: draws the snapshots the ground station sends on /ws.  No library, no network beyond
// this page's own server.  Frames: NED, metres; the top view has north up and east right.
"use strict";

const COLORS = ["#2563eb", "#dc2626", "#059669", "#d97706", "#7c3aed", "#db2777", "#0891b2", "#65a30d"];
const TRAIL_MAX = 600;
const TRAIL_MAX_LARGE = 60;
const JUMP_M_S = 40;
const $ = (id) => document.getElementById(id);

const state = {
  ws: null, hello: null, last: null, trails: new Map(), hist: [], events: new Map(), lastEventId: 0,
  times: [], seek: 0, ref: null, cols: null, tableAt: -1e9, cells: [], pending: 0, frameAsked: false,
  frameTimer: 0, fleetT: Infinity,
};
// what tests (and curious users in the devtools) read
window.quadswarm = {
  snapshots: 0, frames: 0, busyMs: 0, last: null, lostAt: {}, replies: [], connected: false,
  send: (obj) => { if (state.ws && state.ws.readyState === 1) { state.ws.send(JSON.stringify(obj)); return true; } return false; },
};

function color(sysid) { return COLORS[(sysid - 1 + COLORS.length * 64) % COLORS.length]; }
function fmt(x, nd) { return x === null || x === undefined ? "-" : x.toFixed(nd); }

// ---- connection ---------------------------------------------------------------------------------------
function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  ws.binaryType = "arraybuffer";
  state.ws = ws;
  ws.onopen = () => { window.quadswarm.connected = true; setConn(true); };
  ws.onclose = () => {
    window.quadswarm.connected = false; setConn(false);
    state.cols = null;  // a new connection is sent everything afresh
    setTimeout(connect, 1000);
  };
  ws.onerror = () => {};  // onclose follows and reconnects
  ws.onmessage = (ev) => {
    if (typeof ev.data !== "string") { onSnapshot(decode(ev.data)); return; }
    const msg = JSON.parse(ev.data);
    if (msg.type === "hello") onHello(msg);
    else if (msg.type === "reply") onReply(msg);
  };
}

function setConn(ok) {
  const c = $("conn");
  c.textContent = ok ? "connected" : "offline";
  c.className = "tag " + (ok ? "ok" : "bad");
}

function onHello(msg) {
  state.hello = msg;
  $("commands").hidden = !msg.commands;
}

function onReply(msg) {
  window.quadswarm.replies.push(msg);
  $("reply").textContent = msg.text;
  $("reply").style.color = msg.ok ? "#047857" : "#b91c1c";
}

// ---- a snapshot: one binary message (gcs/web/snapshot.py says the format) --------------------------------
const MISSING_MM = -2147483648;
const FLOAT_COLUMNS = ["yaw_deg", "battery_pct", "link_age_s", "rate_hz", "err_m"];
const decoder = new TextDecoder();

function decode(buf) {
  const L = new DataView(buf).getUint32(0, true);
  const s = JSON.parse(decoder.decode(new Uint8Array(buf, 4, L)));
  if (s.v) state.cols = s.v;  // the discrete columns come only when they changed
  const n = s.n, off = 4 + L + ((4 - (4 + L) % 4) % 4);
  const mm = new Int32Array(buf, off, 3 * n), fl = new Float32Array(buf, off + 12 * n, 5 * n);
  const v = Object.assign({}, state.cols);
  const col = (k) => Array.from(mm.subarray(k * n, (k + 1) * n), (x) => (x === MISSING_MM ? null : x / 1000));
  v.n = col(0); v.e = col(1); v.d = col(2);
  FLOAT_COLUMNS.forEach((name, k) => {
    v[name] = Array.from(fl.subarray(k * n, (k + 1) * n), (x) => (Number.isNaN(x) ? null : x));
  });
  s.v = v;
  if (s.m === null) s.slots = null;
  else {
    const sl = new Int32Array(buf, off + 32 * n, 3 * s.m);
    s.slots = [];
    for (let i = 0; i < s.m; i++) s.slots.push([sl[3 * i] / 1000, sl[3 * i + 1] / 1000, sl[3 * i + 2] / 1000]);
  }
  return s;
}

function onSnapshot(s) {
  const q = window.quadswarm;
  const c0 = performance.now();
  q.snapshots += 1;
  q.last = s;
  const now = performance.now();
  state.times.push(now);
  while (state.times.length && now - state.times[0] > 2000) state.times.shift();
  const ex = s.extra || {};
  const seek = ex.seek || 0;
  const jumped = seek !== state.seek;  // a replay's seek: everything starts afresh (the server resends it all)
  if (jumped) { state.seek = seek; state.trails.clear(); state.hist = []; state.events.clear(); q.lostAt = {}; }
  // live: a gap of over 2 s of fleet time (the first snapshot was an old one, a reconnection) breaks the trails
  if (s.kind !== "replay" && s.fleet_t_s - state.fleetT > 2) state.trails.clear();
  state.fleetT = s.fleet_t_s;
  if ("ref_path" in s) state.ref = s.ref_path;  // sent when it changes
  q.refPath = state.ref;
  if (s.hist) state.hist = s.hist.slice();  // the whole error history (the first time), then what is new
  else if (s.hist_add) for (const p of s.hist_add) state.hist.push(p);
  const v = s.v, trailMax = v.sysid.length > 40 ? TRAIL_MAX_LARGE : TRAIL_MAX;  // a large fleet: short trails
  for (let i = 0; i < v.sysid.length; i++) {
    const id = v.sysid[i];
    if (v.n[i] === null) continue;
    let tr = state.trails.get(id);
    if (!tr) { tr = []; state.trails.set(id, tr); }
    let p = tr[tr.length - 1];
    const jump = p ? Math.hypot(p[0] - v.n[i], p[1] - v.e[i]) : 0;
    // faster than any quadrotor (a home placing the vehicle in the common frame): the trail starts afresh there
    if (p && jump > JUMP_M_S * Math.max(s.fleet_t_s - p[2], 0.05)) { tr.length = 0; p = undefined; }
    if (!p || jump > 0.01) tr.push([v.n[i], v.e[i], s.fleet_t_s]);
    if (tr.length > trailMax) tr.shift();
    if (v.lost[i] && !(id in q.lostAt)) q.lostAt[id] = s.fleet_t_s;
  }
  for (const e of s.events) state.events.set(e[0], e);
  header(s);
  // the table: every snapshot for a small fleet, 4 times a second for a large one (250 rows of text)
  if (v.sysid.length <= 40 || now - state.tableAt >= 250) { table(s); state.tableAt = now; }
  eventLog();
  replayControls(ex);
  q.busyMs += performance.now() - c0;
  // the drawing waits for the next animation frame (several snapshots in one frame: drawn once); the server
  // is told the page is ready for another once it is drawn
  state.pending += 1;
  q.drawPending = true;
  if (!state.frameAsked) {
    state.frameAsked = true;
    requestAnimationFrame(frame);
    state.frameTimer = setTimeout(frame, 250);  // no animation frames (a hidden page): draw all the same
  }
}

function frame() {
  if (!state.frameAsked) return;
  state.frameAsked = false;
  clearTimeout(state.frameTimer);
  const c0 = performance.now(), s = window.quadswarm.last;
  drawTop(s);
  drawAlt(s);
  drawErr();
  window.quadswarm.busyMs += performance.now() - c0;
  window.quadswarm.frames += 1;
  window.quadswarm.histLen = state.hist.length;
  window.quadswarm.drawPending = false;
  for (; state.pending > 0; state.pending--) window.quadswarm.send({ type: "ack" });
}

function header(s) {
  $("kind").textContent = s.kind;
  $("scenario").textContent = s.scenario || "-";
  $("phase").textContent = s.phase;
  $("time").textContent = s.t_s.toFixed(1);
  $("leader").textContent = s.leader === null ? "-" : String(s.leader);
  const t = state.times;
  $("ups").textContent = t.length > 1 ? ((t.length - 1) / ((t[t.length - 1] - t[0]) / 1000)).toFixed(1) : "0";
}

function table(s) {
  const v = s.v, body = document.querySelector("#vehicles tbody");
  const rows = body.rows, cells = state.cells;
  while (rows.length > v.sysid.length) { body.deleteRow(-1); cells.pop(); }
  while (rows.length < v.sysid.length) {
    const tr = body.insertRow();
    for (let k = 0; k < 10; k++) tr.insertCell();
    cells.push(new Array(11).fill(null));
  }
  for (let i = 0; i < v.sysid.length; i++) {
    const tr = rows[i], c = tr.cells, was = cells[i];
    const vals = [String(v.sysid[i]), v.role[i] || "-", v.autopilot[i], v.mode[i], v.armed[i] ? "yes" : "no",
      fmt(v.battery_pct[i], 0), fmt(v.link_age_s[i], 2), fmt(v.rate_hz[i], 0),
      v.err_m[i] === null ? "-" : (v.err_m[i] * 100).toFixed(1), v.lost[i] ? "LOST" : "ok"];
    for (let k = 0; k < 10; k++) if (was[k] !== vals[k]) { c[k].textContent = vals[k]; was[k] = vals[k]; }
    if (was[10] !== vals[0] + vals[9]) {  // the row's identity and state: written only when they change
      was[10] = vals[0] + vals[9];
      tr.dataset.sysid = v.sysid[i];
      tr.dataset.lost = v.lost[i] ? "1" : "0";
      tr.className = v.lost[i] ? "lost" : "";
      c[0].style.color = color(v.sysid[i]);
    }
  }
}

// ---- the top view -------------------------------------------------------------------------------------
function niceStep(span) {
  const raw = span / 8, p = Math.pow(10, Math.floor(Math.log10(raw)));
  for (const m of [1, 2, 5, 10]) if (raw <= m * p) return m * p;
  return 10 * p;
}

function drawTop(s) {
  const cv = $("top"), g = cv.getContext("2d"), W = cv.width, H = cv.height, pad = 34;
  g.clearRect(0, 0, W, H);
  // bounds over vehicles, trails, slots, the reference path and obstacles (north, east)
  let n0 = Infinity, n1 = -Infinity, e0 = Infinity, e1 = -Infinity;
  const add = (n, e, r = 0) => { if (n === null || e === null) return; n0 = Math.min(n0, n - r); n1 = Math.max(n1, n + r); e0 = Math.min(e0, e - r); e1 = Math.max(e1, e + r); };
  for (const tr of state.trails.values()) for (const p of tr) add(p[0], p[1]);
  if (state.ref) for (const p of state.ref) add(p[0], p[1]);
  if (s.slots) for (const p of s.slots) add(p[0], p[1]);
  for (const o of s.obstacles) add(o[0], o[1], o[2]);
  for (let i = 0; i < s.v.sysid.length; i++) add(s.v.n[i], s.v.e[i]);
  if (!isFinite(n0)) { n0 = -5; n1 = 5; e0 = -5; e1 = 5; }
  const span = Math.max(n1 - n0, e1 - e0, 4) * 1.15;
  const cn = (n0 + n1) / 2, ce = (e0 + e1) / 2;
  const scale = Math.min((W - 2 * pad) / span, (H - 2 * pad) / span);
  const X = (e) => W / 2 + (e - ce) * scale, Y = (n) => H / 2 - (n - cn) * scale;
  // grid, metres
  const step = niceStep(span);
  g.strokeStyle = "#eef0f3"; g.fillStyle = "#9ca3af"; g.lineWidth = 1; g.font = "11px system-ui";
  const eMin = ce - (W / 2) / scale, eMax = ce + (W / 2) / scale, nMin = cn - (H / 2) / scale, nMax = cn + (H / 2) / scale;
  for (let e = Math.ceil(eMin / step) * step; e <= eMax; e += step) {
    g.beginPath(); g.moveTo(X(e), 0); g.lineTo(X(e), H); g.stroke(); g.fillText(`${+e.toFixed(2)}`, X(e) + 2, H - 4);
  }
  for (let n = Math.ceil(nMin / step) * step; n <= nMax; n += step) {
    g.beginPath(); g.moveTo(0, Y(n)); g.lineTo(W, Y(n)); g.stroke();
    if (Y(n) > 24) g.fillText(`${+n.toFixed(2)}`, 2, Y(n) - 2);  // (not under the axis label)
  }
  g.fillStyle = "#374151"; g.font = "12px system-ui";
  g.fillText("N (m) \u2191", 4, 14); g.fillText("E (m) \u2192", W - 62, H - 18);
  g.fillText(`grid ${step} m`, W - 80, 14);
  // obstacles
  for (const o of s.obstacles) {
    g.fillStyle = "rgba(220,38,38,.25)"; g.strokeStyle = "#dc2626";
    g.beginPath(); g.arc(X(o[1]), Y(o[0]), Math.max(2, o[2] * scale), 0, 2 * Math.PI); g.fill(); g.stroke();
  }
  // the leader's reference path
  if (state.ref && state.ref.length > 1) {
    g.strokeStyle = "#9333ea"; g.setLineDash([6, 4]); g.lineWidth = 1.5; g.beginPath();
    state.ref.forEach((p, i) => (i ? g.lineTo(X(p[1]), Y(p[0])) : g.moveTo(X(p[1]), Y(p[0]))));
    g.stroke(); g.setLineDash([]);
  }
  // trails: one path per colour (a large fleet: 8 strokes, not 250)
  const big = s.v.sysid.length > 40, byColor = new Map();
  const group = (c) => { let l = byColor.get(c); if (!l) { l = []; byColor.set(c, l); } return l; };
  for (const [id, tr] of state.trails) if (tr.length > 1) group(color(id)).push(tr);
  g.globalAlpha = 0.35; g.lineWidth = 1.2;
  for (const [c, trs] of byColor) {
    g.strokeStyle = c; g.beginPath();
    for (const tr of trs) {
      g.moveTo(X(tr[0][1]), Y(tr[0][0]));
      for (let k = 1; k < tr.length; k++) g.lineTo(X(tr[k][1]), Y(tr[k][0]));
    }
    g.stroke();
  }
  g.globalAlpha = 1;
  // formation slots, one path
  if (s.slots && s.slots.length) {
    const r = big ? 7 : 15;  // a ring around the vehicle when it is in its slot
    g.strokeStyle = "#059669"; g.lineWidth = 1.5; g.beginPath();
    for (const p of s.slots) { g.moveTo(X(p[1]) + r, Y(p[0])); g.arc(X(p[1]), Y(p[0]), r, 0, 2 * Math.PI); }
    g.stroke();
  }
  // vehicles: a triangle along the heading (yaw clockwise from north), one path per colour
  const v = s.v, r = big ? 5 : 10, tris = new Map(), marks = [];
  for (let i = 0; i < v.sysid.length; i++) {
    if (v.n[i] === null) continue;
    const c = v.lost[i] ? "#9ca3af" : color(v.sysid[i]);
    let l = tris.get(c);
    if (!l) { l = []; tris.set(c, l); }
    l.push(i);
    if (v.role[i] === "leader" || v.lost[i] || !big) marks.push(i);
  }
  const tri = (i) => {
    const x = X(v.e[i]), y = Y(v.n[i]);
    const yaw = (v.yaw_deg[i] === null ? 0 : v.yaw_deg[i]) * Math.PI / 180;
    const fx = Math.sin(yaw), fy = -Math.cos(yaw);  // heading on screen (north up)
    g.moveTo(x + fx * r * 1.4, y + fy * r * 1.4);
    g.lineTo(x - fx * r * 0.8 - fy * r * 0.8, y - fy * r * 0.8 + fx * r * 0.8);
    g.lineTo(x - fx * r * 0.8 + fy * r * 0.8, y - fy * r * 0.8 - fx * r * 0.8);
    g.closePath();
  };
  for (const [c, idx] of tris) {
    g.fillStyle = c; g.beginPath();
    for (const i of idx) tri(i);
    g.fill();
  }
  g.font = "bold 12px system-ui";
  for (const i of marks) {  // the leader outlined; labels (a small fleet, or the lost); the lost crossed
    const x = X(v.e[i]), y = Y(v.n[i]);
    if (v.role[i] === "leader") { g.strokeStyle = "#111827"; g.lineWidth = 2; g.beginPath(); tri(i); g.stroke(); }
    if (!big || v.lost[i]) {
      g.fillStyle = v.lost[i] ? "#b91c1c" : "#111827";
      g.fillText(String(v.sysid[i]) + (v.lost[i] ? " LOST" : ""), x + r + 2, y - r);
    }
    if (v.lost[i]) {
      g.strokeStyle = "#b91c1c"; g.lineWidth = 2; g.beginPath();
      g.moveTo(x - r, y - r); g.lineTo(x + r, y + r); g.moveTo(x + r, y - r); g.lineTo(x - r, y + r); g.stroke();
    }
  }
}

// ---- the altitude strip: every vehicle's height above the NED origin (-D) --------------------------------
function drawAlt(s) {
  const cv = $("alt"), g = cv.getContext("2d"), W = cv.width, H = cv.height, l = 44, b = 18, t = 8;
  g.clearRect(0, 0, W, H);
  const v = s.v;
  let top = 1;
  for (let i = 0; i < v.d.length; i++) if (v.d[i] !== null) top = Math.max(top, -v.d[i]);
  top = Math.ceil(top * 1.2);
  const Y = (a) => H - b - (a / top) * (H - b - t);
  g.strokeStyle = "#e5e7eb"; g.fillStyle = "#6b7280"; g.font = "11px system-ui"; g.lineWidth = 1;
  const st = niceStep(top * 2);
  for (let a = 0; a <= top + 1e-9; a += st) {
    g.beginPath(); g.moveTo(l, Y(a)); g.lineTo(W, Y(a)); g.stroke(); g.fillText(`${+a.toFixed(2)} m`, 2, Y(a) + 4);
  }
  const n = v.sysid.length, w = (W - l - 10) / Math.max(n, 1);
  const bars = new Map();  // one path per colour
  g.lineWidth = Math.min(10, Math.max(2, w * 0.5)); g.fillStyle = "#374151";
  for (let i = 0; i < n; i++) {
    if (v.d[i] === null) continue;
    const c = v.lost[i] ? "#9ca3af" : color(v.sysid[i]);
    if (!bars.has(c)) bars.set(c, []);
    bars.get(c).push(i);
    if (n <= 40) g.fillText(String(v.sysid[i]), l + 5 + (i + 0.5) * w - 4, H - 4);
  }
  for (const [c, idx] of bars) {
    g.strokeStyle = c; g.beginPath();
    for (const i of idx) { const x = l + 5 + (i + 0.5) * w; g.moveTo(x, Y(0)); g.lineTo(x, Y(Math.max(-v.d[i], 0))); }
    g.stroke();
  }
}

// ---- the error plot ------------------------------------------------------------------------------------
function drawErr() {
  const cv = $("err"), g = cv.getContext("2d"), W = cv.width, H = cv.height, l = 42, b = 18, t = 8;
  g.clearRect(0, 0, W, H);
  const h = state.hist;
  g.fillStyle = "#6b7280"; g.font = "11px system-ui";
  if (h.length < 2) { g.fillText("no formation flight yet", l, H / 2); return; }
  const t0 = h[0][0], t1 = h[h.length - 1][0];
  let top = 1;
  for (const p of h) { if (p[1] !== null) top = Math.max(top, p[1] * 100); if (p[2] !== null) top = Math.max(top, p[2] * 100); }
  top = Math.min(top * 1.1, 1000);
  const X = (x) => l + (x - t0) / Math.max(t1 - t0, 1e-6) * (W - l - 6), Y = (cm) => H - b - Math.min(cm, top) / top * (H - b - t);
  g.strokeStyle = "#e5e7eb";
  const st = niceStep(top * 2);
  for (let c = 0; c <= top; c += st) { g.beginPath(); g.moveTo(l, Y(c)); g.lineTo(W, Y(c)); g.stroke(); g.fillText(`${+c.toFixed(2)}`, 2, Y(c) + 4); }
  g.fillText(`${t0.toFixed(0)} s`, l, H - 4); g.fillText(`${t1.toFixed(0)} s`, W - 40, H - 4);
  for (const [k, col] of [[1, "#ea580c"], [2, "#2563eb"]]) {
    g.strokeStyle = col; g.lineWidth = 1.3; g.beginPath();
    let on = false;
    for (const p of h) {
      if (p[k] === null) { on = false; continue; }
      if (on) g.lineTo(X(p[0]), Y(p[k] * 100)); else { g.moveTo(X(p[0]), Y(p[k] * 100)); on = true; }
    }
    g.stroke();
  }
}

function eventLog() {
  const ol = $("events");
  const ids = [...state.events.keys()].sort((a, b) => b - a).slice(0, 150);
  const key = ids.join(",");
  if (ol.dataset.key === key) return;
  ol.dataset.key = key;
  ol.textContent = "";
  for (const id of ids) {
    const e = state.events.get(id), li = document.createElement("li");
    li.className = e[2];
    li.dataset.kind = e[2];
    const t = document.createElement("span");
    t.className = "t"; t.textContent = `${e[1].toFixed(1)} s`;
    li.append(t, document.createTextNode(e[3]));
    ol.append(li);
  }
  while (state.events.size > 400) state.events.delete(Math.min(...state.events.keys()));
}

// ---- replay --------------------------------------------------------------------------------------------
let sliding = false;
function replayControls(ex) {
  if (ex.end_s === undefined) { $("replay").hidden = true; return; }
  $("replay").hidden = false;
  const sl = $("slider");
  sl.max = ex.end_s.toFixed(2);
  if (!sliding) sl.value = ex.t_s.toFixed(2);
  $("rt").textContent = ex.t_s.toFixed(1);
  $("rend").textContent = ex.end_s.toFixed(1);
  $("play").textContent = ex.playing ? "Pause" : "Play";
  const sp = $("speed");
  if (document.activeElement !== sp && Number(sp.value) !== ex.speed) sp.value = String(ex.speed);
}

function init() {
  const m = location.hash.match(/token=([^&]+)/);
  if (m) $("token").value = decodeURIComponent(m[1]);
  for (const b of document.querySelectorAll("#cmdrow button")) {
    b.addEventListener("click", () => {
      const tok = $("token").value;
      window.quadswarm.send({ type: "command", command: b.dataset.cmd, token: tok || undefined });
    });
  }
  $("token").addEventListener("input", () => {
    $("cmdnote").textContent = $("token").value ? "commands enabled with this token" : "read-only without the token";
  });
  if ($("token").value) $("cmdnote").textContent = "commands enabled with this token";
  $("play").addEventListener("click", () => {
    const ex = (window.quadswarm.last || {}).extra || {};
    window.quadswarm.send({ type: "control", action: ex.playing ? "pause" : "play" });
  });
  $("speed").addEventListener("change", () => window.quadswarm.send({ type: "control", action: "speed", value: Number($("speed").value) }));
  const sl = $("slider");
  sl.addEventListener("input", () => { sliding = true; });
  sl.addEventListener("change", () => { sliding = false; window.quadswarm.send({ type: "control", action: "seek", t_s: Number(sl.value) }); });
  $("commands").hidden = true;
  connect();
}

init();
