// The live job dashboard: a snapshot from /v1/jobs/events, then one event per change.
// EventSource cannot send an Authorization header, so the stream is read with fetch().

const $ = (sel) => document.querySelector(sel);
const jobs = new Map();
let token = localStorage.getItem("matacq-token") || "";
let abort = null;
window.dashboard = { jobs, ready: false, events: 0 };

function api(path) {
  return fetch(path, { headers: { Authorization: `Bearer ${token}` } }).then((r) => {
    if (!r.ok) throw new Error(`${r.status} ${r.statusText} for ${path}`);
    return r.json();
  });
}

function setStatus(text, cls) {
  const el = $("#status");
  el.textContent = text;
  el.className = `status ${cls || ""}`;
}

function cell(text, cls) {
  const td = document.createElement("td");
  if (cls) td.className = cls;
  td.textContent = text ?? "";
  return td;
}

function renderJobs() {
  const rows = [...jobs.values()].sort((a, b) => b.created_at.localeCompare(a.created_at));
  const body = $("#jobs tbody");
  body.replaceChildren(...rows.map((j) => {
    const tr = document.createElement("tr");
    tr.dataset.id = j.id;
    tr.dataset.state = j.state;
    tr.append(cell(j.id.slice(0, 8)), cell(j.kind), cell((j.capture_id || "").slice(0, 8)),
      cell(j.state, `state state-${j.state}`));
    const bar = document.createElement("td");
    bar.innerHTML = `<div class="bar"><div style="width:${Math.round(100 * j.progress)}%"></div></div>`;
    tr.append(bar, cell(j.error ? j.error.split("\n")[0] : j.message, "message"),
      cell(new Date(j.updated_at).toLocaleTimeString()));
    tr.addEventListener("click", () => showJob(j.id));
    return tr;
  }));
  const counts = {};
  for (const j of rows) counts[j.state] = (counts[j.state] || 0) + 1;
  $("#job-count").textContent = Object.entries(counts).map(([s, n]) => `${n} ${s}`).join(" · ");
}

async function renderCaptures() {
  const page = await api("/v1/captures?limit=100");
  $("#captures tbody").replaceChildren(...page.items.map((c) => {
    const tr = document.createElement("tr");
    tr.append(cell(c.id.slice(0, 8)), cell(c.name), cell(c.rig_kind), cell(c.state),
      cell(`${c.files_complete}/${c.files_total}`), cell(`${(c.total_bytes / 2 ** 20).toFixed(1)} MiB`));
    return tr;
  }));
}

async function showJob(id) {
  const job = await api(`/v1/jobs/${id}`);
  $("#detail").hidden = false;
  $("#detail-id").textContent = id;
  $("#detail-body").textContent = JSON.stringify(job, null, 2);
}

async function stream() {
  abort?.abort();
  abort = new AbortController();
  const r = await fetch("/v1/jobs/events", {
    headers: { Authorization: `Bearer ${token}`, Accept: "text/event-stream" },
    signal: abort.signal,
  });
  if (!r.ok) throw new Error(`${r.status}: ${(await r.json()).detail}`);
  setStatus("live", "ok");
  const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
  let buf = "";
  for (;;) {
    const { value, done } = await reader.read();
    if (done) break;
    buf += value;
    let cut;
    while ((cut = buf.indexOf("\n\n")) >= 0 || (cut = buf.indexOf("\r\n\r\n")) >= 0) {
      const block = buf.slice(0, cut);
      buf = buf.slice(cut + (buf[cut] === "\r" ? 4 : 2));
      handle(block);
    }
  }
  setStatus("disconnected", "error");
}

function handle(block) {
  let event = "message";
  const data = [];
  for (const line of block.split(/\r?\n/)) {
    if (line.startsWith("event:")) event = line.slice(6).trim();
    else if (line.startsWith("data:")) data.push(line.slice(5).trimStart());
  }
  if (!data.length) return;
  const payload = JSON.parse(data.join("\n"));
  if (event === "snapshot") {
    for (const j of payload) jobs.set(j.id, j);
    window.dashboard.ready = true;
    renderCaptures().catch(() => {});
  } else if (event === "job") {
    const old = jobs.get(payload.id);
    if (!old || old.version < payload.version) jobs.set(payload.id, payload);
    if (!old) renderCaptures().catch(() => {});
  }
  window.dashboard.events += 1;
  renderJobs();
}

async function connect() {
  setStatus("connecting…");
  try {
    await stream();
  } catch (err) {
    if (err.name !== "AbortError") setStatus(String(err.message || err), "error");
  }
}

$("#login").addEventListener("submit", (ev) => {
  ev.preventDefault();
  token = $("#token").value.trim();
  localStorage.setItem("matacq-token", token);
  connect();
});

if (token) {
  $("#token").value = token;
  connect();
}
