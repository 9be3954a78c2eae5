// bearloc dashboard: draws GET /world once, then redraws on every `state` event of GET /events.
// No build step, no dependencies. window.bearlocDashboard exposes the latest state (the browser test reads it).
"use strict";

const MEASURES = ["euclidean", "naive_bayes", "mahalanobis"];
const COLOURS = ["#d1242f", "#1a7f37", "#8250df", "#bf8700", "#0969da", "#cf4b9a", "#57606a", "#116329"];

const dashboard = { world: null, state: null, events: 0, errors: [] };
window.bearlocDashboard = dashboard;

const canvas = document.getElementById("room");
const ctx = canvas.getContext("2d");
const robotSelect = document.getElementById("robot");
const colourOf = new Map();

function colour(robotId) {
  if (!colourOf.has(robotId)) colourOf.set(robotId, COLOURS[colourOf.size % COLOURS.length]);
  return colourOf.get(robotId);
}

function pct(v) { return v === null || v === undefined ? "–" : (100 * v).toFixed(1) + "%"; }

// -- geometry: metres in the room frame (y up) -> canvas pixels ------------------------------
function viewOf(world) {
  const xs = [0, world.width, ...world.landmarks.map((p) => p.x)];
  const ys = [0, world.height, ...world.landmarks.map((p) => p.y)];
  const pad = 0.4;
  const x0 = Math.min(...xs) - pad, x1 = Math.max(...xs) + pad;
  const y0 = Math.min(...ys) - pad, y1 = Math.max(...ys) + pad;
  const scale = Math.min(canvas.width / (x1 - x0), canvas.height / (y1 - y0));
  return { px: (x) => (x - x0) * scale, py: (y) => canvas.height - (y - y0) * scale, scale };
}

function draw() {
  const world = dashboard.world;
  if (!world) return;
  const v = viewOf(world);
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const cw = world.width / world.cols, ch = world.height / world.rows;
  const state = dashboard.state;
  const shaded = chosenRobot(state);
  const probs = shaded && shaded.estimate ? shaded.estimate.probabilities : null; // null: neuron-only model
  const pmax = probs ? Math.max(...probs) : 1;
  // cells, shaded by P(cell | bearings) of the chosen robot
  for (let cell = 1; cell <= world.rows * world.cols; cell++) {
    const row = Math.floor((cell - 1) / world.cols), col = (cell - 1) % world.cols;
    const x = v.px(col * cw), y = v.py((row + 1) * ch), w = cw * v.scale, h = ch * v.scale;
    ctx.fillStyle = probs ? `rgba(31, 111, 235, ${(0.85 * probs[cell - 1]) / (pmax || 1)})` : "#fff";
    ctx.fillRect(x, y, w, h);
    ctx.strokeStyle = "#bbb";
    ctx.lineWidth = 1;
    ctx.strokeRect(x, y, w, h);
    ctx.fillStyle = "#999";
    ctx.font = "12px system-ui";
    ctx.fillText(String(cell), x + 4, y + 14);
  }
  ctx.strokeStyle = "#222";
  ctx.lineWidth = 2;
  ctx.strokeRect(v.px(0), v.py(world.height), world.width * v.scale, world.height * v.scale);
  // landmarks
  world.landmarks.forEach((p, i) => {
    ctx.fillStyle = "#bf8700";
    ctx.beginPath();
    ctx.moveTo(v.px(p.x), v.py(p.y) - 9);
    ctx.lineTo(v.px(p.x) + 8, v.py(p.y) + 6);
    ctx.lineTo(v.px(p.x) - 8, v.py(p.y) + 6);
    ctx.closePath();
    ctx.fill();
    ctx.fillStyle = "#555";
    ctx.fillText("L" + (i + 1), v.px(p.x) + 10, v.py(p.y) + 4);
  });
  if (!state) return;
  // robots: truth (filled dot) and estimate (ring), joined by a line
  for (const r of state.robots) {
    const c = colour(r.robot_id);
    const t = r.truth, e = r.estimate && r.estimate.position ? r.estimate : null;
    if (t && e) {
      ctx.strokeStyle = c;
      ctx.setLineDash([4, 3]);
      ctx.beginPath();
      ctx.moveTo(v.px(t.x), v.py(t.y));
      ctx.lineTo(v.px(e.position.x), v.py(e.position.y));
      ctx.stroke();
      ctx.setLineDash([]);
    }
    if (t) {
      ctx.fillStyle = c;
      ctx.beginPath();
      ctx.arc(v.px(t.x), v.py(t.y), 6, 0, 2 * Math.PI);
      ctx.fill();
    }
    if (e) {
      ctx.strokeStyle = c;
      ctx.lineWidth = 3;
      ctx.beginPath();
      ctx.arc(v.px(e.position.x), v.py(e.position.y), 9, 0, 2 * Math.PI);
      ctx.stroke();
    }
    const at = t || (e && e.position);
    if (at) {
      ctx.fillStyle = c;
      ctx.font = "bold 12px system-ui";
      ctx.fillText(r.robot_id, v.px(at.x) + 11, v.py(at.y) - 8);
    }
  }
}

function chosenRobot(state) {
  if (!state || !state.robots.length) return null;
  const wanted = robotSelect.value;
  if (wanted) return state.robots.find((r) => r.robot_id === wanted) || null;
  return state.robots.find((r) => r.estimate && r.estimate.probabilities) || null;
}

// -- side panel -------------------------------------------------------------------------------
function renderPanel(state) {
  const model = state.model;
  const modelBadge = document.getElementById("model");
  modelBadge.textContent = model ? `model v${model.version} (${model.n_observations} obs)` : "no model yet";
  modelBadge.className = model ? "badge on" : "badge";
  document.getElementById("ingested").textContent = `${state.n_observations} observations`;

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

function rowOf(cells) {
  const tr = document.createElement("tr");
  for (const text of cells) {
    const td = document.createElement("td");
    td.textContent = text;
    tr.appendChild(td);
  }
  return tr;
}

// -- wiring -----------------------------------------------------------------------------------
function connect() {
  const badge = document.getElementById("connection");
  const source = new EventSource("/events");
  source.addEventListener("open", () => { badge.textContent = "live"; badge.className = "badge on"; });
  source.addEventListener("error", () => { badge.textContent = "reconnecting…"; badge.className = "badge off"; });
  source.addEventListener("state", (ev) => {
    dashboard.state = JSON.parse(ev.data);
    dashboard.events += 1;
    renderPanel(dashboard.state);
    draw();
  });
}

robotSelect.addEventListener("change", draw);

fetch("/world")
  .then((r) => { if (!r.ok) throw new Error(`GET /world answered ${r.status}`); return r.json(); })
  .then((world) => { dashboard.world = world; draw(); connect(); })
  .catch((err) => { dashboard.errors.push(String(err)); document.getElementById("connection").textContent = String(err); });
