// bearloc dashboard: lists the sites (GET /sites), draws the chosen site's room at its own aspect ratio, and redraws
// on every `state` event of that site's stream (GET /sites/{site}/events, the same as /events?site=ID).
// No build step, no dependencies.
// window.bearlocDashboard exposes the site, the latest state and the layout of the last drawing (the browser test
// reads them): scale, offsets, the room's rectangle, every label's box, the cells drawn as uncovered.
"use strict";

const MEASURES = ["euclidean", "naive_bayes", "mahalanobis", "geometric"];
const COLOURS = ["#d1242f", "#1a7f37", "#8250df", "#bf8700", "#0969da", "#cf4b9a", "#57606a", "#116329"];
const ROOM_STROKE = "#222"; // the room's walls, and nothing else, are drawn in this colour (the test finds them)
const HATCH = "#8c959f"; // uncovered cells: the model cannot predict them (too few samples)
const SITES_EVERY_MS = 15000; // how often the site list is read again (sites can be added at run time)
const L = window.bearlocLayout;

const dashboard = { sites: [], defaultSite: null, site: null, state: null, layout: null, events: 0, errors: [] };
window.bearlocDashboard = dashboard;

const canvas = document.getElementById("room");
const ctx = canvas.getContext("2d");
const robotSelect = document.getElementById("robot");
const siteSelect = document.getElementById("site");
const colourOf = new Map();
let source = null; // the EventSource of the site shown

function colour(robotId) {
  if (!colourOf.has(robotId)) colourOf.set(robotId, COLOURS[colourOf.size % COLOURS.length]);
  return colourOf.get(robotId);
}

function pct(v) { return v === null || v === undefined ? "–" : (100 * v).toFixed(1) + "%"; }
function metres(v) { return `${Number(v.toFixed(3))} m`; }

function hatchPattern() {
  const tile = document.createElement("canvas");
  tile.width = tile.height = 8;
  const t = tile.getContext("2d");
  t.strokeStyle = HATCH;
  t.lineWidth = 2;
  t.beginPath();
  t.moveTo(0, 8); t.lineTo(8, 0);
  t.moveTo(-2, 2); t.lineTo(2, -2);
  t.moveTo(6, 10); t.lineTo(10, 6);
  t.stroke();
  return ctx.createPattern(tile, "repeat");
}
const hatch = hatchPattern();

// -- drawing ----------------------------------------------------------------------------------
function canvasBox() {
  // the most the canvas may take: the viewport less the side panel and the header
  const maxW = Math.min(900, Math.max(300, window.innerWidth - 420));
  const maxH = Math.min(760, Math.max(220, window.innerHeight - 170));
  return { maxW, maxH };
}

