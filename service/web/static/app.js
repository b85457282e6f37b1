// Beamtune control room: plain JS against /api/v1. The key is asked once and kept in sessionStorage
// (this browser tab's session only). A run's live view follows server-sent events read with fetch
// (EventSource cannot send the X-API-Key header).
"use strict";
const API = "/api/v1";
const KEY = "beamtune-key";
const FINISHED = ["succeeded", "not_reached", "not_verified", "failed", "cancelled"];
const $ = (sel) => document.querySelector(sel);
let chart = null, stream = null, currentRun = null;

function key() { return sessionStorage.getItem(KEY) || ""; }
function say(text, kind = "error") { $("#message").textContent = text || ""; $("#message").className = kind; }
function fmt(x, d = 3) { return x === null || x === undefined ? "–" : Number(x).toFixed(d); }
function el(tag, text, cls) { const e = document.createElement(tag); if (text !== undefined) e.textContent = text; if (cls) e.className = cls; return e; }

async function api(method, path, body) {
  if (!key()) { askKey(); throw new Error("an API key is needed"); }
  const init = { method, headers: { "X-API-Key": key() } };
  if (body !== undefined) { init.headers["Content-Type"] = "application/json"; init.body = JSON.stringify(body); }
  const r = await fetch(API + path, init);
  const data = r.headers.get("content-type")?.includes("json") ? await r.json() : null;
  if (!r.ok) {
    const detail = data && (typeof data.detail === "string" ? data.detail : JSON.stringify(data.detail));
    const why = r.status === 401 ? "key refused" : r.status === 403 ? "not allowed for this key" : r.status === 409 ? "refused" : `error ${r.status}`;
    throw Object.assign(new Error(`${why}: ${detail || r.statusText}`), { status: r.status });
  }
  return data;
}

// A message next to the control that caused it (not at the top of the page, scrolled out of view):
// kind "error" (red), "ok" (green) or "info"; replaces the control's previous note.
function note(control, text, kind = "error", extra) {
  const holder = control.closest("td, .actions, form, dialog") || control.parentElement;
  holder.querySelectorAll(":scope > .note").forEach((n) => n.remove());
  if (!text) return null;
  const n = el("div", text, `note ${kind}`); n.setAttribute("role", kind === "error" ? "alert" : "status");
  if (extra) n.append(" ", extra);
  holder.append(n);
  return n;
}

// A control that shows it is working (disabled, "busy" class) until the promise settles.
async function busy(control, promise) {
  control.disabled = true; control.classList.add("busy");
  try { return await promise; } finally { control.disabled = false; control.classList.remove("busy"); }
}

function askKey() { $("#key").focus(); $("#key-status").textContent = "enter a key (asked once per browser session)"; }
function showKeyState() { $("#key-status").textContent = key() ? "key kept for this browser session" : ""; $("#key").value = ""; $("#key").placeholder = key() ? "•••• (stored)" : "bt_..."; }

// ---- machines -------------------------------------------------------------------------------
async function loadMachines() {
  const machines = await api("GET", "/machines");
  const body = $("#machines tbody"); body.replaceChildren();
  for (const m of machines) {
    const tr = el("tr"); tr.dataset.machine = m.name;
    tr.append(el("td", m.name), el("td", m.backend), el("td", "…", "num intensity"), el("td", "…", "num setting"),
      el("td", m.active_policy ?? "none"), el("td", m.busy ? `busy: ${m.busy_with}` : "idle", "machine-state"));
    const td = el("td", undefined, "machine-actions");
    const correct = el("button", "Correct now", "primary"); correct.dataset.action = "correct";
    correct.onclick = () => correctNow(m.name, correct);
    const adv = el("button", "What would the agent do?"); adv.dataset.action = "advice";
    adv.onclick = () => busy(adv, showAdvice(m.name)).then(() => note(adv, "")).catch((e) => note(adv, e.message));
    td.append(correct, " ", adv); tr.append(td); body.append(tr);
    const chartRow = el("tr", undefined, "live-row"); chartRow.dataset.liveFor = m.name;
    const cell = el("td"); cell.colSpan = 7;
    const box = el("div", undefined, "strip-box"); const canvas = el("canvas"); box.append(canvas); cell.append(box);
    chartRow.append(cell); body.append(chartRow);
    if (live[m.name]) live[m.name].chart.destroy();  // the rows are rebuilt: a new canvas, the same samples
    live[m.name] = { chart: stripChart(canvas), samples: live[m.name]?.samples || [], view: live[m.name]?.view || null };
  }
  showLive();
}

