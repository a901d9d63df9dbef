// softarm operator page: polls /api/health, /api/state and /api/controller and embeds the viser view.
"use strict";

const POLL_MS = 500;

const $ = (id) => document.getElementById(id);

function fmt(value, digits) {
  return typeof value === "number" && Number.isFinite(value) ? value.toFixed(digits) : "\u2013";
}

function setConnection(text, kind) {
  const badge = $("connection");
  badge.textContent = text;
  badge.className = `badge badge-${kind}`;
}

async function getJson(path) {
  const response = await fetch(path, { cache: "no-store" });
  if (!response.ok) throw new Error(`${path}: HTTP ${response.status}`);
  return response.json();
}

// The viser server runs on the same machine as this page; use the page's host
// name so the view works from another computer too, and only take viser's port.
function viserUrlFor(reported) {
  const url = new URL(reported);
  url.hostname = window.location.hostname;
  return url.toString();
}

let viserSrc = null;

function showViser(reportedUrl) {
  if (!reportedUrl) return;
  const src = viserUrlFor(reportedUrl);
  if (src === viserSrc) return;
  viserSrc = src;
  $("viser").src = src;
  $("viser-link").href = src;
}

let jointNames = { plant: null, names: [] };

async function loadJointNames(plant) {
  if (jointNames.plant === plant) return;
  const info = await getJson("/api/plant");
  jointNames = { plant: info.name, names: info.joint_names };
}

const deg = (rad) => (rad === null || rad === undefined ? "\u2013" : fmt((rad * 180) / Math.PI, 1));

function showJoints(qRad, goalRad) {
  const body = $("joints");
  if (body.rows.length !== qRad.length) {
    body.replaceChildren();
    qRad.forEach(() => {
      const row = body.insertRow();
      row.insertCell();
      row.insertCell();
      row.insertCell();
    });
  }
  qRad.forEach((q, i) => {
    const cells = body.rows[i].cells;
    cells[0].textContent = jointNames.names[i] || `J${i + 1}`;
    cells[1].textContent = deg(q);
    cells[2].textContent = deg(goalRad[i]);
  });
}

function showController(ctl) {
  $("controller").textContent = ctl.name;
  const closed = ctl.name !== "open-loop";
  $("control-rate").textContent = closed ? fmt(ctl.control_rate_hz, 0) : "\u2013";
  $("control-target").textContent = closed ? fmt(ctl.rate_hz, 0) : "\u2013";
  $("step-last").textContent = fmt(ctl.step_time_us, 0);
  $("step-median").textContent = fmt(ctl.median_step_time_us, 0);
  $("deadline-misses").textContent = `${ctl.deadline_misses} (${ctl.skipped_ticks} ticks skipped)`;
  $("solver-failures").textContent = String(ctl.solver_failures);
  $("controller-faults").textContent = String(ctl.faults);
  const fault = $("last-fault");
  fault.hidden = !ctl.last_fault;
  fault.textContent = ctl.last_fault ? `last fault: ${ctl.last_fault}` : "";
}

async function poll() {
  try {
    const [health, state, ctl] = await Promise.all([
      getJson("/api/health"),
      getJson("/api/state"),
      getJson("/api/controller"),
    ]);
    showViser(health.viser_url);
    await loadJointNames(state.plant);
    $("plant").textContent = health.plant;
    $("sim-time").textContent = fmt(state.t_s, 2);
    $("loop-rate").textContent = fmt(health.loop_rate_hz, 0);
    $("rtf").textContent = fmt(health.real_time_factor, 2);
    $("payload").textContent = fmt(state.payload_kg, 2);
    $("faults").textContent = state.faults.length ? state.faults.join(", ") : "none";
    showJoints(state.q_rad, state.q_goal_rad);
    showController(ctl);
    if (health.status === "ok") setConnection("running", "ok");
    else setConnection(health.status, "wait");
  } catch (err) {
    setConnection("no connection", "bad");
  } finally {
    window.setTimeout(poll, POLL_MS);
  }
}

poll();
