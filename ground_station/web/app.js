// SAR ground station page: plain JS + Leaflet (served by the ground station from its npm
// package: no CDN, works offline). The map is geographic (WGS84 lat/lon, web mercator): the
// stack's ENU metres around home are converted with the home the stream reports. Basemaps: the
// live mosaic of the camera frames and an optional field-laptop tile source, both served by the
// ground station. Data: REST /api/v1 + WebSocket stream.
"use strict";

const API = "/api/v1";
const COLORS = ["#4fc3f7", "#ffb74d", "#ba68c8", "#81c784", "#f06292", "#fff176", "#4db6ac"];
const MAX_FOOTPRINTS = 4000;   // covered-area polygons kept per vehicle
const MAX_TRACK = 20000;

const S = window.gsState = {
  token: "", role: "", vehicles: {}, order: [], tracks: {}, footprints: {}, detections: [],
  detIds: new Set(), persons: {}, plans: {}, preview: null, missions: [], home: null,
  view: { fitted: false, auto: true }, ws: null, wsOpen: false, alerted: new Set(),
  stateMsgs: 0, lastCommand: null, signin: null, basemaps: null,
  mission: "",          // the selected mission: the map, lists and banner are its
  foreign: new Set(),   // persons reported live that belong to another mission
  unknownMissions: new Set(),   // mission ids on the stream the list did not have
  hiddenLive: 0,        // live detections of another mission, not shown
};
const $ = (id) => document.getElementById(id);

// ------------------------------------------------------------------ token and HTTP
function initToken() {
  const m = location.hash.match(/token=([^&]+)/);
  if (m) { S.token = decodeURIComponent(m[1]); localStorage.setItem("gs_token", S.token); }
  else S.token = localStorage.getItem("gs_token") || "";
  $("token").value = S.token;
}
// First contact: the ground station says how to sign in (no token needed to ask). On a
// loopback ground station with development tokens the page signs in as viewer by itself.
async function signinHint() {
  try { S.signin = await (await fetch(API + "/signin")).json(); } catch (e) { S.signin = null; }
  const h = S.signin;
  if (!h) return;
  if (!S.token && h.dev_viewer_token) { S.token = h.dev_viewer_token; $("token").value = S.token; }
  $("signin-hint").textContent = h.hint || "";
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
    if (window.renderPlanVehicles) renderPlanVehicles();
  }
  return S.vehicles[v];
}

function onMessage(msg) {
  switch (msg.type) {
    case "snapshot":
      if (msg.home) setHome(msg.home);
      for (const vv of msg.vehicles) {
        const o = vehicle(vv.vehicle);
        o.link = vv.link; o.mission = vv.mission;
        if (vv.telemetry) onState(vv.telemetry);
        if (vv.plan) S.plans[vv.vehicle] = vv.plan;
      }
      setDb(msg.db); break;
    case "state": onState(msg); break;
    case "link":
      if (msg.home) setHome(msg.home);
      if (msg.mosaic) onMosaic(msg.mosaic);
      for (const [v, l] of Object.entries(msg.vehicles)) vehicle(v).link = l;
      setDb(msg.db); renderLinks(); break;
    case "mission_status":
      vehicle(msg.vehicle).mission = msg;
      if (msg.mission_id && !S.missions.some((m) => m.id === msg.mission_id) && !S.unknownMissions.has(msg.mission_id)) {
        S.unknownMissions.add(msg.mission_id); refreshMissions();   // once per id
      }
      break;
    case "mission": refreshMissions(); break;
    case "ground_link": {
      const o = vehicle(msg.vehicle);
      o.link = { ...(o.link || {}), ground_link: { link: msg.link, since: msg.since, silent_s: msg.silent_s } };
      if (msg.link === "up" && o.groundLost) o.groundBack = Date.now() / 1000;
      o.groundLost = msg.link === "lost";
      renderLinks(); break;
    }
    case "plan": S.plans[msg.vehicle] = msg; break;
    case "track": if (isLive()) pushTrack(msg.vehicle, msg.pos); break;
    case "detection":
      if (isLive()) addDetection(msg, true);
      else { S.hiddenLive++; renderScope(); }
      break;
    case "review": updateDetection(msg); break;
    case "person": onLivePerson(msg); break;
    case "person_review": onPersonReview(msg); break;
    case "event": addEvent(msg); break;
  }
  renderVehicles();
}

