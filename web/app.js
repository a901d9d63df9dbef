// softarm operator page: polls /api/health, /api/state and /api/controller, embeds the viser view,
// attaches payloads (PUT /api/payload) and engages / clears the emergency stop (POST /api/estop[/clear]).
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

function showJoints(qRad, goalRad, refRad) {
  const body = $("joints");
  if (body.rows.length !== qRad.length) {
    body.replaceChildren();
    qRad.forEach(() => {
      const row = body.insertRow();
      for (let c = 0; c < 4; c += 1) row.insertCell();
    });
  }
  qRad.forEach((q, i) => {
    const cells = body.rows[i].cells;
    cells[0].textContent = jointNames.names[i] || `J${i + 1}`;
    cells[1].textContent = deg(q);
    cells[2].textContent = deg(goalRad[i]);
    cells[3].textContent = refRad ? deg(refRad[i]) : "\u2013";
  });
}

function showAdaptation(state) {
  $("adaptive-law").textContent = state.adaptive_law || "not adaptive";
  const omega = state.omega_rad_s2;
  $("omega").textContent = omega ? fmt(Math.max(0, ...omega.map((v) => Math.abs(v || 0))), 2) : "\u2013";
}

function showPayload(kg) {
  const lb = kg / 0.45359237;
  document.querySelectorAll("#payload-buttons button").forEach((button) => {
    button.classList.toggle("active", Math.abs(Number(button.dataset.lb) - lb) < 1e-6);
  });
}

async function setPayload(lb) {
  const error = $("payload-error");
  try {
    const response = await fetch("/api/payload", {
      method: "PUT",
      headers: { "content-type": "application/json" },
      body: JSON.stringify({ lb }),
    });
    const body = await response.json();
    if (!response.ok) throw new Error(body.detail || `HTTP ${response.status}`);
    error.hidden = true;
    error.textContent = "";
    showPayload(body.payload_kg);
  } catch (err) {
    error.hidden = false;
    error.textContent = `payload refused: ${err.message}`;
  }
}

document.querySelectorAll("#payload-buttons button").forEach((button) => {
  button.addEventListener("click", () => setPayload(Number(button.dataset.lb)));
});

function showEstop(estop) {
  const panel = $("estop-panel");
  panel.className = estop.engaged ? "estop-engaged" : "estop-released";
  $("estop-clear").disabled = !estop.engaged;
  $("estop-state").textContent = estop.engaged
    ? `EMERGENCY STOP ENGAGED since t = ${fmt(estop.since_t_s, 2)} s (${estop.reason || "operator"})`
    : "e-stop released";
}

async function postEstop(path, body) {
  const error = $("estop-error");
  try {
    const response = await fetch(path, {
      method: "POST",
      headers: { "content-type": "application/json" },
      body: body === undefined ? undefined : JSON.stringify(body),
    });
    const answer = await response.json();
    if (!response.ok) throw new Error(answer.detail || `HTTP ${response.status}`);
    error.hidden = true;
    error.textContent = "";
    showEstop(answer);
  } catch (err) {
    error.hidden = false;
    error.textContent = `e-stop request failed: ${err.message}`;
  }
}

$("estop").addEventListener("click", () => postEstop("/api/estop", { reason: "operator page" }));
$("estop-clear").addEventListener("click", () => postEstop("/api/estop/clear"));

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
    const [health, state, ctl, estop] = await Promise.all([
      getJson("/api/health"),
      getJson("/api/state"),
      getJson("/api/controller"),
      getJson("/api/estop"),
    ]);
    showEstop(estop);
    showViser(health.viser_url);
    await loadJointNames(state.plant);
    $("plant").textContent = health.plant;
    $("sim-time").textContent = fmt(state.t_s, 2);
    $("loop-rate").textContent = fmt(health.loop_rate_hz, 0);
    $("rtf").textContent = fmt(health.real_time_factor, 2);
    $("payload").textContent = fmt(state.payload_kg, 2);
    $("faults").textContent = state.faults.length ? state.faults.join(", ") : "none";
    showJoints(state.q_rad, state.q_goal_rad, state.q_ref_rad);
    showAdaptation(state);
    showPayload(state.payload_kg);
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
