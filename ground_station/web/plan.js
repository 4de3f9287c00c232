// Planning on the map: the search area, no-fly zones and home drawn with Geoman (npm
// @geoman-io/leaflet-geoman-free, served by the ground station), vertices dragged, added (click
// a mid-point) and removed (right-click), undo; a live preview from the ground station's
// POST /missions/plan, which runs the planner's own code; start from the preview. Shapes are
// kept in lat/lon; the preview answers ENU metres around the drawing's home.
"use strict";

const P = window.gsPlan = {
  area: null, noFly: [], home: null, states: [], drawing: null, seq: 0, busy: false,
  pending: false, last: null, error: "", changedAt: 0, why: "", timings: [], shownSeq: 0,
  vehicles: {},   // id -> checked
};
const PLAN_STYLE = {
  area: { color: "#ffd54f", weight: 2, fillColor: "#ffd54f", fillOpacity: 0.10 },
  nofly: { color: "#ff5050", weight: 2, fillColor: "#ff3c3c", fillOpacity: 0.22, dashArray: "5 3" },
};
let planLayer = null, previewTimer = null;

function planInit() {
  if (!map || !map.pm) {
    $("plan-hint").textContent = "drawing library missing: `make web` installs it";
    return;
  }
  map.pm.setGlobalOptions({ snappable: false, allowSelfIntersection: false });
  planLayer = L.layerGroup().addTo(map);
  map.on("pm:create", (e) => {
    const kind = P.drawing || "area";
    P.drawing = null;
    const layer = e.layer;
    if (kind === "nofly") P.noFly.push(layer);
    else { if (P.area) map.removeLayer(P.area); P.area = layer; }
    layer.setStyle(PLAN_STYLE[kind]);
    editable(layer);
    hint("");
    changed("draw");
  });
  $("btn-draw-area").onclick = () => drawTool("area");
  $("btn-draw-nofly").onclick = () => drawTool("nofly");
  $("btn-draw-home").onclick = () => drawTool("home");
  $("btn-undo").onclick = undo;
  $("btn-clear").onclick = () => { restore(null); changed("clear"); };
  $("btn-plan-start").onclick = startPlan;
  $("btn-edit-copy").onclick = editCopy;
  $("btn-export-geojson").onclick = exportGeoJSON;
  $("btn-export-plan").onclick = exportPlan;
  $("m-file").onchange = importFile;
  for (const id of ["m-alt", "m-overlap", "m-speed", "m-angle", "m-fence", "m-pattern"])
    $(id).addEventListener(id === "m-pattern" ? "change" : "input", () => schedulePreview("settings"));
  document.addEventListener("keydown", (e) => {
    if ((e.ctrlKey || e.metaKey) && e.key === "z" && !/INPUT|TEXTAREA/.test(e.target.tagName)) {
      e.preventDefault(); undo();
    } else if (e.key === "Escape" && P.drawing) {
      map.pm.disableDraw(); P.drawing = null; hint("");
    }
  });
}
const hint = (t) => { $("plan-hint").textContent = t; };

function drawTool(kind) {
  S.view.auto = false; S.view.fitted = true;   // the map stays where the coordinator draws
  map.pm.disableDraw();
  // a first shape: a search-sized view around home (the map may still show the world, or
  // one vehicle up close)
  const z = map.getZoom();
  if (!P.area && !P.noFly.length && S.home && (z > 18 || z < 12))
    map.setView([S.home.lat, S.home.lon], 18, { animate: false });
  P.drawing = kind;
  if (kind === "home") {
    hint("click the home / launch point");
    map.once("click", (e) => { P.drawing = null; setHomeMarker(e.latlng); hint(""); changed("home"); });
    return;
  }
  hint(kind === "area" ? "click the area's corners; click the first one to close it (Esc: cancel)"
    : "click the no-fly zone's corners; click the first one to close it");
  map.pm.enableDraw("Polygon", { snappable: false, allowSelfIntersection: false,
    pathOptions: PLAN_STYLE[kind], templineStyle: { color: PLAN_STYLE[kind].color },
    hintlineStyle: { color: PLAN_STYLE[kind].color, dashArray: "4 4" } });
}
function editable(layer) {
  layer.pm.enable({ snappable: false, allowSelfIntersection: false });
  layer.on("pm:markerdragend", () => changed("drag"));
  layer.on("pm:vertexadded", () => changed("vertex added"));
  layer.on("pm:vertexremoved", () => changed("vertex removed"));
}
function setHomeMarker(latlng) {
  if (P.home) P.home.setLatLng(latlng);
  else {
    P.home = L.marker(latlng, { draggable: true, title: "home / launch point", icon: L.divIcon({
      className: "homemark", html: "H", iconSize: [18, 18], iconAnchor: [9, 9] }) }).addTo(map);
    P.home.on("dragend", () => changed("home"));
  }
}