function draw() {
  const site = dashboard.site;
  if (!site) return;
  const { maxW, maxH } = canvasBox();
  const f = L.frameOf(site, maxW, maxH);
  if (canvas.width !== f.width) canvas.width = f.width;
  if (canvas.height !== f.height) canvas.height = f.height;
  canvas.parentElement.style.width = `calc(${f.width}px + 1rem + 2px)`; // the legend wraps to the drawing's width
  ctx.font = `${L.FONT_PX}px system-ui, sans-serif`;
  ctx.textBaseline = "top";
  const labels = L.labelPlacer(f.width, f.height, (t) => ctx.measureText(t).width);
  ctx.fillStyle = "#fff";
  ctx.fillRect(0, 0, f.width, f.height);

  const state = dashboard.state && dashboard.state.site === site.id ? dashboard.state : null;
  const cw = site.width / site.cols, ch = site.height / site.rows;
  const cwPx = cw * f.scale, chPx = ch * f.scale;
  const shadedRobot = chosenRobot(state);
  const probs = probabilitiesOf(shadedRobot, site.rows * site.cols);
  const pmax = probs ? Math.max(...probs) : 1;
  const uncovered = new Set(state && state.coverage ? state.coverage.uncovered : []);
  const shaded = [];
  let hiddenCellLabels = 0;
  // cells: numbered row by row from (0, 0), shaded by P(cell | bearings) of the chosen robot; uncovered ones hatched
  for (let cell = 1; cell <= site.rows * site.cols; cell++) {
    const row = Math.floor((cell - 1) / site.cols), col = (cell - 1) % site.cols;
    const x = f.px(col * cw), y = f.py((row + 1) * ch);
    if (probs && probs[cell - 1] > 0) {
      ctx.fillStyle = `rgba(31, 111, 235, ${(0.85 * probs[cell - 1]) / (pmax || 1)})`;
      ctx.fillRect(x, y, cwPx, chPx);
    }
    if (uncovered.has(cell)) {
      ctx.fillStyle = hatch;
      ctx.fillRect(x, y, cwPx, chPx);
      shaded.push(cell);
    }
    ctx.strokeStyle = "#ccc";
    ctx.lineWidth = 1;
    ctx.strokeRect(x, y, cwPx, chPx);
    const text = String(cell), w = ctx.measureText(text).width;
    if (w + 6 <= cwPx && L.LABEL_H + 4 <= chPx) {
      const box = labels.place("cell", text, () => [[x + 3, y + 2]], true);
      if (uncovered.has(cell)) backdrop(box); // readable over the hatch
      ctx.fillStyle = "#888";
      ctx.fillText(box.text, box.x, box.y + 1);
    } else {
      hiddenCellLabels += 1; // too small to number legibly; the caption says so
    }
  }
  ctx.strokeStyle = ROOM_STROKE;
  ctx.lineWidth = 2;
  ctx.strokeRect(f.room.x, f.room.y, f.room.w, f.room.h);

  // axis: the room's corners in metres
  ctx.fillStyle = "#555";
  const axis = (text, candidates) => {
    const box = labels.place("axis", text, candidates);
    ctx.fillText(box.text, box.x, box.y + 1);
  };
  const { x: rx, y: ry, w: rw, h: rh } = f.room;
  axis("0", (w) => [[rx - w - 4, ry + rh + 3], [rx - w - 4, ry + rh - L.LABEL_H]]);
  const below = ry + rh + 3, above = ry - L.LABEL_H - 2;
  axis(metres(site.width), (w) => [[rx + rw - w, below], [rx + rw + 4, below], [rx + rw - w - 2, ry + rh - L.LABEL_H - 2]]);
  axis(metres(site.height), (w) => [[rx - w - 4, ry], [rx - w - 4, above], [rx + 3, above]]);

  // landmarks with a position; those without one are listed under the canvas
  for (const lm of site.landmarks.filter(L.isPlaced)) {
    const x = f.px(lm.x), y = f.py(lm.y);
    ctx.fillStyle = "#bf8700";
    ctx.beginPath();
    ctx.moveTo(x, y - 9);
    ctx.lineTo(x + 8, y + 6);
    ctx.lineTo(x - 8, y + 6);
    ctx.closePath();
    ctx.fill();
    const box = labels.place("landmark", lm.id, (w) => L.around(x, y, w, 11));
    backdrop(box);
    ctx.fillStyle = "#555";
    ctx.fillText(box.text, box.x, box.y + 1);
  }

  // caption: the site and its size, in the strip under the drawing
  const caption =
    `${site.id}: ${metres(site.width)} × ${metres(site.height)}, ${site.rows} × ${site.cols} cells of ` +
    `${metres(cw)} × ${metres(ch)}` + (hiddenCellLabels ? " (too small to number)" : "");
  const capY = f.height - L.CAPTION_H + 3;
  const cap = labels.place("caption", caption, (w) => [[(f.width - w) / 2, capY], [2, capY]]);
  ctx.fillStyle = "#555";
  ctx.fillText(cap.text, cap.x, cap.y + 1);

  const headings = state ? drawRobots(state, f, labels) : [];
  dashboard.layout = {
    site: site.id,
    canvas: { width: f.width, height: f.height },
    scale: f.scale,
    offset: f.offset,
    bounds: f.bounds,
    room: f.room,
    labels: labels.boxes.map((b) => ({ kind: b.kind, text: b.text, x: b.x, y: b.y, w: b.w, h: b.h })),
    shaded,
    hiddenCellLabels,
    unplaced: site.landmarks.filter((lm) => !L.isPlaced(lm)).map((lm) => lm.id),
    headings,
  };
}