function onState(t) {
  const o = vehicle(t.vehicle), first = !o.state;
  o.state = t; S.stateMsgs++;
  if (first && window.renderPlanVehicles) renderPlanVehicles();
  if (!isLive()) return;    // the track and swept area belong to the running mission
  pushTrack(t.vehicle, t.pos);
  if (t.footprint) {
    const fps = S.footprints[t.vehicle], last = fps[fps.length - 1];
    const c = t.footprint.reduce((a, p) => [a[0] + p[0] / 4, a[1] + p[1] / 4], [0, 0]);
    if (!last || Math.hypot(c[0] - last.c[0], c[1] - last.c[1]) > 2) {
      fps.push({ c, poly: t.footprint });
      if (fps.length > MAX_FOOTPRINTS) fps.shift();
    }
  }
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
    const link = l ? `link <span class="tag-${linkClass(l)}">${linkClass(l)}</span> ${fmt(l.state_age_s * 1000, 0)} ms` +
      (l.failsafe ? ` failsafe ${esc(l.failsafe)}` : "") : "no link data";
    const gl = l && l.ground_link;
    const ground = !gl ? "" : gl.link === "lost"
      ? ` &middot; <span class="tag-bad" id="vehicle-${esc(v)}-ground">ground link lost since ${new Date(gl.since * 1000).toLocaleTimeString()}</span>`
      : ` &middot; <span id="vehicle-${esc(v)}-ground">ground link ${esc(gl.link)}${o.groundBack ? " (back " + new Date(o.groundBack * 1000).toLocaleTimeString() + ")" : ""}</span>`;
    const ack = l && l.last_ack ? ` &middot; last ack: ${esc(l.last_ack.command)} ` +
      `${l.last_ack.accepted ? "accepted" : "REFUSED " + esc(l.last_ack.result || "")}` : "";
    return `<li id="vehicle-${esc(v)}" data-x="${t ? t.pos[0] : ""}" data-y="${t ? t.pos[1] : ""}">` +
      `<span class="dot" style="background:${o.color}"></span><b>${esc(v)}</b> ${pos} ${spd}` +
      `<div class="small">${l ? esc(l.mode || "") : ""}${bat}${mis}</div>` +
      `<div class="small" id="vehicle-${esc(v)}-link">${link}${ground}${ack}</div></li>`;
  }).join("");
}