// ---- live machines view ----------------------------------------------------------------------
// Every second the page asks GET /machines/live (the server's one sampler per machine: a run's own readings
// while it holds the machine, else a read of the idle machine). Each machine row shows the newest reading,
// who holds it and what it does, "stale" when no reading is fresh; its strip chart the last five minutes
// with the threshold and the success rule's confirmation bound.
const live = {};  // machine -> { chart, samples, view }
const LIVE_S = 300;

function stripChart(canvas) {
  return new Chart(canvas, { type: "line", data: { datasets: [
    { label: "intensity / reference", data: [], borderColor: "#d8622a", pointRadius: 1.5, borderWidth: 1.5 },
    { label: "confirmation bound", data: [], borderColor: "#2764d8", borderDash: [2, 3], pointRadius: 0, borderWidth: 1 },
    { label: "threshold", data: [], borderColor: "#999", borderDash: [5, 4], pointRadius: 0, borderWidth: 1 },
  ] }, options: { animation: false, responsive: true, maintainAspectRatio: false, parsing: false,
    plugins: { legend: { labels: { boxWidth: 12, font: { size: 10 } } } },
    scales: { x: { type: "linear", min: -LIVE_S, max: 0, title: { display: true, text: "seconds ago" } },
              y: { suggestedMin: 0, suggestedMax: 1.05 } } } });
}

async function pollLive() {
  const names = Object.keys(live);
  if (!key() || !names.length) return;
  // the oldest of the machines' newest readings: nothing is missed, a few repeats are dropped below
  const lasts = names.map((n) => live[n].samples.length ? live[n].samples.at(-1).time : null);
  const since = lasts.includes(null) ? null : Math.min(...lasts);
  const views = await api("GET", `/machines/live${since === null ? "" : `?since=${since}`}`);
  for (const v of views) {
    const m = live[v.name]; if (!m) continue;
    const last = m.samples.length ? m.samples.at(-1).time : -Infinity;
    m.samples.push(...v.samples.filter((x) => x.time > last));
    const cutoff = (v.sampled_at ?? Date.now() / 1000) - LIVE_S;  // the server's clock: the browser's may be off
    m.samples = m.samples.filter((x) => x.time >= cutoff);
    m.view = v;
  }
  showLive();
}

function showLive() {
  for (const [name, m] of Object.entries(live)) {
    const tr = document.querySelector(`#machines tr[data-machine='${name}']`);
    const v = m.view; if (!tr || !v) continue;
    const now = v.sampled_at ?? Date.now() / 1000;  // "seconds ago" on the server's clock
    const s = v.latest;
    tr.classList.toggle("stale", v.stale);
    tr.dataset.stale = v.stale ? "yes" : "no";
    const age = v.age_s === null ? "" : ` · ${v.age_s.toFixed(0)} s old`;
    tr.querySelector(".intensity").textContent = s ? (s.intensity === null ? "no beam" : fmt(s.intensity)) + (v.stale ? ` (stale${age})` : "") : v.error ? "unreadable" : "…";
    tr.querySelector(".setting").textContent = s ? s.raw.map((x) => x.toFixed(0)).join(", ") : "…";
    tr.querySelector(".machine-state").textContent = v.holder ? `busy: ${v.holder.text}` : (v.error ? `idle · ${v.error}` : "idle");
    const data = m.samples.filter((x) => x.intensity !== null).map((x) => ({ x: x.time - now, y: x.intensity }));
    m.chart.data.datasets[0].data = data;
    m.chart.data.datasets[1].data = m.samples.filter((x) => x.bound !== null).map((x) => ({ x: x.time - now, y: x.bound }));
    m.chart.data.datasets[2].data = [{ x: -LIVE_S, y: v.threshold }, { x: 0, y: v.threshold }];
    m.chart.update();
  }
}