// ------------------------------------------------------------------ state and undo
const ring = (layer) => layer.getLatLngs()[0].map((p) => [p.lat, p.lng]);
function snapshot() {
  return { area: P.area ? ring(P.area) : null, noFly: P.noFly.map(ring),
           home: P.home ? [P.home.getLatLng().lat, P.home.getLatLng().lng] : null };
}
function restore(s) {
  if (P.drawing) { map.pm.disableDraw(); P.drawing = null; }
  for (const l of [P.area, ...P.noFly, P.home]) if (l) map.removeLayer(l);
  P.area = null; P.noFly = []; P.home = null;
  if (!s) return;
  const poly = (pts, kind) => { const l = L.polygon(pts, PLAN_STYLE[kind]).addTo(map); editable(l); return l; };
  if (s.area) P.area = poly(s.area, "area");
  P.noFly = s.noFly.map((z) => poly(z, "nofly"));
  if (s.home) setHomeMarker(L.latLng(s.home[0], s.home[1]));
}
function changed(why) {
  if (why !== "undo") P.states.push(snapshot());
  schedulePreview(why);
}
function undo() {
  if (P.drawing && P.drawing !== "home") {   // drawing: the last corner goes
    try { map.pm.Draw.Polygon._removeLastVertex(); } catch (e) { /* no corner yet */ }
    return;
  }
  P.states.pop();
  restore(P.states[P.states.length - 1] || null);
  changed("undo");
}

// ------------------------------------------------------------------ the definition
const num = (id) => ($(id).value.trim() === "" ? null : Number($(id).value));
function homeLatLon() {
  if (P.home) { const h = P.home.getLatLng(); return [h.lat, h.lng, S.home ? S.home.alt || 0 : 0]; }
  return S.home ? [S.home.lat, S.home.lon, S.home.alt || 0] : null;
}
function drawingGeoJSON() {
  if (!P.area) throw new Error("draw the search area first");
  const poly = (layer, role) => {
    const r = layer.getLatLngs()[0].map((p) => [p.lng, p.lat]);
    r.push(r[0]);
    return { type: "Feature", properties: { role }, geometry: { type: "Polygon", coordinates: [r] } };
  };
  const feats = [poly(P.area, "search_area"), ...P.noFly.map((z) => poly(z, "no_fly"))];
  const h = homeLatLon();
  if (!h) throw new Error("no home known yet: place one with 'home'");
  feats.push({ type: "Feature", properties: { role: "home" },
               geometry: { type: "Point", coordinates: [h[1], h[0], h[2]] } });
  return { type: "FeatureCollection", name: $("m-name").value || "search", features: feats };
}
// a vehicle is in the plan once it sends telemetry (one only in an old track is not), unless
// the coordinator unticked it; none: the ground station takes the run's
const inPlan = (v) => P.vehicles[v] !== undefined ? P.vehicles[v] : !!(S.vehicles[v] && S.vehicles[v].state);
function planVehicles() {
  return S.order.filter(inPlan);
}
function planSpec() {
  return { name: $("m-name").value || "search", area: drawingGeoJSON(), altitude_m: num("m-alt"),
           side_overlap: num("m-overlap"), speed_mps: num("m-speed"),
           pattern: $("m-pattern").value || null, grid_angle_deg: num("m-angle"),
           vehicles: planVehicles() };
}
const fenceQuery = () => (num("m-fence") ? "?geofence_m=" + num("m-fence") : "");
function renderPlanVehicles() {
  const box = $("plan-vehicles");
  const now = S.order.map((v) => v + (inPlan(v) ? "+" : "-")).join(" ");
  if (box.dataset.shown === now) return;
  box.dataset.shown = now;
  box.innerHTML = "vehicles: " + (S.order.map((v) => `<label class="inline"><input type="checkbox" ` +
    `value="${esc(v)}" ${inPlan(v) ? "checked" : ""}> ${esc(v)}</label>`).join(" ") || "none seen yet");
  for (const i of box.querySelectorAll("input")) i.onchange = () => { P.vehicles[i.value] = i.checked; schedulePreview("vehicles"); };
}

