// Run dashboard: start/stop runs, live status over /ws, camera frames over /ws/cameras, take over and drive by keys.
// A tab takes over with a lease and renews it every HEARTBEAT_MS, and hands back when it is closed, so a
// closed or crashed tab (or a lost network) returns the robot to the policy within LEASE_S.
"use strict";
const $ = (id) => document.getElementById(id);
const runMsg = $("run-msg"), driveMsg = $("drive-msg");
const KEYS = {w: [1, 0, 0], s: [-1, 0, 0], a: [0, 1, 0], d: [0, -1, 0], r: [0, 0, 1], f: [0, 0, -1]};
const STEP = 0.6;  // normalised action per key press: 6 mm at the sim's 10 mm per step
const LEASE_S = 10, HEARTBEAT_MS = 3000;
// The gripper command the key presses send: the robot's current one (status feed) until this tab drives,
// so taking over holds a grip the policy closed instead of opening it.
let gripper = 1.0, status = {};
// A Ray run's workers: the one this tab watches (its camera below), and the remote one it drives, if any.
let watched = null, drivenWorker = null;

async function call(path, body, msgEl) {
  try {
    const out = await GRAFT.api(path, {method: "POST", body: body});
    GRAFT.show(msgEl, "ok");
    return out;
  } catch (err) {
    GRAFT.show(msgEl, err.message, true);
    return null;
  }
}

async function init() {
  const options = await GRAFT.api("/api/options");
  for (const t of options.tasks) $("task").add(new Option(t, t, t === options.defaults.task, t === options.defaults.task));
  for (const m of options.methods) $("method").add(new Option(m, m, m === options.defaults.method, m === options.defaults.method));
  $("viser-link").href = options.viser_url;
  refreshRuns();
  setInterval(refreshRuns, 5000);
  statusSocket();
  cameraSocket();
}

async function refreshRuns() {
  const runs = await GRAFT.api("/api/runs");
  $("runs").replaceChildren();
  for (const r of runs) {
    // Text nodes only: run names come from folder names and specs from files, neither is markup.
    const tr = document.createElement("tr");
    for (const value of [r.name, r.task, r.method, r.episodes, r.state]) {
      tr.appendChild(document.createElement("td")).textContent = String(value);
    }
    const links = tr.appendChild(document.createElement("td"));
    links.append(link("episodes", "episodes.html", r.name), " · ", link("masks", "annotate.html", r.name));
    $("runs").appendChild(tr);
  }
}

function link(text, page, run) {
  const a = document.createElement("a");
  a.href = `${page}?run=${encodeURIComponent(run)}`;
  a.textContent = text;
  return a;
}

function statusSocket() {
  const ws = GRAFT.socket("/ws");
  ws.onmessage = (ev) => { const m = JSON.parse(ev.data); if (m.type === "status") renderStatus(m.status); };
  ws.onclose = () => setTimeout(statusSocket, 1000);
}

function fmt(x, d) { return typeof x === "number" ? x.toFixed(d === undefined ? 2 : d) : (x === null || x === undefined ? "–" : String(x)); }

// Each view's share of the policy's attention inside the task's proposal regions over the last chunks,
// beside what attention spread evenly would give.
function groundingText(g) {
  const views = Object.entries(g || {}).filter(([, v]) => v && typeof v === "object");
  if (!views.length) return "–";
  return views.map(([view, v]) => view + " " + fmt(100 * v.share, 0) + " % (even " + fmt(100 * v.chance, 0) + " %)").join(" · ");
}

function pacingText(p) {
  if (p === undefined) return "–";
  if (p === null) return "free (the sim never waits for the learner)";
  return "at least " + fmt(p.updates_per_env_step, 2) + " · the sim waited for the learner " +
    fmt(100 * p.held_share, 0) + " % of the time";
}