// "Correct now": a busy machine answers 409 naming the run in the way; the note beside the button says so
// and offers to queue the correction behind it (queue=true) or, for a training, to pre-empt it (preempt=true).
async function correctNow(machine, button, how = "") {
  note(button, "");
  try {
    const path = `/machines/${encodeURIComponent(machine)}/correct${how ? `?${how}=true` : ""}`;
    const answer = await busy(button, api("POST", path, { max_steps: 60 }));
    const behind = answer.run.queued_behind;
    note(button, behind ? `run ${answer.run.id} ${behind.text}` : `run ${answer.run.id} started`, behind ? "info" : "ok");
    await loadRuns();
    openRun(answer.run.id);
  } catch (e) {
    const extra = el("span");
    if (e.status === 409 && e.message.includes("queue=true")) {
      const q = el("button", "Queue behind it"); q.dataset.action = "queue";
      q.onclick = () => correctNow(machine, button, "queue");
      extra.append(q);
    }
    if (e.status === 409 && e.message.includes("preempt=true")) {
      const p = el("button", "Pre-empt the training"); p.dataset.action = "preempt";
      p.onclick = () => correctNow(machine, button, "preempt");
      extra.append(" ", p);
    }
    note(button, e.message, "error", extra);
  }
}

async function showAdvice(machine) {
  const a = await api("POST", `/machines/${encodeURIComponent(machine)}/advise`);
  const box = $("#advice"); box.classList.remove("hidden");
  if (a.policy === null) { box.textContent = `${machine}: ${a.message}.`; return; }
  box.replaceChildren(el("b", `${machine}: policy ${a.policy} (${a.algorithm}) would move`), el("br"),
    el("span", `from [${a.current_raw.map((v) => v.toFixed(0)).join(", ")}] to [${a.proposed_raw.map((v) => v.toFixed(0)).join(", ")}]`),
    el("br"), el("span", `at intensity ${fmt(a.intensity)} — ${a.message}`, "muted"));
}

// ---- runs -----------------------------------------------------------------------------------
function progressText(r) {
  const p = r.progress || {};
  if (r.kind === "correct") return p.machine_steps !== undefined ? `${p.machine_steps} steps, I=${fmt(p.intensity)}` : "";
  if (r.kind === "train") return p.steps !== undefined ? `${p.steps}/${r.budget} steps` : "";
  return p.success_rate !== undefined ? `success ${fmt(p.success_rate, 2)}` : "";
}

// the outcome in words (API `outcome`), coloured by what it means (`outcome_tone`), not by the status alone;
// a waiting run says behind which run it waits
function outcomeText(r) { return r.outcome ?? (r.queued_behind ? r.queued_behind.text : ""); }
function statusClass(r) { return r.outcome_tone ? `status tone-${r.outcome_tone}` : `status ${r.status}`; }
function outcomeCell(r) { return el("td", outcomeText(r), `outcome tone-${r.outcome_tone ?? (r.queued_behind ? "waiting" : "none")}`); }

async function loadRuns() {
  const page = await api("GET", "/runs?limit=20");
  const body = $("#runs tbody"); body.replaceChildren();
  for (const r of page.items) {
    const tr = el("tr"); tr.dataset.run = r.id;
    tr.append(el("td", r.id), el("td", r.kind), el("td", r.algorithm), el("td", r.machine),
      el("td", r.status, statusClass(r)), el("td", progressText(r)), outcomeCell(r), el("td", r.created_by ?? ""),
      el("td", new Date(r.created_at).toLocaleTimeString()));
    const td = el("td"); const view = el("button", "view"); view.onclick = () => openRun(r.id); td.append(view);
    if (!FINISHED.includes(r.status)) { const c = el("button", "cancel", "danger"); c.onclick = () => cancel(r.id, c); td.append(" ", c); }
    tr.append(td); body.append(tr);
  }
}