// ------------------------------------------------------------------ preview
function schedulePreview(why) {
  P.changedAt = performance.now(); P.why = why;
  if (P.last) P.lastAngle = P.last.vehicles.length ? P.last.vehicles[0].grid_angle_deg : null;
  P.last = null;     // what is shown is no longer the drawing's plan: start waits for it
  clearTimeout(previewTimer);
  // typing a number: wait for the next key; a shape change: at once
  previewTimer = setTimeout(runPreview, why === "settings" ? 250 : 0);
}
async function runPreview() {
  if (!P.area) { P.last = null; planLayer && planLayer.clearLayers(); showPlan(null); return; }
  if (P.busy) { P.pending = true; return; }   // one request at a time; the newest goes next
  P.busy = true;
  const seq = ++P.seq, t0 = P.changedAt, why = P.why;
  try {
    const spec = planSpec();
    // A shape changed with the lanes' angle on auto: the planner's search for the best angle
    // is most of its time. First the plan with the angle it chose last (provisional, shown at
    // once), then the plan as it will be flown.
    if (why !== "settings" && spec.grid_angle_deg === null && P.lastAngle !== null &&
        P.lastAngle !== undefined && spec.pattern === "parallel") {
      try {
        const q = await api("POST", "/missions/plan" + fenceQuery(), { ...spec, grid_angle_deg: P.lastAngle });
        if (!P.pending) {
          showPlan(q, true);
          P.timings.push({ why, ms: Math.round(performance.now() - t0), planning_ms: q.planning_ms, provisional: true });
        }
      } catch (e) { /* the plan as flown says what is wrong */ }
    }
    if (P.pending) return;
    const r = await api("POST", "/missions/plan" + fenceQuery(), spec);
    if (!P.pending) {
      P.last = r; P.error = ""; showPlan(r);
      P.shownSeq = seq;
      P.timings.push({ why, ms: Math.round(performance.now() - t0), planning_ms: r.planning_ms });
    }
  } catch (e) {
    P.last = null; P.error = e.message; showPlan(null);
    $("plan-summary").textContent = "cannot plan: " + e.message;
    $("plan-summary").classList.add("bad");
  } finally {
    P.busy = false;
    if (P.pending) { P.pending = false; runPreview(); }
  }
}
function showPlan(r, provisional) {
  $("plan-summary").classList.remove("bad");
  $("plan-summary").classList.toggle("provisional", !!provisional);
  if (planLayer) planLayer.clearLayers();
  const warn = $("plan-warnings");
  if (!r) { if (!P.error) $("plan-summary").textContent = ""; warn.innerHTML = ""; $("plan-out").innerHTML = ""; return; }
  const at = (pts) => pts.map((p) => enuAt(r.home, p));
  r.vehicles.forEach((v, i) => {
    const color = (S.vehicles[v.vehicle] && S.vehicles[v.vehicle].color) || COLORS[i % COLORS.length];
    planLayer.addLayer(L.polyline(at(v.route), { color, weight: 1, opacity: 0.6, dashArray: "3 5", interactive: false }));
    planLayer.addLayer(L.polyline(at(v.search), { color, weight: 2.5, opacity: 0.95, interactive: false, className: "plan-lanes" }));
  });
  for (const s of r.left_over) planLayer.addLayer(L.polyline(at(s), { color: "#9e9e9e", weight: 2, opacity: 0.8, dashArray: "2 4", interactive: false }));
  const s = r.summary;
  $("plan-summary").textContent = (provisional ? "(provisional: lanes at the last angle, the best one follows) " : "") + `${s.lanes} lanes, ${fmt(s.searched_m2, 0)} m² searched of ${fmt(s.area_m2, 0)} m², ` +
    `spacing ${fmt(s.spacing_m)} m, GSD ${fmt(s.gsd_cm, 2)} cm/px at ${fmt(s.altitude_m, 0)} m: a person ${fmt(s.person_px[0], 0)}-${fmt(s.person_px[1], 0)} px; ` +
    `flight ${fmt(s.flight_time_s / 60)} min, energy ${fmt(s.energy_wh)} of ${fmt(s.budget_wh)} Wh (reserve ${fmt(s.reserve_wh)} Wh kept)`;
  $("plan-out").innerHTML = r.vehicles.map((v) => `<li data-vehicle="${esc(v.vehicle)}" class="${v.fits ? "" : "warning"}">` +
    `<b>${esc(v.vehicle)}</b>: ${v.lanes} lanes at ${fmt(v.altitude_m, 0)} m, ${fmt(v.flight_time_s / 60)} min, ` +
    `${fmt(v.energy_wh)} / ${fmt(v.budget_wh)} Wh (${v.fits ? "margin " + fmt(v.margin_wh) : "SHORT " + fmt(-v.margin_wh)} Wh)</li>`).join("");
  warn.innerHTML = r.warnings.map((w) => `<li class="warning" data-code="${esc(w.code)}">${esc(w.text)}</li>`).join("");
}

