// Beamtune control room: plain JS against /api/v1. The key is asked once and kept in sessionStorage
// (this browser tab's session only). A run's live view follows server-sent events read with fetch
// (EventSource cannot send the X-API-Key header).
"use strict";
const API = "/api/v1";
const KEY = "beamtune-key";
const FINISHED = ["succeeded", "not_reached", "failed", "cancelled"];
const $ = (sel) => document.querySelector(sel);
let chart = null, stream = null, currentRun = null;

function key() { return sessionStorage.getItem(KEY) || ""; }
function say(text) { $("#message").textContent = text || ""; }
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
    const why = r.status === 401 ? "key refused" : r.status === 403 ? "not allowed for this key" : `error ${r.status}`;
    throw new Error(`${why}: ${detail || r.statusText}`);
  }
  return data;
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
      el("td", m.active_policy ?? "none"), el("td", m.busy ? `busy (run ${m.running_run})` : "idle"));
    const td = el("td");
    const correct = el("button", "Correct now", "primary"); correct.dataset.action = "correct";
    correct.onclick = () => correctNow(m.name).catch((e) => say(e.message));
    const adv = el("button", "What would the agent do?"); adv.dataset.action = "advice";
    adv.onclick = () => showAdvice(m.name).catch((e) => say(e.message));
    td.append(correct, " ", adv); tr.append(td); body.append(tr);
    api("GET", `/machines/${encodeURIComponent(m.name)}/state`).then((s) => {
      tr.querySelector(".intensity").textContent = fmt(s.intensity) + (s.beam_available ? "" : " (no beam)");
      tr.querySelector(".setting").textContent = s.raw_actuators.map((v) => v.toFixed(0)).join(", ");
    }).catch((e) => { tr.querySelector(".intensity").textContent = "unreadable"; say(e.message); });
  }
}

async function correctNow(machine) {
  say("");
  const answer = await api("POST", `/machines/${encodeURIComponent(machine)}/correct`, { max_steps: 60 });
  await loadRuns();
  openRun(answer.run.id);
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
    if (!FINISHED.includes(r.status)) { const c = el("button", "cancel", "danger"); c.onclick = () => cancel(r.id); td.append(" ", c); }
    tr.append(td); body.append(tr);
  }
}

async function cancel(id) {
  try { await api("POST", `/runs/${id}/cancel`); say(`run ${id}: cancel requested`); } catch (e) { say(e.message); }
  loadRuns().catch(() => {});
}

function makeChart(kind) {
  if (chart) chart.destroy();
  const ctx = $("#chart");
  const scales = { x: { type: "linear", title: { display: true, text: "real machine steps" } } };
  let datasets;
  if (kind === "train") {
    datasets = [
      { label: "success rate (last 10 episodes)", data: [], borderColor: "#157f3b", yAxisID: "y" },
      { label: "episode length", data: [], borderColor: "#2764d8", yAxisID: "y1" },
    ];
    scales.y = { min: 0, max: 1, title: { display: true, text: "success rate" } };
    scales.y1 = { position: "right", min: 0, title: { display: true, text: "episode length" }, grid: { drawOnChartArea: false } };
  } else {
    datasets = [
      { label: "intensity / reference", data: [], borderColor: "#d8622a", pointRadius: 2 },
      { label: "threshold 0.95", data: [], borderColor: "#999", borderDash: [5, 4], pointRadius: 0 },
    ];
    scales.y = { suggestedMin: 0, suggestedMax: 1.05, title: { display: true, text: "intensity / reference" } };
  }
  chart = new Chart(ctx, { type: "line", data: { datasets }, options: { animation: false, responsive: true, maintainAspectRatio: false, scales, parsing: false } });
}

function onPoints(points) {
  if (!chart || currentRun.kind === "train") return;
  const data = chart.data.datasets[0].data;
  for (const p of points) if (p.intensity !== null) data.push({ x: p.step, y: p.intensity });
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
  if (chart && currentRun.kind === "train") {
    const done = episodes.filter((e) => e.length > 0);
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
  onRun(run); makeChart(run.kind); $("#episodes tbody").replaceChildren();
  $("#run-plot").onclick = (ev) => { ev.preventDefault(); openPlot(id); };
  $("#run-cancel").onclick = () => cancel(id);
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
async function loadPolicies() {
  const page = await api("GET", "/policies?limit=50");
  const body = $("#policies tbody"); body.replaceChildren();
  for (const p of page.items) {
    const v = (p.metrics || {}).verification || {};
    const tr = el("tr"); tr.dataset.policy = p.id;
    tr.append(el("td", p.id), el("td", p.machine), el("td", p.algorithm), el("td", p.kind), el("td", p.steps),
      el("td", fmt(v.success_rate, 2), "num"), el("td", fmt(v.mean_episode_length, 1), "num"), el("td", p.active ? "active" : ""));
    const td = el("td");
    if (!p.active) {
      const b = el("button", "promote (admin)");
      b.onclick = async () => {
        try { await api("POST", `/machines/${encodeURIComponent(p.machine)}/active-policy`, { policy: p.id }); say(`policy ${p.id} is active on ${p.machine}`); }
        catch (e) { say(e.message); }
        loadPolicies().catch(() => {}); loadMachines().catch(() => {});
      };
      td.append(b);
    }
    tr.append(td); body.append(tr);
  }
}

async function refresh() {
  if (!key()) { askKey(); return; }
  try { await Promise.all([loadMachines(), loadRuns(), loadPolicies()]); say(""); } catch (e) { say(e.message); }
}

$("#key-form").onsubmit = (ev) => {
  ev.preventDefault();
  const value = $("#key").value.trim();
  if (value) sessionStorage.setItem(KEY, value);
  showKeyState(); refresh();
};
$("#key-forget").onclick = () => { sessionStorage.removeItem(KEY); showKeyState(); askKey(); };
showKeyState();
refresh();
setInterval(() => { if (key()) loadRuns().catch(() => {}); }, 5000);  // the list; a run's view is live (SSE)