function addDetection(d, live, listed = true) {
  if (d.id !== null && d.id !== undefined) {
    if (S.detIds.has(d.id)) return;
    S.detIds.add(d.id);
  }
  S.detections.push(d);
  if (S.detections.length > 5000) S.detections.shift();
  drawDetection(d);
  $("det-count").textContent = "(" + S.detections.length + ")";
  if (!listed) return;
  const li = document.createElement("li");
  li.className = "detection " + (d.review || "unreviewed");
  li.id = "det-" + d.id;
  const url = d.id !== null && d.has_crop ? API + "/detections/" + d.id + "/crop.jpg" : null;
  li.innerHTML = (url ? `<img src="${url}?token=${encodeURIComponent(S.token)}" alt="crop" loading="lazy">` : "<span>no crop</span>") +
    `<div><b>${esc(d.vehicle)}</b> #${d.id ?? "unsaved"} score ${fmt(d.score, 2)}<br>` +
    `<span class="small">E ${fmt(d.world_pos[0])} N ${fmt(d.world_pos[1])} m</span><br>` +
    `<button class="op" data-v="confirmed">confirm</button> <button class="op warn" data-v="rejected">reject</button></div>`;
  for (const b of li.querySelectorAll("button")) {
    b.disabled = S.role !== "operator" || d.id === null;
    b.onclick = () => review(d.id, b.dataset.v);
  }
  const ul = $("detections"); ul.insertBefore(li, ul.firstChild);
  while (ul.children.length > 200) ul.removeChild(ul.lastChild);
}
function updateDetection(d) {
  const li = $("det-" + d.id);
  if (li) li.className = "detection " + d.review;
  const x = S.detections.find((e) => e.id === d.id);
  if (x) { x.review = d.review; drawDetection(x); }
}
async function review(id, verdict) {
  try { await api("POST", "/detections/" + id + "/review", { verdict }); status("detection " + id + " " + verdict); }
  catch (e) { status("review failed: " + e.message, true); }
}
function personStatus(p) {
  if (p.review === "rejected") return "REJECTED";
  return p.review === "confirmed" || p.verified ? "PERSON" : "CANDIDATE";
}
function onPerson(p) {
  const key = p.vehicle + "/" + p.person_id, old = S.persons[key];
  // once verified, stays verified (a later report of the same person may be a weaker view)
  if (old && old.verified) p.verified = true;
  if (old && p.review === undefined) { p.review = old.review; p.reviewed_by = old.reviewed_by; }
  S.persons[key] = p;
  if (!S.alerted.has(key)) {
    S.alerted.add(key);
    $("alert-text").textContent = `${p.verified ? "" : "CANDIDATE, inspecting: "}${p.person_id} (by ${p.vehicle}, score ${fmt(p.score, 2)}): ` +
      `lat ${fmt(p.lat, 6)}, lon ${fmt(p.lon, 6)} | local E ${fmt(p.world_pos[0])} m, N ${fmt(p.world_pos[1])} m`;
    $("alert").classList.remove("hidden");
  }
  renderPersons();
}
// A person on the stream: the selected mission's (asked of the store once per new person: the
// stream does not say, and a detector re-sends the finds of earlier missions) or hidden.
async function onLivePerson(p) {
  const key = p.vehicle + "/" + p.person_id;
  if (S.persons[key] || !S.mission) { onPerson(p); return; }   // no mission yet: all is shown
  if (!isLive() || S.foreign.has(key)) return;
  const mid = S.mission;
  try {
    const mine = await api("GET", "/persons?mission=" + encodeURIComponent(mid));
    if (mid !== S.mission) return;
    if (mine.some((q) => q.vehicle + "/" + q.person_id === key)) onPerson(p);
    else { S.foreign.add(key); renderScope(); }
  } catch (e) { status("persons: " + e.message, true); }
}
function onPersonReview(r) {
  const p = S.persons[r.vehicle + "/" + r.person_id];
  if (p) { p.review = r.review; p.reviewed_by = r.reviewed_by; renderPersons(); }
}
function renderPersons() {
  const list = Object.values(S.persons);
  $("person-count").textContent = "(" + list.length + ")";
  $("persons").innerHTML = list.map((p) => {
    const st = personStatus(p), id = `person-${esc(p.vehicle)}-${esc(p.person_id)}`;
    const img = p.has_crop ? `<img src="${API}/persons/${esc(p.vehicle)}/${esc(p.person_id)}/crop.jpg?token=${encodeURIComponent(S.token)}" alt="crop">` : "";
    return `<li id="${id}" class="${esc(p.review || "unreviewed")}" data-status="${st}">${img}<div>` +
      `<span class="tag ${st}">${st}</span> <b>${esc(p.person_id)}</b> by ${esc(p.vehicle)} score ${fmt(p.score, 2)}<br>` +
      `<span class="small">lat ${fmt(p.lat, 6)} lon ${fmt(p.lon, 6)}${p.verified ? " &middot; verified by inspection" : ""}` +
      `${p.reviewed_by ? " &middot; " + esc(p.review) + " by " + esc(p.reviewed_by) : ""}</span><br>` +
      `<button class="op" data-v="confirmed" data-k="${esc(p.vehicle)}/${esc(p.person_id)}">confirm</button> ` +
      `<button class="op warn" data-v="rejected" data-k="${esc(p.vehicle)}/${esc(p.person_id)}">reject</button></div></li>`;
  }).join("");
  for (const b of $("persons").querySelectorAll("button")) {
    b.disabled = S.role !== "operator";
    b.onclick = () => reviewPerson(b.dataset.k, b.dataset.v);
  }
}
async function reviewPerson(key, verdict) {
  const [v, pid] = key.split("/");
  try {
    const p = await api("POST", `/persons/${encodeURIComponent(v)}/${encodeURIComponent(pid)}/review`, { verdict });
    onPerson({ ...S.persons[key], ...p }); status(`person ${key} ${verdict}`);
  } catch (e) { status("review failed: " + e.message, true); }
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
// RTL, LAND and abort act on real aircraft: a confirmation step that names the targets.
function targetNames() {
  const v = $("target").value;
  return v ? [v] : S.order.slice();
}
function confirmAction(what) {
  const names = targetNames();
  const who = $("target").value ? names.join(", ") : `the WHOLE FLEET (${names.join(", ") || "no vehicle seen"})`;
  return confirmText(`${what.toUpperCase()} ${who}?`);
}
function confirmText(text) {
  $("confirm-text").textContent = text;
  const dlg = $("confirm");
  return new Promise((resolve) => {
    $("confirm-yes").onclick = () => { dlg.close(); resolve(true); };
    $("confirm-no").onclick = () => { dlg.close(); resolve(false); };
    dlg.oncancel = () => resolve(false);
    dlg.showModal();
  });
}
const NEEDS_CONFIRM = new Set(["rtl", "land", "abort"]);
// A command goes to the coordinator, which orders each vehicle's executor and answers once every
// one acknowledged (resending meanwhile: a vehicle out of radio range gets it when back), or the
// order expired: the status line follows it there (GET /commands/{id}).
async function followCommand(label, cid) {
  for (let i = 0; i < 300; i++) {
    await new Promise((res) => setTimeout(res, 1000));
    let st;
    try { st = await api("GET", "/commands/" + cid); } catch (e) { return; }
    if (S.lastCommand?.command_id !== cid) return;          // a newer command took the line
    if (st.state === "pending") { status(`${label} pending: not yet acknowledged by every vehicle`); continue; }
    const text = st.answer ? st.answer.text : "";
    status(`${label} ${st.state}: ${text}`, st.state !== "done");
    return;
  }
}
async function missionAction(action) {
  const mid = $("mission").value;
  if (!mid) { status("create or choose a mission first", true); return; }
  if (NEEDS_CONFIRM.has(action) && !(await confirmAction(action))) { status(action + " cancelled"); return; }
  try {
    const r = await api("POST", `/missions/${mid}/${action}`, { vehicle: $("target").value });
    S.lastCommand = r; status(`${action} sent (${r.command_id})`);
    followCommand(action, r.command_id);
  } catch (e) { status(action + " failed: " + e.message, true); }
}
async function autopilot(command) {
  if (NEEDS_CONFIRM.has(command) && !(await confirmAction(command))) { status(command + " cancelled"); return; }
  try {
    const r = await api("POST", "/commands", { command, vehicle: $("target").value });
    S.lastCommand = r; status(`${command} sent to ${r.targets.join(", ")} (${r.command_id})`);
    followCommand(command, r.command_id);
  } catch (e) { status(command + " failed: " + e.message, true); }
}
function showSummary(s) {
  $("mission-info").textContent = s ? `${s.lanes} lanes, ${fmt(s.area_m2, 0)} m², spacing ${fmt(s.spacing_m)} m, ` +
    `GSD ${fmt(s.gsd_cm, 2)} cm/px, flight ${fmt(s.flight_time_s / 60)} min, energy ${fmt(s.energy_wh)} Wh` : "";
}
// What arrives belongs to the mission loaded or started last, else to the one created last
// (the store's rule, ground_station/store.py CURRENT_MISSION).
function currentMission() {
  let best = null;
  for (const m of S.missions) if (m.started && (!best || m.started > best.started)) best = m;
  return best ? best.id : (S.missions.length ? S.missions[S.missions.length - 1].id : "");
}
const isLive = () => !S.mission || S.mission === currentMission();
// the page opens on the running mission, else the latest one
function defaultMission() {
  const running = S.missions.filter((m) => ["loaded", "started", "paused"].includes(m.state));
  if (running.length) return running.reduce((a, b) => ((b.started || 0) >= (a.started || 0) ? b : a)).id;
  return S.missions.length ? S.missions[S.missions.length - 1].id : "";
}
function renderMissionOptions() {
  $("mission").innerHTML = S.missions.map((m) => `<option value="${esc(m.id)}">${esc(m.name)} (${esc(m.id)}, ${esc(m.state)})</option>`).join("");
  if (S.mission) $("mission").value = S.mission;
}
async function loadMissions(select) {
  try {
    mark("missions_start");
    S.missions = await api("GET", "/missions");
    renderMissionOptions();
    const id = select || (S.missions.some((m) => m.id === S.mission) ? S.mission : defaultMission());
    if (id && id !== S.mission) await selectMission(id, false);
    else if (id) await loadPreview(id);
    renderScope();
    mark("missions_done");
  } catch (e) { status("missions: " + e.message, true); }
}
let refreshing = null;
function refreshMissions() {
  if (!refreshing) refreshing = api("GET", "/missions").then((ms) => { S.missions = ms; renderMissionOptions(); renderScope(); })
    .catch(() => {}).finally(() => { refreshing = null; });
}
// Another mission chosen: the map, the lists and the banner show its data only.
async function selectMission(id, reloadList) {
  if (reloadList) { S.missions = await api("GET", "/missions"); renderMissionOptions(); }
  S.mission = id; $("mission").value = id;
  clearPicture();
  await Promise.all([loadPreview(id), S.historyLoaded ? loadHistory() : null]);
  renderScope();
}
function clearPicture() {
  S.detections = []; S.detIds.clear(); S.persons = {}; S.alerted = new Set(); S.foreign = new Set();
  S.hiddenLive = 0;
  for (const v of Object.keys(S.tracks)) { S.tracks[v] = []; S.footprints[v] = []; }
  $("detections").innerHTML = ""; $("det-count").textContent = "";
  $("alert").classList.add("hidden");
  if (map) {
    L_.detections.clearLayers(); detMarkers.clear(); L_.tracks.clearLayers(); L_.covered.clearLayers();
    L_.persons.clearLayers();
    for (const o of [trackLines, personMarkers]) for (const k of Object.keys(o)) delete o[k];
    coveredDrawn = {};
    if (S.mosaicLayer) { L_.basemap.removeLayer(S.mosaicLayer); S.mosaicLayer = null; S.mosaicMission = null; }
  }
  renderPersons();
}
function renderScope() {
  const m = S.missions.find((x) => x.id === S.mission);
  if (!m) { $("mission-scope").textContent = ""; return; }
  const others = S.otherPersons || 0;
  $("mission-scope").textContent = `map and lists: mission ${m.name} (${m.id}, ${m.state})` +
    (isLive() ? ", live" : `; not the running one: live data of ${currentMission() || "no mission"} hidden`) +
    (others ? ` · ${others} person(s) found outside this mission hidden` : "") +
    (S.hiddenLive ? ` · ${S.hiddenLive} live detection(s) of another mission hidden` : "");
}
async function loadPreview(id) {
  try { S.preview = await api("GET", "/missions/" + id + "/preview"); showSummary(S.preview.summary); }
  catch (e) { status("preview: " + e.message, true); }
}
let eventsLoaded = false;
async function loadHistory() {
  try {
    const mid = S.mission, q = mid ? "mission=" + encodeURIComponent(mid) : "";
    // one round trip's time for all of it: the requests run side by side
    const [dets, evs, persons, tr, all] = await Promise.all([api("GET", "/detections?limit=1000&" + q),
      eventsLoaded ? [] : api("GET", "/events?limit=100"), api("GET", "/persons?" + q),
      api("GET", "/tracks?limit=20000&" + q), mid ? api("GET", "/persons") : []]);
    if (mid !== S.mission) return;      // another mission was chosen meanwhile
    eventsLoaded = true;
    S.otherPersons = mid ? all.length - persons.length : 0;
    mark("history_fetched");
    const listed = dets.length - 200;   // the list shows the newest 200; the map all of them
    dets.reverse().forEach((d, i) => addDetection(d, false, i >= listed));
    mark("detections_added");
    for (const e of evs.reverse()) addEvent(e);
    for (const p of persons) { S.alerted.add(p.vehicle + "/" + p.person_id); onPerson(p); }
    if (persons.length) {
      const p = persons[persons.length - 1];
      $("alert-text").textContent = `${p.person_id} (by ${p.vehicle}): lat ${fmt(p.lat, 6)}, lon ${fmt(p.lon, 6)} | local E ${fmt(p.world_pos[0])} m, N ${fmt(p.world_pos[1])} m`;
      $("alert").classList.remove("hidden");
    }
    for (const [v, pts] of Object.entries(tr)) { vehicle(v); S.tracks[v] = pts.map((p) => [p[1], p[2]]).concat(S.tracks[v] || []); }
    renderScope();
  } catch (e) { status("history: " + e.message, true); }
}

// ------------------------------------------------------------------ map
// ENU metres around home <-> WGS84, on the ellipsoid's local radii of curvature (what
// pymap3d's enu2geodetic gives within millimetres over a search area's few hundred metres).
const WGS84_A = 6378137.0, WGS84_E2 = 6.69437999014e-3, DEG = Math.PI / 180;
function radii(lat) {
  const s = Math.sin(lat * DEG), w = Math.sqrt(1 - WGS84_E2 * s * s);
  return { N: WGS84_A / w, M: WGS84_A * (1 - WGS84_E2) / (w * w * w) };
}
// ENU [x, y] around `home` (any home: a plan preview's is its drawing's) -> [lat, lon]
function enuAt(home, p) {
  const r = radii(home.lat), alt = home.alt || 0;
  return [home.lat + p[1] / (r.M + alt) / DEG, home.lon + p[0] / ((r.N + alt) * Math.cos(home.lat * DEG)) / DEG];
}
function enuToLatLon(x, y) {
  return S.home ? enuAt(S.home, [x, y]) : null;
}
function latLonToEnu(lat, lon) {
  const h = S.home; if (!h) return null;
  const r = radii(h.lat), alt = h.alt || 0;
  return [(lon - h.lon) * DEG * (r.N + alt) * Math.cos(h.lat * DEG), (lat - h.lat) * DEG * (r.M + alt)];
}
window.gsEnuToLatLon = enuToLatLon;
const ll = (p) => enuToLatLon(p[0], p[1]);
const lls = (pts) => (pts || []).map(ll).filter((q) => q);

let map = null;
const L_ = {};     // layer groups
function setHome(h) {
  const moved = !S.home || S.home.lat !== h.lat || S.home.lon !== h.lon;
  S.home = h;
  if (moved && map) { rebuildStatic(); rebuildDetections(); S.view.fitted = false; redraw(); }
}
function initMap() {
  if (!window.L) {
    $("mapmsg").textContent = "map library missing: install it with `make web` (npm ci --prefix ground_station/web)";
    $("mapmsg").classList.remove("hidden");
    return;
  }
  map = window.gsMap = L.map("map", { preferCanvas: true, zoomControl: true, doubleClickZoom: false,
    maxZoom: 24, attributionControl: false, center: [0, 0], zoom: 2 });   // integer zooms: TileLayer.redraw() keeps a fractional one unrounded
  L.control.scale({ metric: true, imperial: false, maxWidth: 160 }).addTo(map);
  for (const k of ["basemap", "grid", "area", "covered", "tracks", "detections", "persons", "vehicles"])
    L_[k] = L.layerGroup().addTo(map);
  const stop = () => { S.view.auto = false; };
  map.getContainer().addEventListener("wheel", stop, { passive: true });
  map.getContainer().addEventListener("mousedown", stop);
  map.on("dblclick", () => { S.view.auto = true; fit(); });
  map.on("mousemove", (e) => {
    const enu = latLonToEnu(e.latlng.lat, e.latlng.lng);
    $("cursor").textContent = `lat ${e.latlng.lat.toFixed(6)}, lon ${e.latlng.lng.toFixed(6)}` +
      (enu ? ` | E ${fmt(enu[0])} m, N ${fmt(enu[1])} m` : "");
  });
  map.on("moveend zoomend", drawGrid);
  setInterval(redraw, 250);
}
function addBasemaps(b) {
  if (!map || !b) return;
  S.basemaps = b;
  if (b.tiles && !S.tileLayer) {
    S.tileLayer = L.tileLayer(API + "/basemap/{z}/{x}/{y}?token=" + encodeURIComponent(S.token),
      { maxNativeZoom: b.tiles.max_zoom, minNativeZoom: b.tiles.min_zoom, maxZoom: 24,
        minZoom: Math.max(0, b.tiles.min_zoom - 2) });
    L_.basemap.addLayer(S.tileLayer);
  }
  if (b.mosaic) onMosaic(b.mosaic);
}
// the live mosaic: one layer for the newest mission's; redrawn when new tiles were written
function onMosaic(m) {
  if (!map) return;
  // another stored mission's mosaic is not this one's picture
  if (m.mission_id !== S.mission && S.missions.some((x) => x.id === m.mission_id)) return;
  if (!S.mosaicLayer || S.mosaicMission !== m.mission_id) {
    if (S.mosaicLayer) L_.basemap.removeLayer(S.mosaicLayer);
    S.mosaicMission = m.mission_id; S.mosaicVersion = m.version;
    S.mosaicLayer = L.tileLayer(API + "/mosaic/{z}/{x}/{y}.jpg?mission=" + encodeURIComponent(m.mission_id) +
      "&token=" + encodeURIComponent(S.token) + "&v={v}",
      // minZoom: below it nothing is drawn; far below minNativeZoom Leaflet would ask for
      // every native tile of the view (the whole world at zoom 2)
      { maxNativeZoom: m.max_zoom, minNativeZoom: m.min_zoom, minZoom: Math.max(0, m.min_zoom - 2),
        maxZoom: 24, v: () => S.mosaicVersion, className: "mosaic" });
    S.mosaicLayer.once("load", () => { S.mosaicLoadedAt = S.mosaicLoadedAt || performance.now(); });
    L_.basemap.addLayer(S.mosaicLayer);
  } else if (m.version !== S.mosaicVersion) {
    S.mosaicVersion = m.version; S.mosaicLayer.redraw();
  }
}
function drawGrid() {
  if (!map) return;
  L_.grid.clearLayers();
  const b = map.getBounds(), z = map.getZoom();
  // a step in degrees that puts lines about 100 px apart
  const pxPerDeg = 256 * Math.pow(2, z) / 360;
  const steps = [1e-6, 2e-6, 5e-6, 1e-5, 2e-5, 5e-5, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1, 2, 5, 10, 30];
  const step = steps.find((d) => d * pxPerDeg >= 100) || 30;
  const digits = Math.max(0, Math.ceil(-Math.log10(step)));
  const style = { color: "#56616b", weight: 1, opacity: 0.6, interactive: false };
  for (let lon = Math.ceil(b.getWest() / step) * step; lon <= b.getEast(); lon += step) {
    L_.grid.addLayer(L.polyline([[b.getSouth(), lon], [b.getNorth(), lon]], style));
    L_.grid.addLayer(L.marker([b.getNorth(), lon], { interactive: false, icon: L.divIcon(
      { className: "gridlabel", html: lon.toFixed(digits) + "°", iconAnchor: [-2, -2] }) }));
  }
  for (let lat = Math.ceil(b.getSouth() / step) * step; lat <= b.getNorth(); lat += step) {
    L_.grid.addLayer(L.polyline([[lat, b.getWest()], [lat, b.getEast()]], style));
    L_.grid.addLayer(L.marker([lat, b.getWest()], { interactive: false, icon: L.divIcon(
      { className: "gridlabel", html: lat.toFixed(digits) + "°", iconAnchor: [-2, 12] }) }));
  }
}
function fit() {
  if (!map || !S.home) return;
  const pts = [];
  if (S.preview) pts.push(...S.preview.area);
  for (const p of Object.values(S.plans)) if (planShown(p)) pts.push(...(p.area || []));
  for (const v of S.order) { const t = S.vehicles[v].state; if (t) pts.push(t.pos); }
  for (const p of Object.values(S.persons)) pts.push(p.world_pos);
  if (!pts.length) return;
  const b = L.latLngBounds(lls(pts));
  if (window.gsPlan && gsPlan.area) b.extend(gsPlan.area.getBounds());
  if (!b.isValid()) return;
  map.fitBounds(b.pad(0.15), { animate: false, maxZoom: 21 });
  S.view.fitted = true;
}
function areaLayers(area, noFly, lanes, into) {
  if (area && area.length) into.addLayer(L.polygon(lls(area), { color: "#7fa8ff", weight: 2,
    fillColor: "#78aaff", fillOpacity: 0.12, interactive: false, className: "search-area" }));
  for (const z of noFly || []) into.addLayer(L.polygon(lls(z), { color: "#ff5050", weight: 1.5,
    fillColor: "#ff3c3c", fillOpacity: 0.18, interactive: false }));
  if (lanes && lanes.length) into.addLayer(L.polyline(lls(lanes), { color: "#c8d2e6", weight: 1,
    opacity: 0.55, dashArray: "6 4", interactive: false }));
}
// what the static layers (area, no-fly zones, lanes) are drawn from: redrawn when it changes
const staticState = () => JSON.stringify([S.home, S.mission, S.preview && S.preview.summary, Object.keys(S.plans).map((v) => [v, (S.plans[v].path || []).length])]);
// a vehicle's plan on the stream is drawn with the selected mission's picture only
const planShown = (p) => p.mission_id === S.mission ||
  (isLive() && !S.missions.some((m) => m.id === p.mission_id));
let staticKey = "";
function rebuildStatic() {
  if (!map || !S.home) return;
  staticKey = staticState();
  L_.area.clearLayers();
  if (S.preview) areaLayers(S.preview.area, [...(S.preview.no_fly || []), ...(S.preview.holes || [])], S.preview.search, L_.area);
  for (const p of Object.values(S.plans)) if (planShown(p)) areaLayers(p.area, p.no_fly, p.path, L_.area);
}
const detMarkers = new Map();
function detColor(d) { return d.review === "rejected" ? "#777777" : d.review === "confirmed" ? "#3fdc7a" : "#ffa726"; }
function drawDetection(d) {
  if (!map || !S.home) return;
  const key = d.id ?? ("u" + detMarkers.size), q = ll(d.world_pos);
  if (!q) return;
  let m = detMarkers.get(key);
  if (!m) {
    m = L.circleMarker(q, { radius: 4, stroke: false, fillOpacity: 0.9, fillColor: detColor(d) });
    m.bindTooltip(`${esc(d.vehicle)} #${d.id ?? "-"} score ${fmt(d.score, 2)}`);
    L_.detections.addLayer(m); detMarkers.set(key, m);
  } else m.setStyle({ fillColor: detColor(d) });
}
function rebuildDetections() {
  if (!map) return;
  L_.detections.clearLayers(); detMarkers.clear();
  for (const d of S.detections) drawDetection(d);
}
const vehMarkers = {}, trackLines = {}, footprintLines = {}, personMarkers = {};
let coveredDrawn = {};
function redraw() {
  if (!map || !S.home) return;
  if (S.historyLoaded && !S.drawnAt) S.drawnAtPending = true;
  if (staticState() !== staticKey) rebuildStatic();
  if (!S.view.fitted || S.view.auto && performance.now() - (S.view.lastFit || 0) > 3000) {
    S.view.lastFit = performance.now(); fit();
  }
  for (const v of S.order) {
    const o = S.vehicles[v], t = o.state;
    // covered area: every footprint the cameras swept, translucent (incremental)
    const fps = S.footprints[v] || [], done = coveredDrawn[v] || 0;
    for (let i = done; i < fps.length; i++) L_.covered.addLayer(L.polygon(lls(fps[i].poly),
      { stroke: false, fillColor: "#5ac878", fillOpacity: 0.10, interactive: false }));
    coveredDrawn[v] = fps.length;
    const tr = lls(S.tracks[v] || []);
    if (tr.length > 1) {
      if (!trackLines[v]) trackLines[v] = L.polyline(tr, { color: o.color, weight: 1.5, opacity: 0.8, interactive: false }).addTo(L_.tracks);
      else trackLines[v].setLatLngs(tr);
    }
    if (!t) continue;
    const q = ll(t.pos);
    if (t.footprint) {
      const fp = lls(t.footprint);
      if (!footprintLines[v]) footprintLines[v] = L.polygon(fp, { color: o.color, weight: 1, fill: false, interactive: false }).addTo(L_.vehicles);
      else footprintLines[v].setLatLngs(fp);
    }
    if (!vehMarkers[v]) {
      const dot = L.circleMarker(q, { radius: 7, color: "#000", weight: 1, fillColor: o.color, fillOpacity: 1 });
      const head = L.polyline([q, q], { color: o.color, weight: 3, interactive: false });
      const label = L.marker(q, { interactive: false, icon: L.divIcon({ className: "maplabel", html: "", iconAnchor: [-10, 18] }) });
      vehMarkers[v] = { dot, head, label };
      for (const x of [head, dot, label]) L_.vehicles.addLayer(x);
    }
    const mk = vehMarkers[v];
    mk.dot.setLatLng(q); mk.label.setLatLng(q);
    const tip = ll([t.pos[0] + 6 * Math.cos(t.yaw), t.pos[1] + 6 * Math.sin(t.yaw)]);
    mk.head.setLatLngs([q, tip]);
    mk.label.getElement() && (mk.label.getElement().textContent = `${v} ${fmt(t.pos[2], 0)} m`);
  }
  for (const [k, p] of Object.entries(S.persons)) {
    const q = p.lat !== null && p.lat !== undefined ? [p.lat, p.lon] : ll(p.world_pos);
    if (!q) continue;
    const st = personStatus(p), color = st === "REJECTED" ? "#888888" : "#ff1744";
    if (!personMarkers[k]) {
      const ring = L.circleMarker(q, { radius: 14, color, weight: 3, fill: false, interactive: false });
      const dot = L.circleMarker(q, { radius: 6, stroke: false, fillColor: color, fillOpacity: 1 });
      const label = L.marker(q, { interactive: false, icon: L.divIcon({ className: "maplabel person", html: "", iconAnchor: [-18, 6] }) });
      personMarkers[k] = { ring, dot, label };
      for (const x of [ring, dot, label]) L_.persons.addLayer(x);
    }
    const pm = personMarkers[k];
    pm.ring.setStyle({ color }); pm.dot.setStyle({ fillColor: color });
    for (const x of [pm.ring, pm.dot, pm.label]) x.setLatLng(q);
    const el = pm.label.getElement();
    if (el) { el.textContent = `${st} ${p.person_id}`; el.style.color = color; }
  }
  // the first frame with the whole history on the map (sar bench gs-page reads it)
  if (S.drawnAtPending && !S.drawnAt) { S.drawnAt = performance.now(); S.drawnAtPending = false; }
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
  $("mission").onchange = () => selectMission($("mission").value, false);
  $("btn-alert-ack").onclick = () => $("alert").classList.add("hidden");
}
// load stages in ms since navigation start (sar bench gs-page prints them)
const mark = (name) => { (S.marks = S.marks || {})[name] = Math.round(performance.now()); };
async function start() {
  mark("script");
  if (!S.token) await signinHint();
  const [, b] = await Promise.all([whoami(), api("GET", "/basemaps").catch((e) => {
    status("basemaps: " + e.message, true); return null; })]);
  if (!S.role) { if (!S.signin) await signinHint(); return; }
  mark("signed_in");
  if (b && b.home) setHome(b.home);   // draw at once, before the stream's snapshot
  await loadMissions();   // the history shown is the selected mission's
  await loadHistory();
  mark("history");
  S.historyLoaded = true;
  redraw();
  // tiles last: dozens of them would hold the browser's few connections to the ground
  // station while the history (what the coordinator needs first) waits behind them
  if (b) addBasemaps(b);
  connect();
}
function boot() { initToken(); bind(); initMap(); planInit(); start(); }
