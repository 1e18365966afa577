// The live job dashboard: a snapshot from /v1/jobs/events, then one event per change.
// EventSource cannot send an Authorization header, so the stream is read with fetch().
// A link can carry the token in its fragment (…/dashboard/#token=mtq_…): it is moved to
// localStorage and taken out of the address bar at once (fragments never reach a server).

const $ = (sel) => document.querySelector(sel);
const jobs = new Map();
const captures = new Map();
const filters = { state: "", kind: "", capture: "" };
let token = localStorage.getItem("matacq-token") || "";
let abort = null;
let retryMs = 1000;
window.dashboard = { jobs, captures, ready: false, events: 0 };

function tokenFromFragment() {
  const params = new URLSearchParams(location.hash.replace(/^#/, ""));
  const t = params.get("token");
  if (!t) return;
  token = t;
  localStorage.setItem("matacq-token", token);
  params.delete("token");
  const rest = params.toString();
  history.replaceState(null, "", location.pathname + location.search + (rest ? `#${rest}` : ""));
}

function api(path) {
  return fetch(path, { headers: { Authorization: `Bearer ${token}` } }).then(async (r) => {
    if (!r.ok) {
      let detail = r.statusText;
      try { detail = (await r.json()).detail || detail; } catch { /* not JSON */ }
      throw new Error(`${r.status} ${detail}`);
    }
    return r;
  });
}
const apiJson = (path) => api(path).then((r) => r.json());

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

const pct = (x) => (x === null || x === undefined || !Number.isFinite(x) ? "" : `${(100 * x).toFixed(1)} %`);

// The held-out summary of a fit's result: samples of the held-out images, and the images relit.
function heldout(j) {
  const h = (j.result && j.result.heldout) || {};
  const per = h.per_image || {};
  const relit = h.relit || {};
  return { samples: per.rel_rms_median, relit: relit.rel_rms_median };
}
const warningsOf = (j) => (j.result && j.result.warnings) || [];
// "stopped early …" where the fit's held-out error stopped rising and the best iterate was kept.
function earlyStop(report) {
  const s = (report && report.early_stopping) || {};
  return s.stopped_early ? `stopped early at iteration ${s.stopped_at}: kept iteration `
    + `${s.best_iteration} (held-out SER ${Number(s.best_heldout_ser).toPrecision(3)})` : "";
}
// The held-out cell: the median, with the early stop (if any) as its title and a marker.
function heldoutCell(value, report) {
  const stop = earlyStop(report);
  const td = cell(pct(value), stop ? "heldout stopped" : "heldout");
  if (stop) td.title = stop;
  return td;
}
const modelOf = (j) => (j.params && j.params.model) || (j.result && j.result.model) || "";
const captureName = (id) => (id ? (captures.get(id)?.name || id.slice(0, 8)) : "");

function visible(j) {
  return (!filters.state || j.state === filters.state)
    && (!filters.kind || j.kind === filters.kind)
    && (!filters.capture || j.capture_id === filters.capture);
}

function syncFilter(select, values, label) {
  const cur = select.value;
  const opts = [["", `every ${label}`], ...values];
  if (select.options.length === opts.length
      && [...select.options].every((o, i) => o.value === opts[i][0] && o.textContent === opts[i][1])) return;
  select.replaceChildren(...opts.map(([v, t]) => Object.assign(document.createElement("option"), { value: v, textContent: t })));
  select.value = opts.some(([v]) => v === cur) ? cur : "";
}

function renderFilters() {
  const all = [...jobs.values()];
  const uniq = (xs) => [...new Set(xs.filter(Boolean))].sort();
  syncFilter($("#filter-state"), uniq(all.map((j) => j.state)).map((s) => [s, s]), "state");
  syncFilter($("#filter-kind"), uniq(all.map((j) => j.kind)).map((k) => [k, k]), "kind");
  syncFilter($("#filter-capture"), uniq(all.map((j) => j.capture_id)).map((c) => [c, captureName(c)]), "capture");
}

function renderJobs() {
  renderFilters();
  const rows = [...jobs.values()].filter(visible).sort((a, b) => b.created_at.localeCompare(a.created_at));
  const body = $("#jobs tbody");
  body.replaceChildren(...rows.map((j) => {
    const tr = document.createElement("tr");
    tr.dataset.id = j.id;
    tr.dataset.state = j.state;
    tr.dataset.kind = j.kind;
    const h = heldout(j);
    const warn = warningsOf(j);
    tr.append(cell(j.id.slice(0, 8)), cell(j.kind), cell(modelOf(j), "model"),
      cell(captureName(j.capture_id), "capture"), cell(j.state, `state state-${j.state}`));
    const bar = document.createElement("td");
    bar.innerHTML = `<div class="bar"><div style="width:${Math.round(100 * j.progress)}%"></div></div>`;
    const w = cell(warn.length ? `⚠ ${warn.length}` : "", warn.length ? "warn" : "");
    if (warn.length) w.title = warn.join("\n");
    tr.append(bar, heldoutCell(h.samples, j.result), cell(pct(h.relit), "relit"), w,
      cell(j.error ? j.error.split("\n")[0] : j.message, "message"),
      cell(new Date(j.updated_at).toLocaleTimeString()));
    tr.addEventListener("click", () => showJob(j.id));
    return tr;
  }));
  const counts = {};
  for (const j of jobs.values()) counts[j.state] = (counts[j.state] || 0) + 1;
  $("#job-count").textContent = `${rows.length} shown · ` + Object.entries(counts).map(([s, n]) => `${n} ${s}`).join(" · ");
}

async function renderCaptures() {
  const page = await apiJson("/v1/captures?limit=100");
  for (const c of page.items) captures.set(c.id, c);
  $("#captures tbody").replaceChildren(...page.items.map((c) => {
    const tr = document.createElement("tr");
    tr.dataset.id = c.id;
    tr.append(cell(c.id.slice(0, 8)), cell(c.name), cell(c.rig_kind), cell(c.state),
      cell(`${c.files_complete}/${c.files_total}`), cell(`${(c.total_bytes / 2 ** 20).toFixed(1)} MiB`));
    tr.addEventListener("click", () => {
      filters.capture = filters.capture === c.id ? "" : c.id;
      $("#filter-capture").value = filters.capture;
      renderJobs();
    });
    return tr;
  }));
  renderJobs();
}

async function renderMaterials() {
  const page = await apiJson("/v1/materials?limit=100");
  $("#material-count").textContent = `${page.total}`;
  $("#materials tbody").replaceChildren(...page.items.map((m) => {
    const tr = document.createElement("tr");
    tr.dataset.id = m.id;
    const h = heldout({ result: m.report });
    const warn = (m.report && m.report.warnings) || [];
    tr.append(cell(m.id.slice(0, 8)), cell(m.model), cell(captureName(m.capture_id)),
      cell(`${(m.size / 2 ** 20).toFixed(2)} MiB`), heldoutCell(h.samples, m.report), cell(pct(h.relit)),
      cell(warn.join(" · "), "message"));
    const act = document.createElement("td");
    act.append(button("package", () => download(m.package_url, `${m.id}.mtqm`)));
    if (m.viewer_url) {  // the viewer reads the token this page keeps in localStorage
      const view = Object.assign(document.createElement("a"), { href: m.viewer_url,
        textContent: "view", className: "viewer", target: "_blank", rel: "noopener" });
      view.addEventListener("click", (ev) => ev.stopPropagation());
      act.append(" ", view);
    }
    tr.append(act);
    return tr;
  }));
}

function button(text, onclick) {
  const b = document.createElement("button");
  b.type = "button";
  b.textContent = text;
  b.addEventListener("click", (ev) => { ev.stopPropagation(); onclick().catch((e) => setDetailError(e)); });
  return b;
}

async function download(path, name) {
  const blob = await (await api(path)).blob();
  const a = Object.assign(document.createElement("a"), { href: URL.createObjectURL(blob), download: name });
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(a.href), 10_000);
}

function setDetailError(err) {
  $("#detail-links").textContent = String(err.message || err);
}

async function showJob(id) {
  const job = await apiJson(`/v1/jobs/${id}`);
  $("#detail").hidden = false;
  $("#detail-id").textContent = id;
  const links = $("#detail-links");
  links.replaceChildren();
  if (job.capture_id && (job.kind === "register" || job.kind === "extract" || job.kind === "fit")) {
    links.append(button("reconstruction", () => showJson(`/v1/captures/${job.capture_id}/reconstruction`)),
      button("mesh.ply", () => download(`/v1/captures/${job.capture_id}/reconstruction/mesh.ply`, "mesh.ply")));
  }
  if (job.kind === "fit" && job.state === "succeeded") {
    links.append(button("material", () => showJson(`/v1/materials/${id}`)),
      button("package", () => download(`/v1/materials/${id}/package`, `${id}.mtqm`)));
  }
  for (const a of job.artifacts || []) {
    if (a.name.endsWith(".png")) {
      links.append(button(a.name, async () => {
        const img = Object.assign(document.createElement("img"), { alt: a.name, className: "artifact" });
        img.src = URL.createObjectURL(await (await api(`/v1/jobs/${id}/artifacts/${a.name}`)).blob());
        $("#detail-body").replaceChildren(img);
      }));
    }
  }
  $("#detail-body").textContent = JSON.stringify(job, null, 2);
}

async function showJson(path) {
  $("#detail-body").textContent = JSON.stringify(await apiJson(path), null, 2);
}

async function stream() {
  abort?.abort();
  abort = new AbortController();
  const r = await fetch("/v1/jobs/events", {
    headers: { Authorization: `Bearer ${token}`, Accept: "text/event-stream" },
    signal: abort.signal,
  });
  if (!r.ok) {
    const err = new Error(`${r.status}: ${(await r.json()).detail}`);
    err.fatal = r.status === 401 || r.status === 403;
    throw err;
  }
  setStatus("live", "ok");
  retryMs = 1000;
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
  throw new Error("disconnected");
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
    renderMaterials().catch(() => {});
  } else if (event === "job") {
    const old = jobs.get(payload.id);
    if (!old || old.version < payload.version) jobs.set(payload.id, payload);
    if (!old) renderCaptures().catch(() => {});
    if (payload.kind === "fit" && payload.state === "succeeded" && old?.state !== "succeeded") {
      renderMaterials().catch(() => {});
    }
  }
  window.dashboard.events += 1;
  renderJobs();
}

async function connect() {
  setStatus("connecting…");
  try {
    await stream();
  } catch (err) {
    if (err.name === "AbortError") return;
    setStatus(String(err.message || err), "error");
    if (err.fatal) return;                    // a wrong token: wait for a new one
    setTimeout(connect, retryMs);             // the server restarted or the network dropped
    retryMs = Math.min(30_000, retryMs * 2);
  }
}

$("#login").addEventListener("submit", (ev) => {
  ev.preventDefault();
  token = $("#token").value.trim();
  localStorage.setItem("matacq-token", token);
  connect();
});

for (const name of ["state", "kind", "capture"]) {
  $(`#filter-${name}`).addEventListener("change", (ev) => {
    filters[name] = ev.target.value;
    renderJobs();
  });
}

tokenFromFragment();
if (token) {
  $("#token").value = token;
  connect();
}
