// softarm operator page: polls /api/health, /api/state and /api/controller, embeds the viser view,
// attaches payloads (PUT /api/payload), engages / clears the emergency stop (POST /api/estop[/clear]),
// pauses / runs / resets the simulation (/api/run), lists the recordings (/api/recordings), runs
// headless experiments (/api/experiments), gain-tuning studies (/api/tuning) and, on a real robot,
// shows its connection (/api/hardware).
"use strict";

const POLL_MS = 500;

const $ = (id) => document.getElementById(id);

// Operator token (softarm serve prints the page's URL with ?token=...): taken from the URL at load
// (and then removed from the address bar, so it is neither bookmarked nor shown), or typed into the
// header's field; kept in this tab's sessionStorage (gone when the tab closes), sent with every request
// as X-Softarm-Token and passed to the embedded 3D view. Without it the page shows everything on
// loopback; changes are answered 401 ("needs the operator token").
const TOKEN_KEY = "softarm-operator-token";
const pageParams = new URLSearchParams(window.location.search);
if (pageParams.has("token")) {
  const given = (pageParams.get("token") || "").trim();
  if (given) window.sessionStorage.setItem(TOKEN_KEY, given);
  pageParams.delete("token");
  const rest = pageParams.toString();
  window.history.replaceState(null, "", window.location.pathname + (rest ? `?${rest}` : "") + window.location.hash);
}
const plainFetch = window.fetch.bind(window);
window.fetch = (input, init = {}) => {
  const token = window.sessionStorage.getItem(TOKEN_KEY);
  if (!token) return plainFetch(input, init);
  const headers = new Headers(init.headers || {});
  headers.set("X-Softarm-Token", token);
  return plainFetch(input, { ...init, headers });
};
const tokenInput = $("operator-token");
if (tokenInput) {
  tokenInput.value = window.sessionStorage.getItem(TOKEN_KEY) || "";
  tokenInput.addEventListener("change", () => {
    const token = tokenInput.value.trim();
    if (token) window.sessionStorage.setItem(TOKEN_KEY, token);
    else window.sessionStorage.removeItem(TOKEN_KEY);
    viserSrc = null; // the 3D view reconnects with the new token at the next poll
  });
}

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
// name so the view works from another computer too, and only take viser's port. With a token,
// viser's client is told to open its WebSocket with it (?websocket=ws://.../?token=...): the
// console's guard then makes that tab an operator from its first message.
function viserUrlFor(reported) {
  const url = new URL(reported);
  url.hostname = window.location.hostname;
  const token = window.sessionStorage.getItem(TOKEN_KEY);
  if (!token) return url.toString();
  const socket = new URL(url.toString());
  socket.protocol = url.protocol === "https:" ? "wss:" : "ws:";
  socket.search = `?token=${encodeURIComponent(token)}`;
  url.search = `?websocket=${encodeURIComponent(socket.toString())}`;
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
    const body = await sendJson("PUT", "/api/payload", { lb });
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
    const answer = await sendJson("POST", path, body);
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

// The deadline accounting (GET /api/loop): the share of ticks whose command was written within one
// control period of its due time since the statistics were reset, the period jitter's p99 over the
// last 5 s and the worst latency kept.
function showLoop(loop) {
  $("deadlines-met").textContent =
    typeof loop.deadlines_met === "number" ? `${(100 * loop.deadlines_met).toFixed(2)} %` : "\u2013";
  $("jitter-p99").textContent = fmt(loop.jitter && loop.jitter.p99_us, 0);
  $("worst-latency").textContent = loop.worst && loop.worst.length ? fmt(loop.worst[0].latency_us, 0) : "\u2013";
}

async function poll() {
  try {
    const [health, state, ctl, estop, loop] = await Promise.all([
      getJson("/api/health"),
      getJson("/api/state"),
      getJson("/api/controller"),
      getJson("/api/estop"),
      getJson("/api/loop"),
    ]);
    showLoop(loop);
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

// -- Recordings (GET /api/recordings, /api/recordings/current): every run of the console is a rerun
// file; list them with size and length, download, delete (not the one being written), and open one in
// rerun's web viewer (POST /api/recordings/{name}/open starts it on 127.0.0.1 and answers its URL).
// Tick two to compare them: their metrics side by side (GET /api/recordings/compare), and both in
// rerun on a shared timeline (POST /api/recordings/compare/open).

const RECORDINGS_POLL_MS = 3000;

function fmtSize(bytes) {
  if (bytes < 1e6) return `${(bytes / 1e3).toFixed(0)} kB`;
  return `${(bytes / 1e6).toFixed(1)} MB`;
}

function fmtLength(seconds) {
  if (typeof seconds !== "number" || !Number.isFinite(seconds)) return "\u2013";
  if (seconds < 120) return `${seconds.toFixed(1)} s`;
  return `${Math.floor(seconds / 60)} min ${Math.round(seconds % 60)} s`;
}

function showRecordingsError(message) {
  const error = $("recordings-error");
  error.hidden = !message;
  error.textContent = message || "";
}

// A JSON request (body undefined: none); its answer, or an Error with the server's detail.
async function sendJson(method, url, body) {
  return answerOf(await fetch(url, {
    method,
    headers: { "content-type": "application/json" },
    body: body === undefined ? undefined : JSON.stringify(body),
  }));
}

async function answerOf(response) {
  let body = {};
  try {
    body = await response.json();
  } catch (err) {
    body = {};
  }
  if (!response.ok) throw new Error(body.detail || `HTTP ${response.status}`);
  return body;
}

// While a viewer starts, every "rerun" button stays disabled, those of the rows the list rebuilds
// every 3 s too: another click would make the console stop the starting viewer and start again.
let viewerStarting = false;

function setOpenButtonsDisabled(disabled) {
  for (const b of document.querySelectorAll("button.open-rerun")) b.disabled = disabled;
}

// Start a rerun web viewer (``request`` answers {name, url}) and open it in a new tab.
async function startViewer(button, request) {
  if (viewerStarting) return;
  viewerStarting = true;
  setOpenButtonsDisabled(true);
  button.disabled = true;
  const previous = button.textContent;
  button.textContent = "starting\u2026";
  try {
    const answer = await request();
    const link = $("rerun-link");
    link.href = answer.url;
    link.textContent = `${answer.name} in rerun`;
    $("rerun-open").hidden = false;
    showRecordingsError(null);
    window.open(answer.url, "_blank", "noopener");
  } catch (err) {
    showRecordingsError(`open in rerun failed: ${err.message}`);
  } finally {
    viewerStarting = false;
    setOpenButtonsDisabled(false);
    button.disabled = false;
    button.textContent = previous;
  }
}

function openInRerun(name, button) {
  return startViewer(button, async () => answerOf(
    await fetch(`/api/recordings/${encodeURIComponent(name)}/open`, { method: "POST" }),
  ));
}

// The recordings ticked for comparing, oldest tick first (at most two: a third replaces the first).
const comparePicks = [];
let compared = null; // the pair the table shows

function pickForCompare(name, ticked) {
  const at = comparePicks.indexOf(name);
  if (ticked && at < 0) {
    comparePicks.push(name);
    if (comparePicks.length > 2) comparePicks.shift();
  } else if (!ticked && at >= 0) {
    comparePicks.splice(at, 1);
  }
  showComparePicks();
}

function showComparePicks() {
  for (const box of document.querySelectorAll("#recordings input.compare-pick")) {
    box.checked = comparePicks.includes(box.closest("tr").dataset.name);
  }
  $("compare-button").disabled = comparePicks.length !== 2;
  $("compare-picked").textContent = comparePicks.length === 2
    ? `A: ${comparePicks[0]} \u00b7 B: ${comparePicks[1]}`
    : "tick two recordings to compare them";
}

function compareCell(value) {
  if (value === null || value === undefined) return "\u2013";
  if (typeof value === "number") return Number.isInteger(value) ? String(value) : fmt(value, 3);
  return String(value);
}

async function compareRecordings() {
  if (comparePicks.length !== 2) return;
  const [a, b] = comparePicks;
  try {
    const answer = await answerOf(await fetch(
      `/api/recordings/compare?a=${encodeURIComponent(a)}&b=${encodeURIComponent(b)}`, { cache: "no-store" },
    ));
    compared = [answer.a, answer.b];
    $("compare-a").textContent = `A: ${answer.a}`;
    $("compare-b").textContent = `B: ${answer.b}`;
    $("compare-rows").replaceChildren(...answer.rows.map((row) => {
      const tr = document.createElement("tr");
      for (const value of [row.metric, compareCell(row.a), compareCell(row.b)]) tr.insertCell().textContent = value;
      return tr;
    }));
    const dialog = $("compare-dialog");
    if (!dialog.open) dialog.show(); // non-modal: the e-stop and the rest of the page stay usable
    showRecordingsError(null);
  } catch (err) {
    showRecordingsError(`compare failed: ${err.message}`);
  }
}

$("compare-button").addEventListener("click", compareRecordings);
$("compare-close").addEventListener("click", () => $("compare-dialog").close());
$("compare-open").addEventListener("click", () => {
  if (!compared) return;
  const [a, b] = compared;
  startViewer($("compare-open"), () => sendJson("POST", "/api/recordings/compare/open", { a, b }));
});

async function deleteRecording(name) {
  if (!window.confirm(`Delete the recording ${name}? This cannot be undone.`)) return;
  try {
    await answerOf(await fetch(`/api/recordings/${encodeURIComponent(name)}`, { method: "DELETE" }));
    showRecordingsError(null);
  } catch (err) {
    showRecordingsError(`delete refused: ${err.message}`);
  }
  refreshRecordings();
}

function recordingRow(rec) {
  const row = document.createElement("tr");
  row.dataset.name = rec.name;
  if (rec.current) row.classList.add("current");
  const run = row.insertCell();
  run.className = "recording-run";
  run.title = rec.error ? `${rec.name}: ${rec.error}` : rec.name;
  const what = document.createElement("div");
  what.className = "recording-what";
  const label = [rec.plant, rec.controller].filter(Boolean).join(" / ") || rec.name;
  what.textContent = rec.current ? `${label} (recording)` : label;
  const facts = document.createElement("div");
  facts.className = "recording-facts";
  const started = rec.name.match(/^\d{8}-(\d{2})(\d{2})(\d{2})/);
  facts.textContent = [
    started ? `${started[1]}:${started[2]}:${started[3]}` : null,
    fmtSize(rec.size_bytes),
    rec.error ? "unreadable" : fmtLength(rec.duration_s),
  ].filter(Boolean).join(" \u00b7 ");
  run.append(what, facts);
  const actions = row.insertCell();
  actions.className = "recording-actions";
  const pick = document.createElement("input");
  pick.type = "checkbox";
  pick.className = "compare-pick";
  pick.title = `compare ${rec.name} with another`;
  pick.checked = comparePicks.includes(rec.name);
  pick.addEventListener("change", () => pickForCompare(rec.name, pick.checked));
  const download = document.createElement("a");
  download.href = `/api/recordings/${encodeURIComponent(rec.name)}/download`;
  download.textContent = "\u2913";
  download.title = `download ${rec.name}`;
  download.className = "download";
  download.setAttribute("download", rec.name);
  const open = document.createElement("button");
  open.type = "button";
  open.className = "open-rerun";
  open.textContent = "rerun";
  open.title = "open in rerun's web viewer";
  open.disabled = viewerStarting;
  open.addEventListener("click", () => openInRerun(rec.name, open));
  const remove = document.createElement("button");
  remove.type = "button";
  remove.className = "delete";
  remove.textContent = "\u2715";
  remove.title = rec.current ? "being written: cannot be deleted" : `delete ${rec.name}`;
  remove.disabled = rec.current;
  remove.addEventListener("click", () => deleteRecording(rec.name));
  actions.append(pick, download, open, remove);
  return row;
}

let recordingsTimer = null;

async function refreshRecordings() {
  window.clearTimeout(recordingsTimer);
  try {
    const [list, current] = await Promise.all([
      getJson("/api/recordings"),
      getJson("/api/recordings/current"),
    ]);
    const state = $("recording-state");
    if (!current.recording) {
      state.textContent = current.last_error ? `not recording: ${current.last_error}` : "not recording";
      state.classList.toggle("fault", Boolean(current.last_error));
    } else {
      const live = current.metrics;
      const rms = live && Object.values(live.joints).filter((v) => typeof v === "number");
      const worst = rms && rms.length ? ` \u00b7 RMS err up to ${fmt(Math.max(...rms), 2)} deg` : "";
      const rate = current.record_rate === "physics" ? " \u00b7 every physics step" : "";
      const keeps = current.retention
        ? ` \u00b7 keeps ${current.retention}${current.removed_files ? ` (removed ${current.removed_files})` : ""}`
        : "";
      state.textContent = current.name
        ? `recording ${current.name}${live ? ` \u00b7 ${fmtLength(live.duration_s)}` : ""}${worst}${rate}${keeps}`
        : "recording (waiting for the first rows)";
      state.classList.remove("fault");
    }
    $("recordings").replaceChildren(...list.recordings.map(recordingRow));
    $("recordings-empty").hidden = list.recordings.length > 0;
    const present = new Set(list.recordings.map((rec) => rec.name));
    for (let i = comparePicks.length - 1; i >= 0; i -= 1) {
      if (!present.has(comparePicks[i])) comparePicks.splice(i, 1); // deleted meanwhile
    }
    showComparePicks();
  } catch (err) {
    showRecordingsError(`recordings: ${err.message}`);
  } finally {
    recordingsTimer = window.setTimeout(refreshRecordings, RECORDINGS_POLL_MS);
  }
}

refreshRecordings();

// -- Run control (POST /api/run/pause, /api/run/start, /api/reset): the simulation freezes in sim
// time while paused; the e-stop (above) works either way and resumes a paused run.

function showError(id, message) {
  const error = $(id);
  error.hidden = !message;
  error.textContent = message || "";
}

function showRun(run) {
  $("run-pause").hidden = run.paused;
  $("run-start").hidden = !run.paused;
  const event = run.last_goal_event;
  $("run-state").textContent = (run.paused ? "paused" : "running")
    + (event ? ` \u00b7 last ${event.kind} at t = ${fmt(event.t_s, 1)} s` : "");
}

async function runControl(path) {
  try {
    const answer = await answerOf(await fetch(path, { method: "POST" }));
    showError("run-error", null);
    if ("paused" in answer) showRun(answer);
  } catch (err) {
    showError("run-error", `${path}: ${err.message}`);
  }
}

$("run-pause").addEventListener("click", () => runControl("/api/run/pause"));
$("run-start").addEventListener("click", () => runControl("/api/run/start"));
$("run-reset").addEventListener("click", () => runControl("/api/reset"));

async function pollRun() {
  try {
    showRun(await getJson("/api/run"));
  } catch (err) {
    // the main poll reports a lost connection
  } finally {
    window.setTimeout(pollRun, POLL_MS);
  }
}

pollRun();

// -- Experiments (GET /api/experiments, POST /api/experiments/{name}, GET /api/experiments/jobs):
// a shipped headless experiment runs in its own low-priority process; its table (ours beside the
// thesis's) shows here when it is done.

const EXPERIMENTS_POLL_MS = 1000;
let experimentJob = null;

async function loadExperiments() {
  try {
    const names = await getJson("/api/experiments");
    $("experiment-name").replaceChildren(...names.map((name) => {
      const option = document.createElement("option");
      option.value = name;
      option.textContent = name;
      return option;
    }));
    const jobs = await getJson("/api/experiments/jobs");
    if (jobs.length) showJob(jobs[jobs.length - 1]);
  } catch (err) {
    showError("experiment-error", `experiments: ${err.message}`);
  }
}

function showJob(job) {
  experimentJob = job;
  const running = job.state === "running";
  $("experiment-run").disabled = running;
  $("experiment-cancel").hidden = !running;
  const progress = running ? ` \u00b7 ${job.progress_label || "starting"} ${job.progress_percent}%` : "";
  $("experiment-state").textContent =
    `${job.name} (job ${job.id}): ${job.state}${progress} \u00b7 ${fmt(job.elapsed_s, 0)} s`;
  const table = $("experiment-table");
  table.hidden = !job.table;
  table.textContent = job.table || "";
  showError("experiment-error", job.state === "failed" ? `${job.name} failed: ${job.error}` : null);
}

async function followJob() {
  if (!experimentJob || experimentJob.state !== "running") return;
  try {
    showJob(await getJson(`/api/experiments/jobs/${experimentJob.id}`));
  } catch (err) {
    showError("experiment-error", `experiment: ${err.message}`);
  } finally {
    if (experimentJob && experimentJob.state === "running") window.setTimeout(followJob, EXPERIMENTS_POLL_MS);
  }
}

$("experiment-run").addEventListener("click", async () => {
  const name = $("experiment-name").value;
  const overrides = $("experiment-set").value.split(/[\s;]+/).filter(Boolean);
  try {
    const job = await sendJson("POST", `/api/experiments/${encodeURIComponent(name)}`, { set: overrides });
    showJob(job);
    followJob();
  } catch (err) {
    showError("experiment-error", `not started: ${err.message}`);
  }
});

$("experiment-cancel").addEventListener("click", async () => {
  if (!experimentJob) return;
  try {
    showJob(await answerOf(await fetch(`/api/experiments/jobs/${experimentJob.id}`, { method: "DELETE" })));
  } catch (err) {
    showError("experiment-error", `cancel failed: ${err.message}`);
  }
});

loadExperiments();

// -- Tuning (GET /api/tuning/spaces, POST /api/tuning, GET /api/tuning/{id}, POST .../stop and
// .../load-best): a `softarm tune` study of a shipped space runs in its own low-priority process;
// its best gains so far show against the defaults, and when it is done they load as a preset.

const TUNING_POLL_MS = 1000;
let tuningStudy = null;

const tuningActive = (study) => study.state === "running" || study.state === "reporting";
// three significant digits: the metrics span 1e-3 (overshoot %) to 1e2 (RMS error, deg)
const sig = (value) =>
  (typeof value === "number" && Number.isFinite(value) ? String(Number(value.toPrecision(3))) : "\u2013");

async function loadTuning() {
  try {
    const spaces = await getJson("/api/tuning/spaces");
    $("tuning-space").replaceChildren(...spaces.map((space) => {
      const option = document.createElement("option");
      option.value = space.name;
      option.textContent = space.name;
      return option;
    }));
    const studies = await getJson("/api/tuning");
    if (studies.length) {
      showStudy(studies[studies.length - 1]);
      followStudy();
    }
  } catch (err) {
    showError("tuning-error", `tuning: ${err.message}`);
  }
}

function comparisonText(comparison) {
  const lines = ["link  metric         defaults -> tuned"];
  for (const [link, metrics] of Object.entries(comparison)) {
    for (const [metric, pair] of Object.entries(metrics)) {
      lines.push(`${link.padEnd(6)}${metric.padEnd(15)}${sig(pair.defaults)} -> ${sig(pair.best)}`);
    }
  }
  return lines.join("\n");
}

function showStudy(study) {
  tuningStudy = study;
  const active = tuningActive(study);
  $("tuning-start").disabled = active;
  $("tuning-stop").hidden = !active;
  $("tuning-stop").disabled = study.stop_requested;
  const stopping = active && study.stop_requested ? " (stopping)" : "";
  $("tuning-state").textContent = `${study.space} (study ${study.id}): ${study.state}${stopping}`
    + ` \u00b7 ${fmt(study.elapsed_s, 0)} s`;
  const best = study.best
    ? `best ${sig(study.best.value)} (trial ${study.best.trial})${study.best.feasible === false ? ", infeasible" : ""}`
    : "best \u2013";
  const defaults = study.defaults ? ` vs defaults ${sig(study.defaults.value)}` : "";
  const progress = $("tuning-progress");
  progress.hidden = false;
  progress.textContent = `${study.trials_done} / ${study.trials_total} trials`
    + (study.trials_failed ? ` (${study.trials_failed} failed)` : "")
    + ` \u00b7 ${best}${defaults}` + (study.objective ? ` \u00b7 ${study.objective}` : "");
  const comparison = $("tuning-comparison");
  comparison.hidden = !study.comparison;
  comparison.textContent = study.comparison ? comparisonText(study.comparison) : "";
  $("tuning-load").hidden = !study.best_preset;
  showError("tuning-error", study.state === "failed" ? `${study.space} failed: ${study.error}` : null);
}

async function followStudy() {
  if (!tuningStudy || !tuningActive(tuningStudy)) return;
  try {
    showStudy(await getJson(`/api/tuning/${tuningStudy.id}`));
  } catch (err) {
    showError("tuning-error", `tuning: ${err.message}`);
  } finally {
    if (tuningStudy && tuningActive(tuningStudy)) window.setTimeout(followStudy, TUNING_POLL_MS);
  }
}

$("tuning-start").addEventListener("click", async () => {
  const body = {
    space: $("tuning-space").value,
    trials: Number($("tuning-trials").value),
    workers: Number($("tuning-workers").value),
  };
  $("tuning-loaded").hidden = true;
  try {
    const study = await sendJson("POST", "/api/tuning", body);
    showStudy(study);
    followStudy();
  } catch (err) {
    showError("tuning-error", `not started: ${err.message}`);
  }
});

$("tuning-stop").addEventListener("click", async () => {
  if (!tuningStudy) return;
  try {
    showStudy(await answerOf(await fetch(`/api/tuning/${tuningStudy.id}/stop`, { method: "POST" })));
  } catch (err) {
    showError("tuning-error", `stop failed: ${err.message}`);
  }
});

$("tuning-load").addEventListener("click", async () => {
  if (!tuningStudy) return;
  const loaded = $("tuning-loaded");
  loaded.hidden = true;
  try {
    const answer = await answerOf(await fetch(`/api/tuning/${tuningStudy.id}/load-best`, { method: "POST" }));
    showError("tuning-error", null);
    loaded.textContent = `loaded preset ${answer.preset} (${answer.controller} on ${answer.plant})`;
    loaded.hidden = false;
  } catch (err) {
    showError("tuning-error", `not loaded: ${err.message}`);
  }
});

loadTuning();

// -- The real robot (GET /api/hardware, 404 on a simulated plant; POST /api/hardware/clear): the
// connection, the watchdog's state and reason, and each topic's rate, age and latency.

const HARDWARE_POLL_MS = 1000;

function topicRow(name, topic) {
  const row = document.createElement("tr");
  const latency = topic.latency_ms ? `${fmt(topic.latency_ms.p50, 1)} / ${fmt(topic.latency_ms.max, 1)}` : "\u2013";
  for (const text of [name, fmt(topic.rate_hz, 0), fmt(topic.age_ms, 0), latency]) {
    row.insertCell().textContent = text;
  }
  return row;
}

async function pollHardware() {
  let again = true;
  try {
    const response = await fetch("/api/hardware", { cache: "no-store" });
    if (response.status === 404) {
      again = false; // simulated: nothing to show, ever (a plant switch cannot make it hardware)
      return;
    }
    const hw = await answerOf(response);
    $("hardware-panel").hidden = false;
    const state = hw.connected ? "connected" : "NOT CONNECTED";
    $("hardware-state").textContent = `${hw.plant} at ${hw.url}: ${state}`
      + (hw.fault ? ` \u00b7 FAULT, ${hw.safe_state}: ${hw.reason}` : " \u00b7 watchdog ok");
    $("hardware-state").classList.toggle("fault", Boolean(hw.fault) || !hw.connected);
    $("hardware-topics").replaceChildren(...Object.entries(hw.topics).map(([name, t]) => topicRow(name, t)));
    $("hardware-clear").hidden = !hw.fault;
  } catch (err) {
    showError("hardware-error", `hardware: ${err.message}`);
  } finally {
    if (again) window.setTimeout(pollHardware, HARDWARE_POLL_MS);
  }
}

$("hardware-clear").addEventListener("click", async () => {
  try {
    await answerOf(await fetch("/api/hardware/clear", { method: "POST" }));
    showError("hardware-error", null);
  } catch (err) {
    showError("hardware-error", `not cleared: ${err.message}`);
  }
});

pollHardware();