async function cancel(id, button) {
  try {
    await (button ? busy(button, api("POST", `/runs/${id}/cancel`)) : api("POST", `/runs/${id}/cancel`));
    if (button) note(button, `run ${id}: cancel requested`, "ok"); else say(`run ${id}: cancel requested`, "ok");
  } catch (e) { if (button) note(button, e.message); else say(e.message); }
  loadRuns().catch(() => {});
}

function makeChart(kind) {
  if (chart) chart.destroy();
  const ctx = $("#chart");
  const scales = { x: { type: "linear", title: { display: true, text: "real machine steps" }, ticks: { precision: 0 } } };
  let datasets;
  if (kind === "train") {
    datasets = [
      { label: "success rate (last 10 episodes)", data: [], borderColor: "#157f3b", yAxisID: "y" },
      { label: "episode length", data: [], borderColor: "#2764d8", yAxisID: "y1" },
    ];
    scales.y = { min: 0, max: 1, title: { display: true, text: "success rate" } };
    scales.y1 = { position: "right", min: 0, title: { display: true, text: "episode length" }, grid: { drawOnChartArea: false }, ticks: { precision: 0 } };
  } else {
    // one line per episode, from its starting point (the intensity before its first step, a triangle)
    datasets = [
      { label: "intensity / reference", data: [], borderColor: "#d8622a",
        pointRadius: (c) => (c.raw?.start ? 5 : 2), pointStyle: (c) => (c.raw?.start ? "triangle" : "circle"),
        segment: { borderColor: (c) => (c.p0.raw.e !== c.p1.raw.e ? "transparent" : undefined) } },
      { label: "threshold 0.95", data: [], borderColor: "#999", borderDash: [5, 4], pointRadius: 0 },
    ];
    scales.y = { suggestedMin: 0, suggestedMax: 1.05, title: { display: true, text: "intensity / reference" } };
  }
  chart = new Chart(ctx, { type: "line", data: { datasets }, options: { animation: false, responsive: true, maintainAspectRatio: false, scales, parsing: false } });
}

let runPoints = [], runEpisodes = [];

function onPoints(points) { runPoints.push(...points); drawIntensity(); }

// The intensity chart of a correction or verification: each episode from its starting point on, its
// line not joined to the next episode's.
function drawIntensity() {
  if (!chart || !currentRun || currentRun.kind === "train") return;
  const byId = new Map(runEpisodes.map((e) => [e.id, e]));
  const data = [];
  let episode;
  for (const p of runPoints) {
    if (p.episode !== episode) {
      episode = p.episode;
      const e = byId.get(episode);
      if (e && e.initial_intensity !== null) data.push({ x: e.start_step, y: e.initial_intensity, e: episode, start: true });
    }
    if (p.intensity !== null) data.push({ x: p.step, y: p.intensity, e: p.episode });
  }
  chart.data.datasets[0].data = data;
  const last = data.length ? data[data.length - 1].x : 1;
  chart.data.datasets[1].data = [{ x: data.length ? data[0].x : 0, y: 0.95 }, { x: last, y: 0.95 }];
  chart.update();
}

function onEpisodes(episodes) {
  const body = $("#episodes tbody"); body.replaceChildren();
  for (const e of episodes.filter((x) => x.length > 0)) {  // a reset without steps is no episode to show
    body.append(Object.assign(el("tr"), {}));
    body.lastChild.append(el("td", e.index), el("td", e.length), el("td", e.success === null ? "–" : e.success ? "yes" : "no"),
      el("td", fmt(e.initial_intensity)), el("td", fmt(e.final_intensity)), el("td", e.real_steps));
  }
  runEpisodes = episodes; drawIntensity();
  if (chart && currentRun.kind === "train") {
    const done = episodes.filter((e) => e.length > 0 && e.ended);  // the episode still running is not plotted
    chart.data.datasets[0].data = done.map((e) => ({ x: e.real_steps, y: e.success_rate }));
    chart.data.datasets[1].data = done.map((e) => ({ x: e.real_steps, y: e.length }));
    chart.update();
  }
}

