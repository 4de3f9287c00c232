// SAR ground station page: plain JS + canvas, no external resources (works offline).
// Map in local ENU metres around home (x east, y north). Data: REST /api/v1 + WebSocket stream.
"use strict";

const API = "/api/v1";
const COLORS = ["#4fc3f7", "#ffb74d", "#ba68c8", "#81c784", "#f06292", "#fff176", "#4db6ac"];
const MAX_FOOTPRINTS = 4000;   // covered-area polygons kept per vehicle
const MAX_TRACK = 20000;

const S = window.gsState = {
  token: "", role: "", vehicles: {}, order: [], tracks: {}, footprints: {}, detections: [],
  detIds: new Set(), persons: {}, plans: {}, preview: null, missions: [], home: null,
  view: { cx: 0, cy: 0, scale: 2, fitted: false, auto: true }, ws: null, wsOpen: false, alerted: new Set(),
  stateMsgs: 0, lastCommand: null,
};
const $ = (id) => document.getElementById(id);
const canvas = $("map"), ctx = canvas.getContext("2d");
const thumbs = {};

// ------------------------------------------------------------------ token and HTTP
function initToken() {
  const m = location.hash.match(/token=([^&]+)/);
  if (m) { S.token = decodeURIComponent(m[1]); localStorage.setItem("gs_token", S.token); }
  else S.token = localStorage.getItem("gs_token") || "";
  $("token").value = S.token;
}
async function api(method, path, body, raw) {
  const opt = { method, headers: { Authorization: "Bearer " + S.token } };
  if (body !== undefined) {
    opt.headers["Content-Type"] = "application/json";
    opt.body = raw ? body : JSON.stringify(body);
  }
  const r = await fetch(API + path, opt);
  let data = null;
  try { data = await r.json(); } catch (e) { data = null; }
  if (!r.ok) {
    const msg = data && (data.message || (typeof data.detail === "string" ? data.detail :
      JSON.stringify(data.detail))) || r.statusText;
    throw new Error(r.status + ": " + msg);
  }
  return data;
}
function status(text, bad) {
  const el = $("status"); el.textContent = new Date().toLocaleTimeString() + " " + text;
  el.style.color = bad ? "#ff8c8c" : "";
}
const esc = (s) => String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
const fmt = (v, d = 1) => (v === null || v === undefined || Number.isNaN(v)) ? "-" : Number(v).toFixed(d);

async function whoami() {
  try {
    const w = await api("GET", "/whoami");
    S.role = w.role; $("who").textContent = w.subject + " (" + w.role + ")";
    $("who").className = "chip ok";
  } catch (e) {
    S.role = ""; $("who").textContent = "token: " + e.message; $("who").className = "chip bad";
  }
  for (const b of document.querySelectorAll("button.op")) b.disabled = S.role !== "operator";
}

// ------------------------------------------------------------------ stream
function connect() {
  if (!S.token) return;
  const proto = location.protocol === "https:" ? "wss://" : "ws://";
  const ws = new WebSocket(proto + location.host + API + "/stream?token=" + encodeURIComponent(S.token));
  S.ws = ws;
  ws.onopen = () => { S.wsOpen = true; $("conn").textContent = "live"; $("conn").className = "chip ok"; };
  ws.onclose = (ev) => {
    S.wsOpen = false; $("conn").textContent = "offline" + (ev.reason ? ": " + ev.reason : "");
    $("conn").className = "chip bad";
    if (S.ws === ws) setTimeout(connect, 1500);
  };
  ws.onmessage = (ev) => { try { onMessage(JSON.parse(ev.data)); } catch (e) { console.error(e); } };
}

function vehicle(v) {
  if (!S.vehicles[v]) {
    S.vehicles[v] = { id: v, color: COLORS[Object.keys(S.vehicles).length % COLORS.length] };
    S.order = Object.keys(S.vehicles).sort();
    S.tracks[v] = S.tracks[v] || []; S.footprints[v] = S.footprints[v] || [];
    const opt = document.createElement("option"); opt.value = v; opt.textContent = v;
    $("target").appendChild(opt);
  }
  return S.vehicles[v];
}