// ------------------------------------------------------------------ start, import, export
async function startPlan() {
  if (!P.last) {
    status(P.error ? "cannot start: " + P.error : P.area ? "wait for the preview" : "draw the area first", true);
    return;
  }
  let spec;
  try { spec = planSpec(); } catch (e) { status(e.message, true); return; }
  const s = P.last.summary, names = P.last.vehicles.map((v) => v.vehicle);
  const warns = P.last.warnings.length ? ` Warnings: ${P.last.warnings.map((w) => w.text).join("; ")}.` : "";
  if (!(await confirmText(`START the search "${spec.name}" with ${names.join(", ") || "the fleet"}: ` +
      `${s.lanes} lanes, ${fmt(s.flight_time_s / 60)} min?${warns}`))) { status("start cancelled"); return; }
  try {
    const m = await api("POST", "/missions" + fenceQuery(), spec);
    const r = await api("POST", `/missions/${m.id}/start`, { vehicle: "" });
    S.lastCommand = r;
    status(`mission ${m.id} started (${r.command_id})`);
    restore(null); P.states = []; P.last = null; showPlan(null);
    await selectMission(m.id, true);
    followCommand("start", r.command_id);
  } catch (e) { status("start failed: " + e.message, true); }
}
function download(name, text, type) {
  const a = document.createElement("a");
  a.href = URL.createObjectURL(new Blob([text], { type }));
  a.download = name; document.body.appendChild(a); a.click(); a.remove();
  setTimeout(() => URL.revokeObjectURL(a.href), 1000);
}
function exportGeoJSON() {
  try { download(($("m-name").value || "search") + ".geojson", JSON.stringify(drawingGeoJSON(), null, 1), "application/geo+json"); }
  catch (e) { status(e.message, true); }
}
async function exportPlan() {
  try {
    const r = await fetch(API + "/missions/export.plan", { method: "POST", body: JSON.stringify(planSpec()),
      headers: { Authorization: "Bearer " + S.token, "Content-Type": "application/json" } });
    if (!r.ok) throw new Error(r.status + ": " + (await r.text()));
    download(($("m-name").value || "search") + ".plan", await r.text(), "application/json");
  } catch (e) { status("export failed: " + e.message, true); }
}
async function importFile() {
  const f = $("m-file").files[0];
  if (!f) return;
  try {
    const r = await api("POST", "/missions/import?filename=" + encodeURIComponent(f.name), await f.text(), true);
    loadDrawing(r.area);
    if (r.altitude_m) $("m-alt").value = r.altitude_m;
    status(`${f.name}: imported (${r.area.features.length} shapes)`);
  } catch (e) { status("import failed: " + e.message, true); }
  $("m-file").value = "";
}
// a lon/lat FeatureCollection (role search_area / no_fly / home) into the editable shapes
function loadDrawing(gj) {
  const s = { area: null, noFly: [], home: null };
  for (const f of gj.features || []) {
    const g = f.geometry || {}, role = (f.properties || {}).role;
    if (g.type === "Point" && role === "home") s.home = [g.coordinates[1], g.coordinates[0]];
    else if (g.type === "Polygon") {
      const pts = g.coordinates[0].slice(0, -1).map((c) => [c[1], c[0]]);
      if (role === "no_fly" || s.area) s.noFly.push(pts); else s.area = pts;
    }
  }
  restore(s);
  S.view.auto = false; S.view.fitted = true;
  if (P.area) map.fitBounds(P.area.getBounds().pad(0.2), { animate: false, maxZoom: 20 });
  changed("import");
}
window.gsPlanLoad = loadDrawing;

// the selected stored mission into the drawing: its shapes (from its preview, ENU around its
// home) and its settings
function editCopy() {
  const m = S.missions.find((x) => x.id === S.mission), pv = S.preview;
  if (!m || !pv || !pv.summary || !pv.summary.home) { status("choose a mission with a geodetic home first", true); return; }
  const h = pv.summary.home, ring = (pts) => pts.map((p) => { const q = enuAt(h, p); return [q[1], q[0]]; });
  const feats = [{ type: "Feature", properties: { role: "search_area" }, geometry: { type: "Polygon", coordinates: [ring(pv.area)] } }];
  for (const z of [...(pv.no_fly || []), ...(pv.holes || [])])
    feats.push({ type: "Feature", properties: { role: "no_fly" }, geometry: { type: "Polygon", coordinates: [ring(z)] } });
  feats.push({ type: "Feature", properties: { role: "home" }, geometry: { type: "Point", coordinates: [h.lon, h.lat, h.alt || 0] } });
  const d = m.definition || {}, set = (id, v) => { if (v !== undefined && v !== null) $(id).value = v; };
  $("m-name").value = (m.name + " copy").slice(0, 80);
  set("m-alt", d.altitude_m); set("m-overlap", d.side_overlap); set("m-speed", d.speed_mps);
  set("m-pattern", d.pattern); $("m-angle").value = d.grid_angle_deg ?? "";
  if (m.summary && m.summary.geofence_m) $("m-fence").value = m.summary.geofence_m;
  loadDrawing({ type: "FeatureCollection", features: feats });
  status(`mission ${m.id} copied into the drawing`);
}