function onRun(r) {
  currentRun = r;
  $("#run-title").replaceChildren(el("span", `Run ${r.id}: ${r.kind} ${r.algorithm} on ${r.machine} — `), el("span", r.status, statusClass(r)));
  $("#run-title").dataset.status = r.status;
  const m = r.metrics || {};
  const cost = m.writes !== undefined ? ` (${m.writes} writes, ${m.readings} readings)` : "";
  const extra = r.kind === "correct" && m.final_intensity !== undefined ? ` · final intensity ${fmt(m.final_intensity)}${cost}` : "";
  const said = outcomeText(r);
  $("#run-outcome").textContent = said;
  $("#run-outcome").className = `outcome tone-${r.outcome_tone ?? (r.queued_behind ? "waiting" : "none")}`;
  $("#run-meta").textContent = `${progressText(r)}${extra}${r.error && !r.outcome ? " · error: " + r.error : ""}`;
  $("#run-cancel").disabled = FINISHED.includes(r.status);
}

async function openRun(id) {
  if (stream) stream.abort();
  stream = new AbortController();
  const signal = stream.signal;
  const run = await api("GET", `/runs/${id}`);
  $("#run-section").classList.remove("hidden");
  runPoints = []; runEpisodes = [];
  onRun(run); makeChart(run.kind); $("#episodes tbody").replaceChildren();
  $("#run-plot").onclick = (ev) => { ev.preventDefault(); openPlot(id); };
  $("#run-cancel").onclick = () => cancel(id, $("#run-cancel"));
  try {
    const r = await fetch(`${API}/runs/${id}/events`, { headers: { "X-API-Key": key() }, signal });
    if (!r.ok) throw new Error(`live view: error ${r.status}`);
    const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
    let buffer = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) break;
      buffer += value;
      let cut;
      while ((cut = buffer.indexOf("\n\n")) >= 0) {
        const block = buffer.slice(0, cut); buffer = buffer.slice(cut + 2);
        let event = "message", data = "";
        for (const line of block.split("\n")) {
          if (line.startsWith("event: ")) event = line.slice(7);
          else if (line.startsWith("data: ")) data += line.slice(6);
        }
        const payload = data ? JSON.parse(data) : null;
        if (event === "run") onRun(payload);
        else if (event === "points") onPoints(payload);
        else if (event === "episodes") onEpisodes(payload);
        else if (event === "end") { loadRuns().catch(() => {}); loadMachines().catch(() => {}); loadPolicies().catch(() => {}); }
      }
    }
  } catch (e) { if (e.name !== "AbortError") say(e.message); }
}

async function openPlot(id) {
  const r = await fetch(`${API}/runs/${id}/plot.png`, { headers: { "X-API-Key": key() } });
  if (!r.ok) { say(`figure: error ${r.status}`); return; }
  window.open(URL.createObjectURL(await r.blob()), "_blank");
}

// ---- policies -------------------------------------------------------------------------------
// Finals (and the active one) by default; a training's checkpoints are folded away behind a toggle.
let showCheckpoints = false, policies = [];

function verificationText(v) {
  if (!v) return "–";
  return v.verified ? `verified (${v.confirmed}/${v.episodes} confirmed in run ${v.run})` : `not verified (${v.confirmed}/${v.needed} confirmed in one run)`;
}