// robots: truth (filled dot) and estimate (ring), joined by a dashed line, each labelled with its id; an estimate
// with a heading (robot-frame bearings, geometric measure) gets an arrow from its ring the way the robot faces.
// Returns the arrows drawn: [{robot, heading, from: [x, y], to: [x, y]}] in canvas pixels.
function drawRobots(state, f, labels) {
  const arrows = [];
  for (const r of state.robots) {
    const c = colour(r.robot_id);
    const t = r.truth, e = r.estimate && r.estimate.position ? r.estimate : null;
    if (t && e) {
      ctx.strokeStyle = c;
      ctx.lineWidth = 1;
      ctx.setLineDash([4, 3]);
      ctx.beginPath();
      ctx.moveTo(f.px(t.x), f.py(t.y));
      ctx.lineTo(f.px(e.position.x), f.py(e.position.y));
      ctx.stroke();
      ctx.setLineDash([]);
    }
    if (t) {
      ctx.fillStyle = c;
      ctx.beginPath();
      ctx.arc(f.px(t.x), f.py(t.y), 6, 0, 2 * Math.PI);
      ctx.fill();
    }
    if (e) {
      ctx.strokeStyle = c;
      ctx.lineWidth = 3;
      ctx.beginPath();
      ctx.arc(f.px(e.position.x), f.py(e.position.y), 9, 0, 2 * Math.PI);
      ctx.stroke();
      if (typeof e.heading === "number") arrows.push(drawHeading(r.robot_id, c, f, e.position, e.heading));
    }
    const at = t || (e && e.position);
    if (at) {
      const x = f.px(at.x), y = f.py(at.y);
      ctx.font = `bold ${L.FONT_PX}px system-ui, sans-serif`; // measured in the font it is drawn in
      const box = labels.place("robot", r.robot_id, (w) => [
        [x + 11, y - 8 - L.LABEL_H / 2], [x - 11 - w, y - 8 - L.LABEL_H / 2], ...L.around(x, y, w, 12),
      ]);
      backdrop(box);
      ctx.fillStyle = c;
      ctx.fillText(box.text, box.x, box.y + 1);
      ctx.font = `${L.FONT_PX}px system-ui, sans-serif`;
    }
  }
  return arrows;
}

/** An arrow from the ring at ``at`` (metres) the way ``heading`` points (radians, counter-clockwise from +x;
 * the canvas's y axis points down), 24 px long with a 7 px head; returns where it was drawn. */
function drawHeading(robotId, c, f, at, heading) {
  const x0 = f.px(at.x), y0 = f.py(at.y);
  const dx = Math.cos(heading), dy = -Math.sin(heading);
  const x1 = x0 + 24 * dx, y1 = y0 + 24 * dy;
  ctx.strokeStyle = c;
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.moveTo(x0 + 9 * dx, y0 + 9 * dy);
  ctx.lineTo(x1, y1);
  for (const side of [-1, 1]) {
    const a = Math.atan2(dy, dx) + Math.PI + side * 0.5;
    ctx.moveTo(x1, y1);
    ctx.lineTo(x1 + 7 * Math.cos(a), y1 + 7 * Math.sin(a));
  }
  ctx.stroke();
  return { robot: robotId, heading, from: [x0, y0], to: [x1, y1] };
}

/** A light backdrop under a label's box, so the label reads over cell numbers, hatching and lines. */
function backdrop(box) {
  ctx.fillStyle = "rgba(255, 255, 255, 0.85)";
  ctx.fillRect(box.x - 1, box.y, box.w + 2, box.h);
}

/** P(cell) of a robot's estimate, from its `top` cells (the rest are near 0); null without one (a SOM-only model). */
function probabilitiesOf(robot, nCells) {
  const top = robot && robot.estimate ? robot.estimate.top : null;
  if (!top || !top.length) return null;
  const probs = new Float64Array(nCells);
  for (const [cell, p] of top) if (cell >= 1 && cell <= nCells) probs[cell - 1] = p;
  return probs;
}

function chosenRobot(state) {
  if (!state || !state.robots.length) return null;
  const wanted = robotSelect.value;
  if (wanted) return state.robots.find((r) => r.robot_id === wanted) || null;
  return state.robots.find((r) => r.estimate && r.estimate.top) || null;
}