function onMessage(msg) {
  switch (msg.type) {
    case "snapshot":
      S.home = msg.home;
      for (const vv of msg.vehicles) {
        const o = vehicle(vv.vehicle);
        o.link = vv.link; o.mission = vv.mission;
        if (vv.telemetry) onState(vv.telemetry);
        if (vv.plan) S.plans[vv.vehicle] = vv.plan;
      }
      setDb(msg.db); break;
    case "state": onState(msg); break;
    case "link":
      for (const [v, l] of Object.entries(msg.vehicles)) vehicle(v).link = l;
      setDb(msg.db); renderLinks(); break;
    case "mission_status": vehicle(msg.vehicle).mission = msg; break;
    case "plan": S.plans[msg.vehicle] = msg; break;
    case "track": pushTrack(msg.vehicle, msg.pos); break;
    case "detection": addDetection(msg, true); break;
    case "review": updateDetection(msg); break;
    case "person": onPerson(msg); break;
    case "event": addEvent(msg); break;
  }
  renderVehicles();
}

function onState(t) {
  const o = vehicle(t.vehicle);
  o.state = t; S.stateMsgs++;
  pushTrack(t.vehicle, t.pos);
  if (t.footprint) {
    const fps = S.footprints[t.vehicle], last = fps[fps.length - 1];
    const c = t.footprint.reduce((a, p) => [a[0] + p[0] / 4, a[1] + p[1] / 4], [0, 0]);
    if (!last || Math.hypot(c[0] - last.c[0], c[1] - last.c[1]) > 2) {
      fps.push({ c, poly: t.footprint });
      if (fps.length > MAX_FOOTPRINTS) fps.shift();
    }
  }
  if (!S.view.fitted) fit();
}
function pushTrack(v, p) {
  const tr = S.tracks[v] || (S.tracks[v] = []), last = tr[tr.length - 1];
  if (!last || Math.hypot(p[0] - last[0], p[1] - last[1]) > 0.5) {
    tr.push([p[0], p[1]]); if (tr.length > MAX_TRACK) tr.shift();
  }
}
function setDb(db) {
  if (!db) return;
  $("db").textContent = db.available ? "db ok" : "DB: " + db.error;
  $("db").className = "chip " + (db.available ? "ok" : "bad");
}