async function loadPolicies() {
  const page = await api("GET", "/policies?limit=100");
  policies = page.items;
  const body = $("#policies tbody"); body.replaceChildren();
  const folded = policies.filter((p) => p.kind === "checkpoint" && !p.active);
  const toggle = $("#checkpoints-toggle");
  toggle.textContent = showCheckpoints ? `hide checkpoints (${folded.length})` : `show checkpoints (${folded.length})`;
  toggle.classList.toggle("hidden", folded.length === 0);
  for (const p of policies) {
    if (p.kind === "checkpoint" && !p.active && !showCheckpoints) continue;
    const v = (p.metrics || {}).verification || {};
    const tr = el("tr"); tr.dataset.policy = p.id; tr.className = p.active ? "active-policy" : "";
    tr.append(el("td", p.id), el("td", p.machine), el("td", p.algorithm), el("td", p.kind), el("td", p.steps),
      el("td", fmt(v.success_rate, 2), "num"), el("td", fmt(v.mean_episode_length, 1), "num"),
      el("td", verificationText(p.verification), `verification ${p.verification?.verified ? "tone-good" : "tone-warn"}`),
      el("td", p.active ? "active" : ""));
    const td = el("td");
    if (!p.active) {
      const b = el("button", "promote (admin)"); b.dataset.action = "promote";
      b.onclick = () => askPromote(p, b);
      td.append(b);
    }
    tr.append(td); body.append(tr);
  }
}

// Promotion asks first (a modal dialog): the policy's verification beside the active one's; an unverified
// policy needs the admin's explicit force, and the server refuses it without (409, shown in the dialog).
function askPromote(p, button) {
  const dialog = $("#promote-dialog");
  const active = policies.find((q) => q.active && q.machine === p.machine);
  $("#promote-title").textContent = `Make policy ${p.id} (${p.algorithm}, ${p.kind}, ${p.steps} steps) the active policy of ${p.machine}?`;
  $("#promote-new").textContent = `policy ${p.id}: ${p.verification ? p.verification.text : "verification unknown"}`;
  $("#promote-new").className = p.verification?.verified ? "tone-good" : "tone-warn";
  $("#promote-old").textContent = active ? `active now, policy ${active.id}: ${active.verification ? active.verification.text : "verification unknown"}` : `${p.machine} has no active policy now`;
  $("#promote-force-row").classList.toggle("hidden", !!p.verification?.verified);
  $("#promote-force").checked = false;
  note($("#promote-confirm"), "");
  $("#promote-confirm").onclick = async (ev) => {
    ev.preventDefault();
    const confirm = $("#promote-confirm");
    const body = { policy: p.id };
    if ($("#promote-force").checked) body.force = true;
    try {
      await busy(confirm, api("POST", `/machines/${encodeURIComponent(p.machine)}/active-policy`, body));
      dialog.close();
      note(button, "");
      loadPolicies().then(() => {
        const cell = $(`#policies tr[data-policy='${p.id}'] td:last-child`);
        if (cell) note(cell, `policy ${p.id} is active on ${p.machine}`, "ok");
      }).catch(() => {});
      loadMachines().catch(() => {});
    } catch (e) { note(confirm, e.message); }
  };
  $("#promote-cancel").onclick = (ev) => { ev.preventDefault(); dialog.close(); };
  dialog.showModal();
}

async function refresh() {
  if (!key()) { askKey(); return; }
  try { await Promise.all([loadMachines(), loadRuns(), loadPolicies()]); say(""); await pollLive(); } catch (e) { say(e.message); }
}

$("#key-form").onsubmit = (ev) => {
  ev.preventDefault();
  const value = $("#key").value.trim();
  if (value) sessionStorage.setItem(KEY, value);
  showKeyState(); refresh();
};
$("#checkpoints-toggle").onclick = () => { showCheckpoints = !showCheckpoints; loadPolicies().catch((e) => say(e.message)); };
$("#key-forget").onclick = () => { sessionStorage.removeItem(KEY); showKeyState(); askKey(); };
showKeyState();
refresh();
setInterval(() => { if (key()) loadRuns().catch(() => {}); }, 5000);  // the list; a run's view is live (SSE)
setInterval(() => { pollLive().catch((e) => say(`live view: ${e.message}`)); }, 1000);  // the machines, live (memory reads)