// -- side panel -------------------------------------------------------------------------------
function renderPanel(state) {
  const model = state.model;
  const modelBadge = document.getElementById("model");
  modelBadge.textContent = model ? `model v${model.version} (${model.n_observations} obs)` : "no model yet";
  modelBadge.className = model ? "badge on" : "badge";
  document.getElementById("ingested").textContent = `${state.n_observations} observations`;
  const cov = state.coverage;
  document.getElementById("coverage").textContent = cov
    ? `${cov.n_cells - cov.uncovered.length} of ${cov.n_cells} cells covered`
    : "";

  const measures = document.querySelector("#measures tbody");
  measures.replaceChildren(
    ...MEASURES.map((m) => {
      const held = model && model.accuracy ? model.accuracy[m] : null;
      const run = state.running[m] || { n: 0, accuracy: null };
      return rowOf([m, pct(held), run.n ? `${pct(run.accuracy)} (n=${run.n})` : "–"]);
    }),
  );

  const robots = document.querySelector("#robots tbody");
  robots.replaceChildren(
    ...state.robots.map((r) => {
      const e = r.estimate;
      const tr = rowOf([
        r.robot_id,
        r.alive ? "yes" : "no",
        String(r.n_observations),
        e ? (e.cell !== null ? String(e.cell) : "n" + e.neuron) : "–",
        e ? "v" + e.model_version : "–",
        r.running.n ? pct(r.running.accuracy) : "–",
      ]);
      tr.firstChild.style.color = colour(r.robot_id);
      return tr;
    }),
  );

  const known = new Set([...robotSelect.options].map((o) => o.value));
  for (const r of state.robots) {
    if (!known.has(r.robot_id)) robotSelect.add(new Option(r.robot_id, r.robot_id));
  }
}

function renderSite(site) {
  const list = document.getElementById("unplaced");
  const missing = site.landmarks.filter((lm) => !L.isPlaced(lm)).map((lm) => lm.id);
  list.textContent = missing.length ? `Landmarks without a position (not drawn): ${missing.join(", ")}` : "";
  const emptyTables = [document.querySelector("#measures tbody"), document.querySelector("#robots tbody")];
  for (const body of emptyTables) body.replaceChildren();
  document.getElementById("model").textContent = "no model yet";
  document.getElementById("model").className = "badge";
  document.getElementById("ingested").textContent = "0 observations";
  document.getElementById("coverage").textContent = "";
}

function rowOf(cells) {
  const tr = document.createElement("tr");
  for (const text of cells) {
    const td = document.createElement("td");
    td.textContent = text;
    tr.appendChild(td);
  }
  return tr;
}

// -- sites and streams ------------------------------------------------------------------------
function showSite(id) {
  const site = dashboard.sites.find((s) => s.id === id);
  if (!site) return;
  if (source) source.close();
  source = null;
  dashboard.site = site;
  dashboard.state = null;
  dashboard.events = 0;
  colourOf.clear();
  robotSelect.replaceChildren(new Option("(first with an estimate)", ""));
  siteSelect.value = id;
  const url = new URL(window.location.href);
  url.searchParams.set("site", id);
  window.history.replaceState(null, "", url);
  renderSite(site);
  draw();
  connect(site.id);
}

function connect(siteId) {
  const badge = document.getElementById("connection");
  const es = new EventSource(`/sites/${encodeURIComponent(siteId)}/events`); // = /events?site=ID
  source = es;
  es.addEventListener("open", () => { badge.textContent = "live"; badge.className = "badge on"; });
  es.addEventListener("error", () => { badge.textContent = "reconnecting…"; badge.className = "badge off"; });
  es.addEventListener("state", (ev) => {
    const doc = JSON.parse(ev.data);
    if (es !== source || !dashboard.site || doc.site !== dashboard.site.id) return; // a stream of a site left behind
    dashboard.state = doc;
    dashboard.events += 1;
    renderPanel(doc);
    draw();
  });
}

function fillSites(list) {
  dashboard.sites = list.sites;
  dashboard.defaultSite = list.default;
  const chosen = siteSelect.value;
  siteSelect.replaceChildren(
    ...list.sites.map((s) => new Option(`${s.id} (${s.width} × ${s.height} m)`, s.id)),
  );
  if (chosen) siteSelect.value = chosen;
}

function readSites() {
  return fetch("/sites").then((r) => {
    if (!r.ok) throw new Error(`GET /sites answered ${r.status}`);
    return r.json();
  });
}

siteSelect.addEventListener("change", () => showSite(siteSelect.value));
robotSelect.addEventListener("change", draw);
window.addEventListener("resize", draw);

readSites()
  .then((list) => {
    fillSites(list);
    const wanted = new URL(window.location.href).searchParams.get("site");
    showSite(list.sites.some((s) => s.id === wanted) ? wanted : list.default);
    setInterval(() => readSites().then(fillSites).catch(() => {}), SITES_EVERY_MS);
  })
  .catch((err) => {
    dashboard.errors.push(String(err));
    document.getElementById("connection").textContent = String(err);
  });