// ------------------------------------------------------------------ panels
function linkClass(l) {
  if (!l || !l.state_ok) return "bad";
  if (!l.autopilot_connected || (l.failsafe && l.failsafe !== "")) return "warn";
  for (const s of Object.values(l.services || {})) if (!s.alive) return "warn";
  return "ok";
}
function renderLinks() {
  $("links").innerHTML = S.order.map((v) => {
    const l = S.vehicles[v].link;
    const svc = l ? Object.entries(l.services || {}).map(([n, s]) => (s.alive ? "" : "!") + n).join(" ") : "";
    const title = l ? `state age ${fmt(l.state_age_s, 2)} s, autopilot ${l.autopilot_connected ? "connected" : "lost"}, latency ${fmt(l.latency_ms)} ms, setpoints ${fmt(l.setpoint_hz)} Hz; services: ${svc}` : "no data";
    return `<span class="chip ${linkClass(l)}" id="link-${esc(v)}" title="${esc(title)}">${esc(v)} ` +
      `${l ? fmt(l.state_age_s * 1000, 0) + " ms" : "-"}${l && l.mode ? " " + esc(l.mode) : ""}</span>`;
  }).join("");
}
let lastVehRender = 0, vehTimer = null;
function renderVehicles() {
  // at most 5 renders a second, and always one after the last update
  const now = performance.now();
  if (now - lastVehRender < 200) {
    if (!vehTimer) vehTimer = setTimeout(() => { vehTimer = null; renderVehicles(); }, 200);
    return;
  }
  lastVehRender = now;
  $("vehicles").innerHTML = S.order.map((v) => {
    const o = S.vehicles[v], t = o.state, l = o.link, mi = o.mission;
    const pos = t ? `E ${fmt(t.pos[0])} N ${fmt(t.pos[1])} U ${fmt(t.pos[2])} m` : "no telemetry";
    const spd = t ? fmt(Math.hypot(t.vel[0], t.vel[1])) + " m/s" : "";
    const bat = l && l.battery_frac !== null && l.battery_frac !== undefined ? " bat " + fmt(l.battery_frac * 100, 0) + "%" : "";
    const mis = mi ? ` &middot; ${esc(mi.state)} lanes ${mi.lanes_done}/${mi.lanes_total} cov ${fmt(mi.coverage * 100, 0)}%` : "";
    return `<li id="vehicle-${esc(v)}" data-x="${t ? t.pos[0] : ""}" data-y="${t ? t.pos[1] : ""}">` +
      `<span class="dot" style="background:${o.color}"></span><b>${esc(v)}</b> ${pos} ${spd}` +
      `<div class="small">${l ? esc(l.mode || "") : ""}${bat}${mis}</div></li>`;
  }).join("");
}

function thumb(url) {
  if (!thumbs[url]) { const im = new Image(); im.src = url + "?token=" + encodeURIComponent(S.token); thumbs[url] = im; }
  return thumbs[url];
}
function addDetection(d, live) {
  if (d.id !== null && d.id !== undefined) {
    if (S.detIds.has(d.id)) return;
    S.detIds.add(d.id);
  }
  S.detections.push(d);
  if (S.detections.length > 2000) S.detections.shift();
  const li = document.createElement("li");
  li.className = "detection " + (d.review || "unreviewed");
  li.id = "det-" + d.id;
  const url = d.id !== null && d.has_crop ? API + "/detections/" + d.id + "/crop.jpg" : null;
  li.innerHTML = (url ? `<img src="${url}?token=${encodeURIComponent(S.token)}" alt="crop">` : "<span>no crop</span>") +
    `<div><b>${esc(d.vehicle)}</b> #${d.id ?? "unsaved"} score ${fmt(d.score, 2)}<br>` +
    `<span class="small">E ${fmt(d.world_pos[0])} N ${fmt(d.world_pos[1])} m</span><br>` +
    `<button class="op" data-v="confirmed">confirm</button> <button class="op warn" data-v="rejected">reject</button></div>`;
  for (const b of li.querySelectorAll("button")) {
    b.disabled = S.role !== "operator" || d.id === null;
    b.onclick = () => review(d.id, b.dataset.v);
  }
  const ul = $("detections"); ul.insertBefore(li, ul.firstChild);
  while (ul.children.length > 200) ul.removeChild(ul.lastChild);
  $("det-count").textContent = "(" + S.detections.length + ")";
  if (url) d.thumb = thumb(url);
}
function updateDetection(d) {
  const li = $("det-" + d.id);
  if (li) li.className = "detection " + d.review;
  const x = S.detections.find((e) => e.id === d.id);
  if (x) x.review = d.review;
}
async function review(id, verdict) {
  try { await api("POST", "/detections/" + id + "/review", { verdict }); status("detection " + id + " " + verdict); }
  catch (e) { status("review failed: " + e.message, true); }
}
function onPerson(p) {
  const key = p.vehicle + "/" + p.person_id;
  // once verified, stays verified (a later report of the same person may be a weaker view)
  if (S.persons[key] && S.persons[key].verified) p.verified = true;
  S.persons[key] = p;
  if (p.has_crop) p.thumb = thumb(API + "/persons/" + p.vehicle + "/" + p.person_id + "/crop.jpg");
  if (!S.alerted.has(key)) {
    S.alerted.add(key);
    $("alert-text").textContent = `${p.verified ? "" : "CANDIDATE, inspecting: "}${p.person_id} (by ${p.vehicle}, score ${fmt(p.score, 2)}): ` +
      `lat ${fmt(p.lat, 6)}, lon ${fmt(p.lon, 6)} | local E ${fmt(p.world_pos[0])} m, N ${fmt(p.world_pos[1])} m`;
    $("alert").classList.remove("hidden");
  }
}
function addEvent(e) {
  const li = document.createElement("li");
  li.className = e.level || "info";
  const t = e.wall ? new Date(e.wall * 1000).toLocaleTimeString() : "";
  li.textContent = `${t} [${e.source || ""}] ${e.text || ""}${e.accepted === false ? " (refused)" : ""}`;
  const ul = $("events"); ul.insertBefore(li, ul.firstChild);
  while (ul.children.length > 300) ul.removeChild(ul.lastChild);
}