function renderStatus(s) {
  status = s;
  const r = s.rolling || {}, l = s.learner || {}, c = s.control || {};
  const rows = [
    ["run", s.run], ["state", s.state + (s.error ? " (" + s.error + ")" : "")],
    ["driver", s.driver === null ? "policy" : (s.driver === GRAFT.owner ? "you" : s.driver)],
    ["episode · step", fmt(s.episode, 0) + " · " + fmt(s.episode_step, 0)], ["env steps", fmt(s.env_steps, 0)],
    ["rolling success", fmt(r.rolling_success) + " (prior, frozen: " + fmt(s.prior_success) + ")"],
    ["intervention rate", fmt(r.intervention_rate)],
    ["episode length", fmt(r.episode_length, 1)], ["policy version", fmt(s.policy_version, 0)],
    ["learning process", (l.state || "–") + (l.restarts ? " · restarted " + l.restarts + "x" : "")],
    ["learner steps/s", fmt(l.steps_per_s)], ["cache hit rate", fmt(l["cache/hit_rate"])],
    ["critics' ranking", "corr " + fmt(l["critic/rank_corr"]) + " · AUC " + fmt(l["critic/rank_auc"]) +
      (l["actor/q_gate_open"] === undefined ? "" : (l["actor/q_gate_open"] ? " · Q term on" : " · Q term held off"))],
    ["critics' value", "this chunk " + fmt(s.chunk_value) + (s.chunk_candidates > 1 ? " (their best of " + s.chunk_candidates + ")" : "") +
      " · replay " + fmt(l["critic/q_mean"])],
    ["attention on the task's objects", groundingText(s.grounding)],
    ["control rate (Hz)", fmt(c.rate_hz, 1) + " · p99 " + fmt(c.p99_ms, 0) + " ms"],
    ["updates per env step", pacingText(s.pacing)],
  ];
  $("status").replaceChildren(...rows.flatMap(([k, v]) => {
    const key = document.createElement("div"), value = document.createElement("div");
    key.textContent = k;
    value.id = `st-${k.split(" ")[0]}`;
    value.textContent = v;  // the state line may carry an error message: text, never markup
    return [key, value];
  }));
  const mine = s.driver === GRAFT.owner;
  if (!mine && typeof s.gripper === "number") gripper = s.gripper;
  $("take").disabled = s.driver !== null && s.driver !== undefined;
  $("back").disabled = $("open").disabled = $("close").disabled = !mine;
  renderWorkers(s.workers, s.views);
}

function button(text, onclick, disabled) {
  const b = document.createElement("button");
  b.textContent = text;
  b.disabled = disabled;
  b.onclick = onclick;
  return b;
}

function renderWorkers(workers, views) {
  $("workers-section").hidden = !workers;
  if (!workers) return;
  const remote = workers.filter((w) => w.worker > 0);
  if (drivenWorker !== null && !remote.some((w) => w.worker === drivenWorker && w.driver === GRAFT.owner)) drivenWorker = null;
  $("workers").replaceChildren(...workers.map((w) => {
    const tr = document.createElement("tr"), r = w.rolling || {};
    const driver = w.driver === null || w.driver === undefined ? "policy" : (w.driver === GRAFT.owner ? "you" : w.driver);
    for (const value of [w.worker, w.state + (w.error ? " (" + w.error + ")" : ""), fmt(w.episodes, 0),
      fmt(r.rolling_success), fmt(r.intervention_rate), fmt(w.policy_version, 0), driver]) {
      tr.appendChild(document.createElement("td")).textContent = String(value);
    }
    const cell = tr.appendChild(document.createElement("td"));
    if (w.worker === 0) { cell.textContent = "the controls above"; return tr; }
    cell.append(
      button("Watch", () => { watched = w.worker; }, watched === w.worker),
      button("Take over", () => takeWorker(w.worker), w.driver !== null && w.driver !== undefined),
      button("Hand back", () => call(`/api/workers/${w.worker}/hand-back`, undefined, $("worker-msg")), w.driver !== GRAFT.owner),
    );
    return tr;
  }));
  if (watched === null && remote.length) watched = remote[0].worker;
  if (watched !== null && views && views.length) {
    $("worker-cam").src = GRAFT.withToken(`/api/workers/${watched}/cameras/${views[0]}.png?t=${Date.now()}`);
  }
}