// ------------------------------------------------------------------ commands and missions
async function missionAction(action) {
  const mid = $("mission").value;
  if (!mid) { status("create or choose a mission first", true); return; }
  try {
    const r = await api("POST", `/missions/${mid}/${action}`, { vehicle: $("target").value });
    S.lastCommand = r; status(`${action} sent (${r.command_id})`);
  } catch (e) { status(action + " failed: " + e.message, true); }
}
async function autopilot(command) {
  try {
    const r = await api("POST", "/commands", { command, vehicle: $("target").value });
    S.lastCommand = r; status(`${command} sent to ${r.targets.join(", ")} (${r.command_id})`);
  } catch (e) { status(command + " failed: " + e.message, true); }
}
async function missionSpec() {
  const spec = { name: $("m-name").value || "search", altitude_m: +$("m-alt").value,
    side_overlap: +$("m-overlap").value, speed_mps: +$("m-speed").value };
  const f = $("m-file").files[0];
  const text = f ? await f.text() : $("m-geojson").value;
  if (!text.trim()) throw new Error("give an area: a GeoJSON/.plan file or pasted GeoJSON");
  let data;
  try { data = JSON.parse(text); } catch (e) { throw new Error("area is not JSON: " + e.message); }
  return { spec, data };
}
async function validateMission() {
  try {
    const { spec, data } = await missionSpec();
    if (data.fileType === "Plan") { status("a .plan is checked when created"); return; }
    const r = await api("POST", "/missions/validate", { ...spec, area: data });
    S.preview = r.preview; S.view.fitted = false; fit(); showSummary(r.preview.summary);
  } catch (e) { status("invalid: " + e.message, true); }
}
async function createMission() {
  try {
    const { spec, data } = await missionSpec();
    let m;
    if (data.fileType === "Plan") {
      const q = new URLSearchParams({ name: spec.name, side_overlap: spec.side_overlap, speed_mps: spec.speed_mps });
      m = await api("POST", "/missions/upload?" + q, JSON.stringify(data), true);
    } else m = await api("POST", "/missions", { ...spec, area: data });
    status("mission " + m.id + " created");
    await loadMissions(m.id);
  } catch (e) { status("create failed: " + e.message, true); }
}
function showSummary(s) {
  $("mission-info").textContent = s ? `${s.lanes} lanes, ${fmt(s.area_m2, 0)} m², spacing ${fmt(s.spacing_m)} m, ` +
    `GSD ${fmt(s.gsd_cm, 2)} cm/px, flight ${fmt(s.flight_time_s / 60)} min, energy ${fmt(s.energy_wh)} Wh` : "";
}
async function loadMissions(select) {
  try {
    S.missions = await api("GET", "/missions");
    $("mission").innerHTML = S.missions.map((m) => `<option value="${esc(m.id)}">${esc(m.name)} (${esc(m.id)}, ${esc(m.state)})</option>`).join("");
    const id = select || (S.missions.length ? S.missions[S.missions.length - 1].id : "");
    if (id) { $("mission").value = id; await loadPreview(id); }
  } catch (e) { status("missions: " + e.message, true); }
}
async function loadPreview(id) {
  try { S.preview = await api("GET", "/missions/" + id + "/preview"); showSummary(S.preview.summary); }
  catch (e) { status("preview: " + e.message, true); }
}
async function loadHistory() {
  try {
    const dets = await api("GET", "/detections?limit=200");
    for (const d of dets.reverse()) addDetection(d, false);
    const evs = await api("GET", "/events?limit=100");
    for (const e of evs.reverse()) addEvent(e);
    const persons = await api("GET", "/persons");
    for (const p of persons) { S.alerted.add(p.vehicle + "/" + p.person_id); onPerson(p); }
    if (persons.length) {
      const p = persons[persons.length - 1];
      $("alert-text").textContent = `${p.person_id} (by ${p.vehicle}): lat ${fmt(p.lat, 6)}, lon ${fmt(p.lon, 6)} | local E ${fmt(p.world_pos[0])} m, N ${fmt(p.world_pos[1])} m`;
      $("alert").classList.remove("hidden");
    }
    const tr = await api("GET", "/tracks?limit=20000");
    for (const [v, pts] of Object.entries(tr)) { vehicle(v); S.tracks[v] = pts.map((p) => [p[1], p[2]]).concat(S.tracks[v] || []); }
  } catch (e) { status("history: " + e.message, true); }
}