async function takeWorker(worker) {
  const out = await call(`/api/workers/${worker}/take-over`, {lease_s: LEASE_S}, $("worker-msg"));
  if (out) {
    drivenWorker = watched = worker;
    if (typeof out.gripper === "number") gripper = out.gripper;
  }
}

function cameraSocket() {
  const ws = GRAFT.socket("/ws/cameras");
  ws.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    if (m.type !== "frame") return;
    for (const [view, b64] of Object.entries(m.views)) {
      const img = $("cam-" + view);
      if (img) img.src = "data:image/jpeg;base64," + b64;
    }
    $("cam-kind").textContent = m.attention_kind ? "attention: " + m.attention_kind : "no chunk yet";
  };
  ws.onclose = () => setTimeout(cameraSocket, 1000);
}

$("start").onclick = () => call("/api/runs", {
  task: $("task").value, method: $("method").value, budget_minutes: parseFloat($("budget").value),
  simulated_human: $("simhuman").checked, name: $("name").value || null,
}, runMsg);
$("pause").onclick = () => call("/api/run/pause", undefined, runMsg);
$("resume").onclick = () => call("/api/run/resume", undefined, runMsg);
$("stop").onclick = () => call("/api/run/stop", undefined, runMsg);
$("take").onclick = async () => {
  const out = await call("/api/control/take-over", {lease_s: LEASE_S}, driveMsg);
  if (out) {
    status.driver = out.owner;
    if (typeof out.gripper === "number") gripper = out.gripper;
  }
};
setInterval(() => {
  if (status.driver === GRAFT.owner) GRAFT.api("/api/control/heartbeat", {method: "POST"}).catch(() => {});
  if (drivenWorker !== null) GRAFT.api(`/api/workers/${drivenWorker}/heartbeat`, {method: "POST"}).catch(() => {});
}, HEARTBEAT_MS);
// Closing or leaving the tab while driving hands back at once (keepalive outlives the page; a beacon
// cannot carry the owner and token headers). The lease covers the cases where this never runs.
window.addEventListener("pagehide", () => {
  if (drivenWorker !== null) {
    fetch(`/api/workers/${drivenWorker}/hand-back`, {method: "POST", headers: GRAFT.headers(), keepalive: true}).catch(() => {});
  }
  if (status.driver !== GRAFT.owner) return;
  fetch("/api/control/hand-back", {method: "POST", headers: GRAFT.headers(), keepalive: true}).catch(() => {});
});
$("back").onclick = () => call("/api/control/hand-back", undefined, driveMsg);
$("open").onclick = () => { gripper = 1.0; call("/api/control/gripper", {value: 1.0}, driveMsg); };
$("close").onclick = () => { gripper = -1.0; call("/api/control/gripper", {value: -1.0}, driveMsg); };
$("succ").onclick = () => call("/api/control/mark", {success: true}, driveMsg);
$("fail").onclick = () => call("/api/control/mark", {success: false}, driveMsg);
$("reset").onclick = () => call("/api/control/reset", undefined, driveMsg);

document.addEventListener("keydown", (ev) => {
  if (ev.target.tagName === "INPUT" || ev.target.tagName === "SELECT") return;
  const key = ev.key.toLowerCase();
  if (drivenWorker === null && key === "o") { $("open").click(); return; }
  if (drivenWorker === null && key === "c") { $("close").click(); return; }
  if (key === "o" || key === "c") {  // a remote worker: the gripper travels with each drive command
    gripper = key === "o" ? 1.0 : -1.0;
    call(`/api/workers/${drivenWorker}/action`, {action: [0, 0, 0, 0, 0, 0, gripper]}, driveMsg);
    return;
  }
  const dir = KEYS[key];
  if (!dir) return;
  const action = [dir[0] * STEP, dir[1] * STEP, dir[2] * STEP, 0, 0, 0, gripper];
  const path = drivenWorker === null ? "/api/control/action" : `/api/workers/${drivenWorker}/action`;
  call(path, {action: action}, driveMsg);
});

init().catch((err) => GRAFT.show(runMsg, err.message, true));