// ------------------------------------------------------------------ map
function resize() {
  const r = canvas.getBoundingClientRect(), dpr = window.devicePixelRatio || 1;
  canvas.width = Math.max(r.width * dpr, 1); canvas.height = Math.max(r.height * dpr, 1);
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
}
const W = () => canvas.getBoundingClientRect().width, H = () => canvas.getBoundingClientRect().height;
const sx = (x) => W() / 2 + (x - S.view.cx) * S.view.scale;
const sy = (y) => H() / 2 - (y - S.view.cy) * S.view.scale;
function fit() {
  const pts = [];
  if (S.preview) pts.push(...S.preview.area);
  for (const p of Object.values(S.plans)) pts.push(...(p.area || []));
  for (const v of S.order) { const t = S.vehicles[v].state; if (t) pts.push(t.pos); }
  for (const d of S.detections) pts.push(d.world_pos);
  for (const p of Object.values(S.persons)) pts.push(p.world_pos);
  for (const v of S.order) for (const p of (S.tracks[v] || []).slice(-2000)) pts.push(p);
  if (!pts.length) return;
  let [x0, y0, x1, y1] = [Infinity, Infinity, -Infinity, -Infinity];
  for (const p of pts) { x0 = Math.min(x0, p[0]); x1 = Math.max(x1, p[0]); y0 = Math.min(y0, p[1]); y1 = Math.max(y1, p[1]); }
  const span = Math.max(x1 - x0, y1 - y0, 60);
  S.view.cx = (x0 + x1) / 2; S.view.cy = (y0 + y1) / 2;
  S.view.scale = Math.min(W(), H()) / (span * 1.3);
  S.view.fitted = true;
}
function poly(pts, close) {
  ctx.beginPath();
  pts.forEach((p, i) => (i ? ctx.lineTo(sx(p[0]), sy(p[1])) : ctx.moveTo(sx(p[0]), sy(p[1]))));
  if (close) ctx.closePath();
}
function grid() {
  const step = [5, 10, 20, 50, 100, 200, 500, 1000].find((s) => s * S.view.scale > 60) || 1000;
  const x0 = S.view.cx - W() / 2 / S.view.scale, x1 = S.view.cx + W() / 2 / S.view.scale;
  const y0 = S.view.cy - H() / 2 / S.view.scale, y1 = S.view.cy + H() / 2 / S.view.scale;
  ctx.strokeStyle = "#2d353c"; ctx.fillStyle = "#6d7a85"; ctx.lineWidth = 1; ctx.font = "10px sans-serif";
  for (let x = Math.ceil(x0 / step) * step; x <= x1; x += step) {
    ctx.beginPath(); ctx.moveTo(sx(x), 0); ctx.lineTo(sx(x), H()); ctx.stroke(); ctx.fillText(x + " m", sx(x) + 2, 10);
  }
  for (let y = Math.ceil(y0 / step) * step; y <= y1; y += step) {
    ctx.beginPath(); ctx.moveTo(0, sy(y)); ctx.lineTo(W(), sy(y)); ctx.stroke(); ctx.fillText(y + " m", 2, sy(y) - 2);
  }
  ctx.strokeStyle = "#56616b"; ctx.beginPath(); ctx.arc(sx(0), sy(0), 6, 0, 7); ctx.stroke();
  ctx.fillText("home", sx(0) + 8, sy(0) + 4);
}
function drawArea(area, noFly, lanes) {
  if (area && area.length) {
    ctx.fillStyle = "rgba(120,170,255,0.07)"; ctx.strokeStyle = "#7fa8ff"; ctx.lineWidth = 2;
    poly(area, true); ctx.fill(); ctx.stroke();
  }
  for (const z of noFly || []) {
    ctx.fillStyle = "rgba(255,60,60,0.18)"; ctx.strokeStyle = "#ff5050"; ctx.lineWidth = 1.5;
    poly(z, true); ctx.fill(); ctx.stroke();
  }
  if (lanes && lanes.length) {
    ctx.strokeStyle = "rgba(200,210,230,0.55)"; ctx.lineWidth = 1; ctx.setLineDash([6, 4]);
    poly(lanes, false); ctx.stroke(); ctx.setLineDash([]);
  }
}
let lastAutoFit = 0;
function draw() {
  // keep everything in view until the operator pans or zooms (double-click: fit again)
  if (S.view.auto && performance.now() - lastAutoFit > 1000) { lastAutoFit = performance.now(); fit(); }
  ctx.clearRect(0, 0, W(), H());
  grid();
  if (S.preview) drawArea(S.preview.area, [...(S.preview.no_fly || []), ...(S.preview.holes || [])], S.preview.search);
  for (const p of Object.values(S.plans)) drawArea(p.area, p.no_fly, p.path);
  // covered area: every footprint the cameras swept, translucent
  for (const v of S.order) {
    ctx.fillStyle = "rgba(90,200,120,0.10)";
    for (const f of S.footprints[v] || []) { poly(f.poly, true); ctx.fill(); }
  }
  for (const v of S.order) {
    const tr = S.tracks[v];
    if (tr && tr.length > 1) { ctx.strokeStyle = S.vehicles[v].color; ctx.globalAlpha = 0.8; ctx.lineWidth = 1.5; poly(tr, false); ctx.stroke(); ctx.globalAlpha = 1; }
  }
  for (const d of S.detections) {
    const x = sx(d.world_pos[0]), y = sy(d.world_pos[1]);
    ctx.fillStyle = d.review === "rejected" ? "#777" : d.review === "confirmed" ? "#3fdc7a" : "#ffa726";
    ctx.beginPath(); ctx.arc(x, y, 4, 0, 7); ctx.fill();
  }
  const lastDet = S.detections[S.detections.length - 1];
  if (lastDet && lastDet.thumb && lastDet.thumb.complete && lastDet.thumb.naturalWidth) {
    const x = sx(lastDet.world_pos[0]), y = sy(lastDet.world_pos[1]);
    ctx.drawImage(lastDet.thumb, x + 8, y - 44, 36, 36); ctx.strokeStyle = "#ffa726"; ctx.strokeRect(x + 8, y - 44, 36, 36);
  }
  for (const p of Object.values(S.persons)) {
    const x = sx(p.world_pos[0]), y = sy(p.world_pos[1]);
    ctx.strokeStyle = "#ff1744"; ctx.lineWidth = 3; ctx.beginPath(); ctx.arc(x, y, 14, 0, 7); ctx.stroke();
    if (p.thumb && p.thumb.complete && p.thumb.naturalWidth) ctx.drawImage(p.thumb, x - 60, y - 60, 44, 44);
    ctx.fillStyle = "#ff1744"; ctx.font = "bold 12px sans-serif"; ctx.fillText((p.verified ? "PERSON " : "CANDIDATE ") + p.person_id, x + 16, y + 4);
  }
  for (const v of S.order) {
    const o = S.vehicles[v], t = o.state;
    if (!t) continue;
    if (t.footprint) { ctx.strokeStyle = o.color; ctx.lineWidth = 1; poly(t.footprint, true); ctx.stroke(); }
    const x = sx(t.pos[0]), y = sy(t.pos[1]), a = -t.yaw;
    ctx.save(); ctx.translate(x, y); ctx.rotate(a);
    ctx.fillStyle = o.color; ctx.strokeStyle = "#000"; ctx.lineWidth = 1;
    ctx.beginPath(); ctx.moveTo(12, 0); ctx.lineTo(-8, 7); ctx.lineTo(-4, 0); ctx.lineTo(-8, -7); ctx.closePath(); ctx.fill(); ctx.stroke();
    ctx.restore();
    ctx.fillStyle = "#fff"; ctx.font = "bold 11px sans-serif"; ctx.fillText(v + " " + fmt(t.pos[2], 0) + " m", x + 12, y - 10);
  }
  requestAnimationFrame(draw);
}
function mapEvents() {
  let drag = null;
  canvas.addEventListener("mousedown", (e) => { S.view.auto = false; drag = [e.clientX, e.clientY, S.view.cx, S.view.cy]; });
  window.addEventListener("mouseup", () => { drag = null; });
  canvas.addEventListener("mousemove", (e) => {
    const r = canvas.getBoundingClientRect();
    const x = S.view.cx + (e.clientX - r.left - W() / 2) / S.view.scale, y = S.view.cy - (e.clientY - r.top - H() / 2) / S.view.scale;
    $("cursor").textContent = `E ${fmt(x)} m, N ${fmt(y)} m`;
    if (drag) { S.view.cx = drag[2] - (e.clientX - drag[0]) / S.view.scale; S.view.cy = drag[3] + (e.clientY - drag[1]) / S.view.scale; }
  });
  canvas.addEventListener("wheel", (e) => { e.preventDefault(); S.view.auto = false; S.view.scale *= e.deltaY < 0 ? 1.2 : 1 / 1.2; }, { passive: false });
  canvas.addEventListener("dblclick", () => { S.view.auto = true; fit(); });
}

// ------------------------------------------------------------------ start
function bind() {
  $("btn-token").onclick = () => {
    S.token = $("token").value.trim(); localStorage.setItem("gs_token", S.token);
    if (S.ws) { const w = S.ws; S.ws = null; w.close(); }
    start();
  };
  for (const a of ["start", "pause", "resume", "abort"]) $("btn-" + a).onclick = () => missionAction(a);
  for (const c of ["hold", "rtl", "land"]) $("btn-" + c).onclick = () => autopilot(c);
  $("btn-validate").onclick = validateMission;
  $("btn-create").onclick = createMission;
  $("mission").onchange = () => loadPreview($("mission").value);
  $("btn-alert-ack").onclick = () => $("alert").classList.add("hidden");
}
async function start() {
  await whoami();
  if (!S.role) return;
  await loadHistory();
  await loadMissions();
  connect();
}
initToken(); bind(); resize(); mapEvents();
window.addEventListener("resize", resize);
requestAnimationFrame(draw);
start();
