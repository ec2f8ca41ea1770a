/* The Curiosity dashboard: one page, five tabs, plain DOM. Every API call carries the key the
   person typed (sessionStorage, this tab's session only); images are fetched with the key and
   shown through object URLs; job events are server-sent events read with fetch() so that the
   Authorization header goes with them. */
"use strict";

const KEY_STORE = "curiosity.key";
const TERMINAL = new Set(["succeeded", "failed", "canceled"]);
const KS = ["recall@1", "recall@5", "recall@10", "recall@20"];
const TASKS = ["grasp", "push", "poke", "identity", "autoencoder"];
// the verification figures the export gates on (workers/export.py): each must be within its tolerance
const EXACT = new Set(["embed_ort_vs_torch", "grasp_ort_vs_torch", "grasp_dense_vs_patches", "grasp_some_bins_vs_all"]);
const NOT_EXACT = {
  grasp_turned_bins_vs_patches_mean: "not an exactness check: bins other than 0 are read between cells (a mean, on a noise image)",
};

// --- small helpers ---------------------------------------------------------------------------

const $ = (sel, root = document) => root.querySelector(sel);

function h(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") node.className = v;
    else if (k === "text") node.textContent = v;
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else if (k === "dataset") Object.assign(node.dataset, v);
    else node.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children.flat()) if (c !== null && c !== undefined && c !== false) node.append(c);
  return node;
}

const short = id => (id ? String(id).slice(0, 8) : "");
const pct = v => Format.pct(v);
const num = v => (typeof v === "number" ? Format.sig(v) : v === undefined || v === null ? Format.MISSING : String(v));
const when = s => (s ? new Date(s).toLocaleString() : Format.MISSING);
const label = name => name.replace(/_/g, " ");
function bytes(n) {
  if (typeof n !== "number") return Format.MISSING;
  const u = ["B", "KiB", "MiB", "GiB"];
  let i = 0;
  while (n >= 1024 && i < u.length - 1) { n /= 1024; i++; }
  return `${n.toFixed(i ? 1 : 0)} ${u[i]}`;
}

// --- the API ---------------------------------------------------------------------------------

class ApiError extends Error {
  constructor(status, problem, path) {
    const title = problem.title || `HTTP ${status}`;
    super(`${status} ${title}: ${problem.detail || ""}`);
    this.status = status;
    this.title = title;
    this.detail = problem.detail || "";
    this.errors = Array.isArray(problem.errors) ? problem.errors : [];
    this.path = path;
  }
}

const key = () => sessionStorage.getItem(KEY_STORE);

async function problemOf(response, path) {
  let body = {};
  try {
    const type = response.headers.get("content-type") || "";
    if (type.includes("json")) body = await response.json();
    else body = { detail: (await response.text()).slice(0, 300) };
  } catch (_) { /* an empty or broken body: the status says enough */ }
  if (typeof body.detail !== "string") body.detail = body.detail ? JSON.stringify(body.detail) : "";
  return new ApiError(response.status, body, path);
}

async function api(path, { method = "GET", json, form, raw = false, signal } = {}) {
  const k = key();
  if (!k) throw new ApiError(401, { title: "No key", detail: "enter an API key first" }, path);
  const headers = { Authorization: `Bearer ${k}` };
  let body;
  if (json !== undefined) { headers["Content-Type"] = "application/json"; body = JSON.stringify(json); }
  if (form) body = form;
  let response;
  try {
    response = await fetch(path, { method, headers, body, signal });
  } catch (e) {
    if (e.name === "AbortError") throw e;
    throw new ApiError(0, { title: "Network error", detail: `${method} ${path}: ${e.message}` }, path);
  }
  if (!response.ok) {
    const err = await problemOf(response, path);
    if (err.status === 401) keyRefused(err);
    throw err;
  }
  if (raw) return response;
  return response.status === 204 ? null : response.json();
}

const blobUrls = new Map(); // sha256 -> Promise<object URL>

function blobUrl(sha) {
  if (!blobUrls.has(sha)) {
    const p = api(`/blobs/${sha}`, { raw: true }).then(r => r.blob()).then(b => URL.createObjectURL(b));
    p.catch(() => blobUrls.delete(sha));
    blobUrls.set(sha, p);
  }
  return blobUrls.get(sha);
}

function blobImg(sha, alt = "") {
  const img = h("img", { alt, class: "loading", dataset: { sha256: sha } });
  blobUrl(sha).then(url => { img.src = url; img.classList.remove("loading"); })
    .catch(e => { img.classList.replace("loading", "broken"); img.title = e.message; });
  return img;
}

function loadImage(url) {
  return new Promise((resolve, reject) => {
    const img = new Image();
    img.onload = () => resolve(img);
    img.onerror = () => reject(new Error("the image did not decode"));
    img.src = url;
  });
}

// --- errors shown to the person --------------------------------------------------------------

function showError(err, context) {
  if (err && err.name === "AbortError") return;
  console.error(context, err);
  const box = $("#error");
  const isApi = err instanceof ApiError;
  $("#error-title").textContent = `${context ? context + " — " : ""}${isApi ? (err.status ? err.status + " " : "") + err.title : "Error"}`;
  $("#error-detail").textContent = isApi ? err.detail : String(err && err.message ? err.message : err);
  const list = $("#error-fields");
  // the field list adds to the detail only when it says more than the detail already does
  const fields = isApi && !(err.errors.length === 1 && err.detail.includes(err.errors[0].message || "")) ? err.errors : [];
  list.replaceChildren(...fields.map(e => h("li", {}, h("code", { text: e.field || "" }), ` ${e.message || ""}`)));
  box.dataset.status = isApi ? String(err.status) : "";
  box.hidden = false;
}

function clearError() { $("#error").hidden = true; }

function keyRefused(err) {
  sessionStorage.removeItem(KEY_STORE);
  route();
  setTimeout(() => showError(err, "The API refused the key"), 0);
}

// --- pages and routing -----------------------------------------------------------------------

const pages = {};
let current = null;

function route() {
  const [name, arg] = (location.hash.replace(/^#/, "") || "overview").split("/");
  const signedIn = !!key();
  $("#tabs").hidden = !signedIn;
  $("#session").hidden = !signedIn;
  const target = signedIn ? (pages[name] ? name : "overview") : "login";
  if (current && current !== target && pages[current] && pages[current].leave) pages[current].leave();
  for (const section of document.querySelectorAll("main > .page")) section.hidden = section.id !== `page-${target}`;
  for (const a of document.querySelectorAll("#tabs a")) a.classList.toggle("active", a.dataset.tab === target);
  if (signedIn) $("#key-hint").textContent = `key ${key().slice(0, 8)}…`;
  current = target;
  if (target === "login") { $("#key-input").focus(); return; }
  pages[target].enter(arg ? decodeURIComponent(arg) : undefined).catch(e => showError(e, `Loading ${target}`));
}

// --- overview --------------------------------------------------------------------------------

pages.overview = {
  async enter() {
    const stats = await api("/stats");
    const cards = $("#count-cards");
    const card = (name, value, cls = "") => h("div", { class: `count ${cls}`, dataset: { kind: name } },
      h("div", { class: "value", text: String(value) }), h("div", { class: "name", text: name }));
    cards.replaceChildren(card("total", stats.total, "total"),
      ...Object.entries(stats.counts).map(([kind, n]) => card(kind, n)), card("images", stats.blobs, "images"));
    const robots = Object.entries(stats.robots).sort((a, b) => b[1] - a[1]);
    if (robots.length) Charts.groupedBars($("#robots-chart"), robots.slice(0, 12).map(([r, n]) => ({ label: r, values: { records: n } })), ["records"],
      { ylabel: "records", xlabel: "robot", valueText: String, title: "records per robot" });
    else $("#robots-chart").replaceChildren(h("p", { class: "muted", text: "No records yet." }));
    const objects = Object.entries(stats.objects).sort((a, b) => b[1] - a[1]);
    const total = stats.objects_total ?? objects.length, shown = objects.slice(0, 60);
    $("#objects-note").textContent = `${total} objects` + (total > shown.length ? `, the ${shown.length} with the most records:` : "");
    const more = total - shown.length;
    $("#objects-list").replaceChildren(...shown.map(([o, n]) => h("span", { class: "chip" }, o, h("b", { text: String(n) }))),
      ...(more > 0 ? [h("span", { class: "muted", text: `and ${more} more` })] : []));
    await this.timeline(stats);
  },

  async timeline(stats) {
    // per day of arrival, counted by the server (/stats): a robot's captured_at is its own clock,
    // and a simulator's is one fixed day
    const perDay = stats.received_per_day || {};
    const days = Object.keys(perDay).sort();
    $("#timeline-note").textContent = "(by day received, the last 30 days)";
    if (days.length) Charts.stackedBars($("#timeline-chart"), days.map(d => ({ label: d, parts: perDay[d] })), ["grasp", "push", "poke", "views"],
      { ylabel: "records", xlabel: "day received (UTC)", title: "records per day and kind" });
    else $("#timeline-chart").replaceChildren(h("p", { class: "muted", text: "No records in the last 30 days." }));
    // sample images: the first records, one image each
    const samples = (await api("/interactions?limit=12")).items.reverse().filter(it => it.images && it.images.length);
    $("#samples").replaceChildren(...samples.map(it => h("figure", { class: "thumb" },
      blobImg(it.images[0].sha256, `${it.kind} ${it.object_id || ""}`),
      h("figcaption", {}, h("b", { text: it.kind }), ` ${it.object_id || ""}`))));
    if (!samples.length) $("#samples").append(h("p", { class: "muted", text: "No images yet." }));
  },
};

// --- jobs ------------------------------------------------------------------------------------

// where a job is, as GET /jobs answers it: "stage 1 · step 120 of 250 · about 1 min 20 s of training left"
const STAGE_PHASES = { 1: "stage 1", 2: "stage 2", 3: "distilling the grasp map" };
const TRAINING_PHASES = new Set(["loading the data", ...Object.values(STAGE_PHASES)]);

function duration(seconds) {
  const s = Math.round(seconds);
  if (s < 60) return `${s} s`;
  if (s < 3600) return `${Math.floor(s / 60)} min ${String(s % 60).padStart(2, "0")} s`;
  return `${Math.floor(s / 3600)} h ${String(Math.floor((s % 3600) / 60)).padStart(2, "0")} min`;
}

function phaseText(phase, step, eta) {
  return [phase, Array.isArray(step) && `step ${step[0]} of ${step[1]}`,
          typeof eta === "number" && `about ${duration(eta)} of training left`].filter(Boolean).join(" · ");
}

const jobsPage = {
  selected: null, // job id
  job: null,
  stream: null, // AbortController of the event stream
  timer: null,
  losses: {}, // task -> [[x, loss], ...]
  stage2At: null,
  renderPending: false,

  async enter(arg) {
    if (arg && arg !== this.selected) this.select(arg);
    await this.refresh();
    clearInterval(this.timer);
    this.timer = setInterval(() => this.refresh().catch(e => showError(e, "Refreshing jobs")), 2000);
  },

  leave() { clearInterval(this.timer); this.timer = null; },

  async refresh() {
    const { items } = await api("/jobs?limit=50");
    const body = $("#jobs-table tbody");
    body.replaceChildren(...items.map(job => this.row(job)));
    if (!items.length) body.append(h("tr", {}, h("td", { colspan: 8, class: "muted", text: "No jobs yet: start one above." })));
    const mine = items.find(j => j.id === this.selected);
    if (mine) this.showJob(mine);
  },

  row(job) {
    const latest = Object.entries(job.losses || {}).map(([t, v]) => `${t} ${num(v)}`).join(" · ");
    const cancel = TERMINAL.has(job.status) ? "" :
      h("button", { type: "button", class: "danger small", onclick: ev => { ev.stopPropagation(); this.cancel(job.id); } }, "Cancel");
    return h("tr", { class: job.id === this.selected ? "selected clickable" : "clickable", dataset: { jobId: job.id, status: job.status },
                     onclick: () => this.select(job.id) },
      h("td", { class: "mono", text: short(job.id) }),
      h("td", { text: (job.config && job.config.name) || job.kind }),
      h("td", {}, h("span", { class: `badge ${job.status}`, text: job.status })),
      h("td", {}, h("progress", { max: 1, value: job.progress || 0 }), h("span", { class: "mono small", text: ` ${Math.round((job.progress || 0) * 100)}%` }),
        job.status === "running" && job.phase ? h("div", { class: "small muted job-phase", text: phaseText(job.phase, job.step, job.eta_s) }) : ""),
      h("td", { class: "small", text: latest || Format.MISSING }),
      h("td", { class: "small", text: when(job.created_at) }),
      h("td", {}, job.model_id ? h("a", { href: `#models/${job.model_id}`, class: "mono", onclick: ev => ev.stopPropagation(), text: short(job.model_id) }) : Format.MISSING),
      h("td", {}, cancel));
  },

  // the form's filled number fields, by name; an empty field is left to the server's default
  numbers(fd, names) {
    const out = {};
    for (const name of names) {
      const v = String(fd.get(name) || "").trim();
      if (v !== "") out[name] = Number(v);
    }
    const name = String(fd.get("name") || "").trim();
    if (name) out.name = name;
    return out;
  },

  async start(path, body, button) {
    button.disabled = true;
    try {
      const { job_id } = await api(path, { method: "POST", json: body });
      clearError();
      this.select(job_id);
      await this.refresh();
    } finally {
      button.disabled = false;
    }
  },

  async submit(form) {
    const fd = new FormData(form);
    const body = { preset: fd.get("preset"), tasks: fd.getAll("task"), evaluate: form.elements.evaluate.checked,
                   ...this.numbers(fd, ["stage1_iters", "stage2_cycles", "batch_size", "seed", "grasp_distill_steps"]) };
    await this.start("/jobs/train", body, $("#train-submit"));
  },

  async submitLoop(form) {
    const fd = new FormData(form);
    const body = { policy: fd.get("policy"), ...this.numbers(fd, ["rounds", "grasps_per_round", "heldout_grasps", "seed"]) };
    const iters = String(fd.get("stage1_iters") || "").trim(), head = fd.get("grasp_angles");
    if (iters !== "" || head) body.train = { stage1_iters: iters !== "" ? Number(iters) : 250, stage2_cycles: 0 };
    if (head) body.train.grasp_angles = head;
    await this.start("/jobs/loop", body, $("#loop-submit"));
  },

  async cancel(id) {
    try {
      await api(`/jobs/${id}/cancel`, { method: "POST" });
      await this.refresh();
    } catch (e) { showError(e, `Canceling job ${short(id)}`); }
  },

  select(id) {
    if (this.stream) this.stream.abort();
    this.selected = id;
    this.job = null;
    this.losses = {};
    this.stage2At = null;
    this.phase = null; // from GET /jobs (every refresh)
    this.eta = null;
    this.step = null; // from the progress events, finer than the refreshes
    this.eventPhase = null;
    this.rounds = []; // a loop's finished rounds: its `round` events, then its result
    this.renderRounds();
    $("#job-detail-id").textContent = id;
    $("#job-detail-body").hidden = false;
    $("#job-log").textContent = "";
    $("#job-detail-stage").textContent = "";
    $("#job-detail-progress").value = 0;
    $("#job-detail-pct").textContent = "0%";
    $("#loss-charts").replaceChildren(h("p", { class: "muted small", text: "No progress reported yet." }));
    for (const tr of document.querySelectorAll("#jobs-table tbody tr")) tr.classList.toggle("selected", tr.dataset.jobId === id);
    if (location.hash !== `#jobs/${id}`) history.replaceState(null, "", `#jobs/${id}`);
    api(`/jobs/${id}`).then(job => this.showJob(job)).catch(e => showError(e, `Job ${short(id)}`));
    this.follow(id);
  },

  showJob(job) {
    if (job.id !== this.selected) return;
    this.job = job;
    const badge = $("#job-detail-status");
    badge.textContent = job.status;
    badge.className = `badge ${job.status}`;
    this.setProgress(job.progress || 0, TERMINAL.has(job.status));
    this.phase = job.phase || null;
    this.eta = job.eta_s ?? null;
    if (Array.isArray(job.step)) this.step = job.step;
    this.renderPhase(job.status);
    $("#job-detail-cancel").hidden = TERMINAL.has(job.status);
    const error = $("#job-detail-error");
    error.hidden = !job.error;
    error.textContent = job.error ? `Error: ${job.error}` : "";
    $("#job-losses").hidden = job.kind === "loop"; // a loop's rounds train in jobs of their own, listed below
    if (job.kind === "loop" && job.result && Array.isArray(job.result.rounds)) {
      this.rounds = job.result.rounds;
      this.renderRounds(job.result);
    }
    $("#job-detail-model").hidden = !job.model_id;
    if (job.model_id) {
      const a = $("#job-detail-model-link");
      a.textContent = job.model_id;
      a.href = `#models/${job.model_id}`;
    }
  },

  setProgress(value, exact = false) {
    const bar = $("#job-detail-progress");
    const v = exact ? value : Math.max(Number(bar.value) || 0, value); // replayed events never move it back
    bar.value = v;
    $("#job-detail-pct").textContent = `${Math.round(v * 100)}%`;
  },

  async follow(id) {
    const controller = new AbortController();
    this.stream = controller;
    let after = 0;
    for (let attempt = 0; !controller.signal.aborted; attempt++) {
      try {
        await readEvents(`/jobs/${id}/events?after=${after}`, controller.signal, ev => {
          if (ev.id) after = Number(ev.id) || after;
          this.onEvent(ev);
        });
      } catch (e) {
        if (e.name === "AbortError") return;
        if (e instanceof ApiError && e.status >= 400 && e.status < 500) { showError(e, `Events of job ${short(id)}`); return; }
      }
      // the stream ends when the job has ended; otherwise it was cut: pick it up where it stopped
      const job = await api(`/jobs/${id}`, { signal: controller.signal }).catch(() => null);
      if (controller.signal.aborted) return;
      if (job) this.showJob(job);
      if (job && TERMINAL.has(job.status)) return;
      await new Promise(r => setTimeout(r, Math.min(5000, 500 * (attempt + 1))));
    }
  },

  onEvent(ev) {
    let data = {};
    try { data = JSON.parse(ev.data); } catch (_) { data = { message: ev.data }; }
    if (ev.event === "progress") {
      const x = data.progress;
      if (data.stage === 2 && this.stage2At === null) this.stage2At = x;
      for (const [task, value] of Object.entries(data.losses || {})) {
        const series = this.losses[task] || (this.losses[task] = []);
        while (series.length && series[series.length - 1][0] >= x) series.pop(); // a resumed attempt redoes steps
        series.push([x, value]);
      }
      const evaluate = !(this.job && this.job.config && this.job.config.evaluate === false);
      this.setProgress(x * (evaluate ? 0.9 : 1));
      this.step = [data.step, data.steps];
      this.eventPhase = STAGE_PHASES[data.stage] || `stage ${data.stage}`;
      this.renderPhase();
      this.scheduleRender();
    } else if (ev.event === "round") {
      this.rounds = this.rounds.filter(r => r.round !== data.round).concat([data]).sort((a, b) => a.round - b.round);
      this.renderRounds();
      this.log(data.message || JSON.stringify(data));
    } else if (ev.event === "status") {
      const badge = $("#job-detail-status");
      badge.textContent = data.status;
      badge.className = `badge ${data.status}`;
      this.log(`status: ${data.status}${data.worker ? " (" + data.worker + ")" : ""}${data.error ? " — " + data.error : ""}`);
      if (TERMINAL.has(data.status)) this.refresh().catch(e => showError(e, "Refreshing jobs")); // the list shows it too
    } else {
      this.log(data.message ? `${data.message}${data.traceback ? "\n" + data.traceback : ""}` : JSON.stringify(data));
    }
  },

  renderRounds(result = null) {
    // each round's served model greedy on the held-out objects beside the random sampler on the
    // same episodes, with 95% intervals that resample objects (the job's `round` events, then its result)
    const box = $("#loop-rounds");
    box.hidden = !this.rounds.length;
    if (!this.rounds.length) return;
    const fig = v => (Number.isFinite(v) ? v.toFixed(3) : Format.MISSING);
    const iv = ([lo, hi]) => `[${fig(lo)}, ${fig(hi)}]`;
    const ratio = v => (Number.isFinite(v) ? v.toFixed(2) : Format.MISSING); // null where random's rate was 0
    $("#loop-table tbody").replaceChildren(...this.rounds.map(r => h("tr", { dataset: { round: r.round } },
      h("td", { text: String(r.round) }), h("td", { text: r.policy }), h("td", { text: String(r.grasps_collected) }),
      h("td", { text: fig(r.grasp_auc) }),
      h("td", { title: r.decision || "", text: r.promoted ? "new model" : "kept" }),
      h("td", { class: "mono", text: `${fig(r.heldout_success)} ${iv(r.heldout_ci)}` }),
      h("td", { class: "mono", text: `${ratio(r.vs_random.ratio)} [${r.vs_random.ratio_ci.map(ratio).join(", ")}] ${r.vs_random.verdict}` }),
      h("td", {}, r.train_job_id ? h("a", { href: `#jobs/${r.train_job_id}`, class: "mono", text: short(r.train_job_id) }) : Format.MISSING))));
    const random = r => (result ? [result.random_success, result.random_ci] : [r.vs_random.random_success, r.vs_random.random_ci]);
    Charts.groupedBars($("#loop-chart"), this.rounds.map(r => ({
      label: `round ${r.round} (${r.grasps_total ?? r.grasps_collected} grasps)`,
      values: { "served model, greedy": r.heldout_success, "random sampler": random(r)[0] },
      intervals: { "served model, greedy": r.heldout_ci, "random sampler": random(r)[1] },
    })), ["served model, greedy", "random sampler"], { percent: true, max: 1, ylabel: "held-out grasp success",
      title: "grasp success on held-out objects per round (95% intervals resample objects)", xlabel: "round (grasps collected so far)" });
  },

  renderPhase(status = this.job && this.job.status) {
    // the refresh's phase is the job's; while it trains, the latest progress event's stage and
    // step are newer. An ended job says nothing here: its badge does
    const box = $("#job-detail-stage");
    if (TERMINAL.has(status)) { box.textContent = ""; box.dataset.phase = status; return; }
    const training = !this.phase || TRAINING_PHASES.has(this.phase) || this.phase === "running";
    const phase = training && this.eventPhase ? this.eventPhase : this.phase || this.eventPhase || "";
    box.dataset.phase = phase;
    box.textContent = phaseText(phase, TRAINING_PHASES.has(phase) ? this.step : null, training ? this.eta : null);
  },

  log(line) {
    const pre = $("#job-log");
    pre.textContent += `${line}\n`;
  },

  scheduleRender() {
    if (this.renderPending) return;
    this.renderPending = true;
    setTimeout(() => { this.renderPending = false; this.renderLosses(); }, 150);
  },

  renderLosses() {
    // one chart, one line per task (each task keeps its colour), log-scaled when losses span a decade
    const box = $("#loss-charts");
    const tasks = Object.keys(this.losses);
    if (!tasks.length) return;
    const rank = t => (TASKS.includes(t) ? TASKS.indexOf(t) : TASKS.length);
    tasks.sort((a, b) => rank(a) - rank(b) || a.localeCompare(b));
    const div = h("div", { class: "loss-chart", dataset: { tasks: tasks.join(" ") } });
    box.replaceChildren(div);
    Charts.lossChart(div, Object.fromEntries(tasks.map(t => [t, this.losses[t]])), {
      title: "training loss per task", xlabel: "training progress (share of all iterations: stage 1, then stage 2)",
      colours: Object.fromEntries(tasks.map(t => [t, Charts.PALETTE[rank(t) % Charts.PALETTE.length]])),
      marks: this.stage2At !== null ? [{ x: this.stage2At, label: "stage 2" }] : [],
    });
  },
};
pages.jobs = jobsPage;

/* Server-sent events over fetch(): EventSource cannot send an Authorization header. */
async function readEvents(path, signal, onEvent) {
  const response = await api(path, { raw: true, signal });
  const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = "", event = { event: "message", data: [], id: null };
  const dispatch = () => {
    if (event.data.length) onEvent({ event: event.event, data: event.data.join("\n"), id: event.id });
    event = { event: "message", data: [], id: null };
  };
  const line = text => {
    if (text === "") return dispatch();
    if (text.startsWith(":")) return; // a comment: the server's keep-alive ping
    const colon = text.indexOf(":");
    const field = colon < 0 ? text : text.slice(0, colon);
    let value = colon < 0 ? "" : text.slice(colon + 1);
    if (value.startsWith(" ")) value = value.slice(1);
    if (field === "event") event.event = value;
    else if (field === "data") event.data.push(value);
    else if (field === "id") event.id = value;
  };
  for (;;) {
    const { value, done } = await reader.read();
    if (done) break;
    buffer += value;
    let m;
    // lines end in CRLF, LF or CR; a CR at the end of the buffer may be half of a CRLF
    while ((m = /\r\n|\n|\r(?!$)/.exec(buffer))) {
      line(buffer.slice(0, m.index));
      buffer = buffer.slice(m.index + m[0].length);
    }
  }
  if (buffer) line(buffer.replace(/\r$/, ""));
  dispatch();
}

// --- models ----------------------------------------------------------------------------------

function methodsOf(metrics) {
  const names = Object.keys(metrics || {}).filter(k => metrics[k] && typeof metrics[k] === "object" && metrics[k].instance);
  return names.sort((a, b) => (a === "ours" ? -1 : b === "ours" ? 1 : a.localeCompare(b)));
}

const modelsPage = {
  selected: null,
  items: [],

  async enter(arg) {
    const data = await api("/models");
    this.items = data.items || [];
    this.promoted = data.promoted;
    if (arg) this.selected = arg;
    if (!this.selected && this.items.length) this.selected = data.promoted || this.items[0].id;
    this.renderTable();
    if (this.selected) await this.show(this.selected);
    else $("#model-detail").hidden = true;
  },

  renderTable() {
    const body = $("#models-table tbody");
    body.replaceChildren(...this.items.map(m => {
      const ours = (m.metrics || {}).ours || {};
      const evaluated = !!(m.metrics || {}).ours;
      const figure = (v, key) => h("td", { text: pct(v), title: Format.finite(v) ? undefined
        : evaluated ? Format.why(key) : "not evaluated: the job ran without held-out objects or with evaluate off" });
      return h("tr", { class: `clickable${m.id === this.selected ? " selected" : ""}`, dataset: { modelId: m.id },
                       onclick: () => { location.hash = `#models/${m.id}`; } },
        h("td", { class: "mono", text: short(m.id) }),
        h("td", { text: m.name || Format.MISSING }),
        h("td", { text: m.preset || Format.MISSING }),
        h("td", { class: "small", text: when(m.created_at) }),
        figure((ours.instance || {})["recall@1"], "instance recall@1"),
        figure((ours.category || {})["recall@1"], "category recall@1"),
        figure(ours.linear_probe_accuracy, "linear_probe_accuracy"),
        h("td", {}, m.promoted ? h("span", { class: "badge succeeded", text: "promoted" }) : ""),
        h("td", {}, h("a", { href: `#analysis/${m.id}`, class: "small", onclick: ev => ev.stopPropagation(), text: "analysis" })));
    }));
    if (!this.items.length) body.append(h("tr", {}, h("td", { colspan: 9, class: "muted", text: "No models yet: a training job that succeeds makes one." })));
  },

  async show(id) {
    const m = await api(`/models/${id}`);
    const promoted = m.promoted || this.promoted === m.id;
    $("#model-detail").hidden = false;
    $("#model-detail").dataset.modelId = m.id;
    $("#model-detail-id").textContent = m.id;
    $("#model-detail-badge").replaceChildren(promoted ? h("span", { class: "badge succeeded", id: "model-promoted-badge", text: "promoted" }) : "");
    const promote = $("#model-promote");
    promote.hidden = promoted;
    promote.onclick = () => this.promote(m.id);
    const skipped = (m.metrics || {}).skipped_tasks || [];
    $("#model-detail-meta").textContent = [m.name && `name ${m.name}`, `preset ${m.preset}`, `created ${when(m.created_at)}`,
      m.job_id && `job ${short(m.job_id)}`, skipped.length && `skipped tasks: ${skipped.join(", ")}`,
      m.promoted_at && `served since ${when(m.promoted_at)}`].filter(Boolean).join(" · ");
    this.renderMetrics(m.metrics || {});
    this.renderRetrieval(promoted);
    this.renderStudy((m.metrics || {}).study);
    this.renderVerification(m.verification || {});
    this.renderHeads(m.metrics || {});
    this.renderTransfer((m.metrics || {}).transfer);
    this.renderArtifacts(m.artifacts || {});
    this.renderProvenance(m);
    this.renderCard(m.id);
  },

  async renderCard(id) {
    // GET /models/{id}/card needs the key, so the card is fetched and offered as an object URL
    let text;
    try {
      text = await api(`/models/${id}/card`, { raw: true }).then(r => r.text());
    } catch (e) {
      $("#model-card").textContent = `No card: ${e.message}`;
      return;
    }
    $("#model-card").textContent = text;
    const link = $("#model-card-download");
    if (link.href.startsWith("blob:")) URL.revokeObjectURL(link.href);
    link.href = URL.createObjectURL(new Blob([text], { type: "text/markdown" }));
    link.download = `model-card-${id}.md`;
  },

  renderMetrics(metrics) {
    const methods = methodsOf(metrics);
    const box = $("#model-metrics");
    if (!methods.length) {
      box.replaceChildren(h("p", { class: "muted", text: "No evaluation: the job ran without held-out objects (views with meta split=eval) or with evaluate off." }));
      $("#chart-instance").replaceChildren();
      $("#chart-category").replaceChildren();
      return;
    }
    const levelCols = [...KS, "mAP"];
    const cols = [...levelCols.map(k => ["instance", k]), ...levelCols.map(k => ["category", k]), ["linear_probe_accuracy"]];
    const value = (m, c) => (c.length === 1 ? metrics[m][c[0]] : (metrics[m][c[0]] || {})[c[1]]);
    const intervalOf = (m, c) => {
      const iv = metrics[m].intervals || {};
      const r = c.length === 1 ? iv[c[0]] : (iv[c[0]] || {})[c[1]];
      return Array.isArray(r) && r.every(Format.finite) ? r : null;
    };
    const interval = (m, c) => {
      if (!Format.finite(value(m, c))) return Format.why(c.join(" "));
      const r = intervalOf(m, c);
      return r ? `95% interval ${pct(r[0])} to ${pct(r[1])}` : "";
    };
    const best = cols.map(c => Math.max(...methods.map(m => (typeof value(m, c) === "number" ? value(m, c) : -Infinity))));
    const ours = metrics.ours || {};
    const table = h("table", { class: "table metrics", id: "metrics-table" },
      h("thead", {},
        h("tr", {}, h("th", { rowspan: 2, text: "features" }), h("th", { colspan: 5, text: "instance retrieval" }),
          h("th", { colspan: 5, text: "category retrieval" }), h("th", { rowspan: 2, text: "linear probe" })),
        h("tr", {}, ...[...levelCols, ...levelCols].map(k => h("th", { text: k.replace("recall", "R") })))),
      h("tbody", {}, ...methods.map(m => h("tr", { class: m === "ours" ? "ours" : "", dataset: { method: m } },
        h("th", { text: label(m) + (metrics[m].n_runs ? ` (${metrics[m].n_runs} inits)` : "") }),
        ...cols.map((c, i) => h("td", { class: value(m, c) === best[i] && methods.length > 1 ? "best" : "",
                                       title: interval(m, c), text: pct(value(m, c)) }))))));
    const note = h("p", { class: "muted small", id: "metrics-note",
      text: `${ours.n_objects ?? "?"} held-out objects, ${ours.n_queries ?? "?"} queries (every view against all other images). ` +
            "Hover a figure for its 95% interval (resampling whole objects)." });
    box.replaceChildren(table, note, this.verdicts(metrics));
    for (const level of ["instance", "category"]) {
      const any = methods.some(m => KS.some(k => Format.finite((metrics[m][level] || {})[k])));
      if (!any) {  // say why rather than draw empty axes
        $(`#chart-${level}`).replaceChildren(h("p", { class: "muted", dataset: { empty: level }, text: level === "category"
          ? "No category recall: no held-out category has two objects or more, so no query has another object of its category to find."
          : "No instance recall: no held-out object has two views or more." }));
        continue;
      }
      Charts.groupedBars($(`#chart-${level}`), KS.map(k => ({ label: k.replace("recall", "R"),
        values: Object.fromEntries(methods.map(m => [label(m), (metrics[m][level] || {})[k]])),
        intervals: Object.fromEntries(methods.map(m => [label(m), intervalOf(m, [level, k])])) })),
        methods.map(label), { percent: true, max: 1, ylabel: `${level} recall@k (%)`, title: `${level} recall@k against the baselines`,
                              xlabel: "k (bars: value in %, whiskers: 95% interval over objects)" });
    }
  },

  verdicts(metrics) {
    // the paired comparisons, in words: the headline figures whichever way they go, then every
    // other figure that loses (a win on one figure hides no loss on another); a figure with no
    // interval says it was not computed, and why (the API marks it)
    const comparisons = metrics.comparisons || {};
    const headline = [["instance", "recall@1"], ["instance", "mAP"], ["category", "mAP"]];
    const isHeadline = (level, metric) => headline.some(([l, m]) => l === level && m === metric);
    const items = [];
    for (const [baseline, c] of Object.entries(comparisons)) {
      const losses = ["instance", "category"].flatMap(level => Object.entries(c[level] || {})
        .filter(([metric, d]) => !isHeadline(level, metric) && d && d.verdict === "loses").map(([metric]) => [level, metric]));
      for (const [level, metric] of [...headline, ...losses]) {
        const d = (c[level] || {})[metric];
        if (!d) continue;
        const computed = d.verdict !== "not computed" && [d.diff, d.low, d.high].every(Format.finite);
        if (!computed) {
          items.push(h("li", { class: "muted", dataset: { baseline, verdict: "not computed", figure: `${level} ${metric}` },
            text: `ours vs ${label(baseline)} on ${level} ${metric}: not computed: ${d.why || "no paired interval"}` }));
          continue;
        }
        const word = { beats: "beats", loses: "loses to", "inside the noise": "is not distinguishable from" }[d.verdict] || d.verdict;
        const cls = { beats: "ok", loses: "bad", "inside the noise": "warn" }[d.verdict] || "";
        const sign = x => (x >= 0 ? "+" : "") + (x * 100).toFixed(1);
        items.push(h("li", { class: cls, dataset: { baseline, verdict: d.verdict, figure: `${level} ${metric}` },
          text: `ours ${word} ${label(baseline)} on ${level} ${metric}: ${sign(d.diff)} points [${sign(d.low)}, ${sign(d.high)}]` }));
      }
    }
    if (!items.length) return h("p", { class: "muted", id: "model-verdicts", text: "No paired comparisons for this model (evaluated before they existed)." });
    return h("div", {}, h("h3", { text: "Does it beat the baselines? (paired, 95%)" }), h("ul", { id: "model-verdicts" }, ...items));
  },

  renderStudy(study) {
    // the study this model belongs to: every variant's seeds averaged, the baselines, the verdicts
    const box = $("#model-study");
    if (!study || !(study.rows || []).length) { box.hidden = true; return; }
    box.hidden = false;
    const cols = [...new Set(study.rows.flatMap(r => Object.keys(r)))];
    box.replaceChildren(
      h("h3", { text: `Study ${short(study.id)}: the paper's Table 3 on this data` }),
      h("table", { class: "table small", id: "study-table" },
        h("thead", {}, h("tr", {}, ...cols.map(c => h("th", { text: label(c) })))),
        h("tbody", {}, ...study.rows.map(r => h("tr", {}, ...cols.map(c => r[c] == null
          ? h("td", { class: "missing", text: Format.MISSING, title: Format.why(c === "linear_probe" ? "linear_probe_accuracy" : c) })
          : h("td", { text: typeof r[c] === "number" ? num(r[c]) : String(r[c]) })))))),
      h("ul", { id: "study-comparisons", class: "small" }, ...(study.comparisons || []).map(c => h("li", { text: c }))));
  },

  renderVerification(v) {
    // only the figures the export gates on are checked against its tolerance; the turned head's
    // other bins are read between cells and never meant to be exact: shown, not checked
    const entries = Object.entries(v);
    const box = $("#model-verification");
    if (!entries.length) { box.replaceChildren(h("p", { class: "muted", text: "No verification figures." })); return; }
    const tol = typeof v.tolerance === "number" ? v.tolerance : 1e-4;
    box.replaceChildren(h("table", { class: "table small", id: "verification-table" },
      h("tbody", {}, ...entries.map(([k, val]) => {
        const check = typeof val === "number" && EXACT.has(k);
        const note = NOT_EXACT[k];
        return h("tr", { dataset: { figure: k } }, h("th", { text: label(k) }),
          h("td", { class: "mono", text: typeof val === "number" ? (k.includes("_vs_") ? val.toExponential(2) : num(val)) : JSON.stringify(val) }),
          h("td", {}, check ? h("span", { class: val <= tol ? "ok" : "bad", text: val <= tol ? `✓ ≤ ${tol}` : `✗ > ${tol}` })
            : note ? h("span", { class: "muted small", text: note }) : ""));
      }))));
  },

  renderTransfer(transfer) {
    // the transfer set's protocols (docs/transfer.md): reported, never chosen on
    const box = $("#model-transfer");
    if (!transfer || !transfer.available) {
      box.replaceChildren(h("p", { class: "muted", id: "transfer-none",
        text: transfer ? `Not measured: ${transfer.reason}` : "Not measured: this model was evaluated before the transfer set existed." }));
      return;
    }
    const rows = [["as_rendered", "as rendered"], ["far_viewpoints", `far viewpoints (>= ${transfer.far_deg} degrees apart)`],
                  ["colour_shift_varied", "colour shift, varied floors"], ["colour_shift_plain", "colour shift, plain floor"],
                  ["probe", "category probe (accuracy)"]];
    const metric = p => (p === "probe" ? "accuracy" : "recall@1");
    const cell = (method, p) => {
      const r = (transfer[method] || {})[p];
      if (!r || !Format.finite(r[metric(p)])) return h("td", { text: "—", title: "not computed" });
      const iv = (r.intervals || {})[metric(p)];
      return h("td", { text: pct(r[metric(p)]), title: iv ? `95% interval ${pct(iv[0])} to ${pct(iv[1])}` : "" });
    };
    const versus = p => {
      const d = (((transfer.comparisons || {}).random_init || {})[p] || {})[metric(p)];
      if (!d || ![d.diff, d.low, d.high].every(Format.finite)) return h("td", { class: "muted", text: "not computed" });
      const sign = x => (x >= 0 ? "+" : "") + (x * 100).toFixed(1);
      const cls = { beats: "ok", loses: "bad", "inside the noise": "warn" }[d.verdict] || "";
      return h("td", { class: cls, dataset: { verdict: d.verdict },
                       text: `${sign(d.diff)} [${sign(d.low)}, ${sign(d.high)}] ${d.verdict}` });
    };
    const methods = ["ours", "random_init", "colour_histogram", "thumbnail"];
    box.replaceChildren(
      h("table", { class: "table", id: "transfer-table" },
        h("thead", {}, h("tr", {}, h("th", { text: "protocol (R@1)" }), ...methods.map(m => h("th", { text: label(m) })),
                                    h("th", { text: "ours vs random init (points, paired 95%)" }))),
        h("tbody", {}, ...rows.filter(([p]) => transfer.ours && transfer.ours[p]).map(([p, name]) =>
          h("tr", { dataset: { protocol: p } }, h("th", { text: name }), ...methods.map(m => cell(m, p)), versus(p))))),
      h("p", { class: "muted small", text: `${transfer.objects} objects, ${transfer.images} images (${transfer.views_per_object} views each) ` +
        "from outside the simulator; every view a query against all others. Reported, never chosen on (docs/transfer.md)." }));
  },

  renderHeads(metrics) {
    // every figure with its unit and sensible digits; a missing one is "—" with the reason as its title
    const heads = metrics.validation_heads || (metrics.ours || {}).heads || {};
    const entries = [...Object.entries(heads), ...Object.entries(metrics.validation_retrieval || {}).map(([k, v]) => [`validation_${k}`, v])];
    $("#model-heads").replaceChildren(entries.length ? h("table", { class: "table small", id: "heads-table" }, h("tbody", {},
      ...entries.map(([k, v]) => {
        const f = Format.head(k, v);
        return h("tr", { dataset: { figure: k } }, h("th", { text: Format.name(k) }),
          h("td", { class: f.text === Format.MISSING ? "mono missing" : "mono", title: f.title || undefined, text: f.text }));
      })))
      : h("p", { class: "muted", text: "No validation figures." }));
  },

  renderArtifacts(artifacts) {
    const entries = Object.entries(artifacts);
    $("#model-artifacts").replaceChildren(entries.length ? h("table", { class: "table small" }, h("tbody", {},
      ...entries.map(([name, a]) => h("tr", {}, h("th", { text: name }),
        h("td", { class: "mono", title: typeof a === "object" ? a.sha256 : a, text: short(typeof a === "object" ? a.sha256 : a) }),
        h("td", { text: typeof a === "object" ? bytes(a.size) : "" })))))
      : h("p", { class: "muted", text: "No artifacts." }));
  },

  renderProvenance(m) {
    // the dataset, config, seed, threads, code and libraries the weights came from; a model of the
    // same recipe with other weights is a bug, said in red
    const p = m.provenance;
    const box = $("#model-provenance");
    if (!p) { box.replaceChildren(h("p", { class: "muted", text: "Not recorded: a model stored before provenance was." })); return; }
    const rows = [["dataset fingerprint", p.dataset_fingerprint], ["records", p.records], ["seed", p.seed],
      ["threads", p.threads], ["ranks", p.workers], ["config", p.config_sha256, Object.entries(m.config || {})
        .map(([k, v]) => `${k}=${JSON.stringify(v)}`).join(" ")], ["code version", p.code_version], ["torch", p.torch],
      ["ONNX Runtime", p.onnxruntime], ["numpy", p.numpy], ["OpenCV", p.opencv], ["CPU kernels", p.cpu],
      ["recipe", p.recipe], ["weights", p.weights_sha256]];
    const check = m.reproducibility;
    const models = ids => ids.map(id => short(id)).join(", ");
    const said = !check ? null : {
      unique: ["muted", "No other model of this recipe."],
      reproduced: ["ok", `The same weights as ${models(check.same_weights)}, of the same recipe.`],
      differs: ["bad", `Not reproducible: ${models(check.other_weights)}, of the same recipe, have other weights. ` +
                       "Training is a function of its recipe: this is a bug."],
    }[check.status];
    box.replaceChildren(
      h("table", { class: "table small", id: "provenance-table" }, h("tbody", {},
        ...rows.map(([name, value, title]) => h("tr", { dataset: { field: name } }, h("th", { text: name }),
          h("td", { class: "mono", title: title || String(value), text: String(value ?? Format.MISSING) }))))),
      said ? h("p", { class: said[0], id: "model-reproducibility", dataset: { status: check.status }, text: said[1] }) : "");
  },

  async renderRetrieval(promoted) {
    // what /readyz says of retrieval for the served model: ready, its index being built, or how its
    // index job failed and what answers meanwhile (in red)
    const box = $("#model-retrieval");
    box.hidden = !promoted;
    if (!promoted) return;
    const said = await fetch("/readyz").then(r => r.json()).then(r => r.checks.retrieval).catch(() => null);
    box.className = said && said.includes(" failed") ? "error-text small" : "muted small";
    box.textContent = said ? `Retrieval: ${said}` : "";
  },

  async promote(id) {
    const button = $("#model-promote");
    button.disabled = true;
    try {
      const r = await api(`/models/${id}/promote`, { method: "POST" });
      clearError();
      this.selected = id;
      await this.enter(id);
      if (r && r.index_job_id) {
        $("#model-detail-meta").append(" · the retrieval index is being built by job ",
          h("a", { href: `#jobs/${r.index_job_id}`, class: "mono", text: short(r.index_job_id) }));
      }
    } catch (e) {
      showError(e, `Promoting model ${short(id)}`);
    } finally {
      button.disabled = false;
    }
  },
};
pages.models = modelsPage;

// --- try it ----------------------------------------------------------------------------------

pages.try = {
  async enter() {},

  async submit() {
    const file = $("#try-file").files[0];
    if (!file) return;
    const k = Math.max(1, Math.min(100, Number($("#try-k").value) || 8));
    const form = () => { const fd = new FormData(); fd.append("image", file, file.name); return fd; };
    const queryUrl = URL.createObjectURL(file);
    $("#try-query").replaceChildren(h("img", { src: queryUrl, alt: "query image", id: "try-query-img" }));
    $("#try-neighbors").replaceChildren(h("p", { class: "muted", text: "Retrieving…" }));
    $("#try-overlay").replaceChildren(h("p", { class: "muted", text: "Mapping grasps…" }));
    $("#try-best").textContent = "";
    $("#try-top tbody").replaceChildren();
    $("#try-top").hidden = true;
    clearError();
    const [retrieved, overlay, map] = await Promise.allSettled([
      api(`/retrieve?k=${k}`, { method: "POST", form: form() }),
      api("/graspmap?format=png", { method: "POST", form: form(), raw: true }).then(r => r.blob()),
      api("/graspmap", { method: "POST", form: form() }),
    ]);
    const errors = [];
    if (retrieved.status === "fulfilled") {
      const r = retrieved.value;
      $("#try-model").textContent = `model ${short(r.model_id)}`;
      $("#try-neighbors").replaceChildren(...r.neighbors.map((n, i) => h("figure", { class: "thumb", dataset: { score: String(n.score) } },
        blobImg(n.sha256, `neighbour ${i + 1}`),
        h("figcaption", {}, h("b", { text: n.score.toFixed(3) }), ` ${n.object_id || ""}`,
          h("span", { class: "muted mono", text: ` ${short(n.interaction_id)}` })))));
      if (!r.neighbors.length) $("#try-neighbors").append(h("p", { class: "muted", text: "The gallery is empty." }));
    } else {
      $("#try-neighbors").replaceChildren(h("p", { class: "error-text", text: retrieved.reason.message }));
      errors.push(["Retrieving", retrieved.reason]);
    }
    if (overlay.status === "fulfilled") {
      $("#try-overlay").replaceChildren(h("img", { src: URL.createObjectURL(overlay.value), alt: "graspmap overlay", id: "try-overlay-img" }),
        h("p", { class: "muted small", id: "try-overlay-key", text: "Colour: the probability that a grasp at the best angle succeeds " +
          "there (the colour bar's scale, 0 to 1). Hatched grey inside the frame's border: the margin the map does not cover " +
          "(a grasp centred there would need pixels outside the image)." }));
    } else {
      $("#try-overlay").replaceChildren(h("p", { class: "error-text", text: overlay.reason.message }));
      errors.push(["The grasp map overlay", overlay.reason]);
    }
    if (map.status === "fulfilled") {
      const b = map.value.best;
      const px = v => `${Number(v).toFixed(1)} px`;
      $("#try-best").textContent = `Best grasp: u = ${px(b.u)}, v = ${px(b.v)}, θ = ${b.theta_deg}°, p = ${b.p.toFixed(3)}` +
        `  (map ${map.value.shape ? map.value.shape.join("×") : "?"}, stride ${Format.sig(map.value.stride)} px)`;
      $("#try-top").hidden = !(map.value.top || []).length;
      $("#try-top tbody").replaceChildren(...(map.value.top || []).slice(0, 5).map((t, i) =>
        h("tr", {}, h("td", { text: String(i + 1) }), h("td", { text: t.u.toFixed(1) }), h("td", { text: t.v.toFixed(1) }),
          h("td", { text: `${t.theta_deg}°` }), h("td", { text: t.p.toFixed(3) }))));
    } else {
      errors.push(["Mapping grasps", map.reason]);
    }
    if (errors.length) showError(errors[0][1], errors[0][0]);
  },
};

// --- analysis --------------------------------------------------------------------------------

const analysisPage = {
  model: null,
  timer: null,
  jobId: null,

  async enter(arg) {
    const data = await api("/models");
    const select = $("#analysis-model");
    const items = data.items || [];
    select.replaceChildren(...items.map(m => h("option", { value: m.id, text: `${short(m.id)} ${m.name || ""}${m.promoted ? " (promoted)" : ""}` })));
    if (!items.length) {
      $("#analysis-body").replaceChildren(h("p", { class: "muted", text: "No models yet." }));
      return;
    }
    this.model = arg || (items.some(m => m.id === this.model) ? this.model : data.promoted || items[0].id);
    select.value = this.model;
    await this.load();
  },

  leave() { clearTimeout(this.timer); this.timer = null; },

  setStatus(status) {
    const badge = $("#analysis-status");
    badge.textContent = status;
    badge.className = `badge ${status === "ready" ? "succeeded" : status === "running" ? "running" : status === "failed" ? "failed" : "queued"}`;
    badge.dataset.status = status;
  },

  async load() {
    clearTimeout(this.timer);
    const id = this.model;
    const a = await api(`/models/${id}/analysis`);
    if (id !== this.model) return;
    const jobId = a.job_id || this.jobId;
    const job = jobId && a.status !== "ready" ? await api(`/jobs/${jobId}`).catch(() => null) : null;
    if (id !== this.model) return;
    let status = a.status;
    if (status !== "ready" && job && !TERMINAL.has(job.status)) status = "running";
    else if (status !== "ready" && job && job.status === "failed") status = "failed";
    this.setStatus(status);
    const compute = $("#analysis-compute");
    compute.textContent = status === "ready" ? "Compute again" : "Compute analysis";
    compute.disabled = status === "running";
    const jobText = $("#analysis-job");
    const body = $("#analysis-body");
    if (status === "running") {
      jobText.textContent = job ? `job ${short(job.id)}: ${job.status} ${Math.round((job.progress || 0) * 100)}%` : "";
      if (!body.querySelector(".unit")) body.replaceChildren(h("p", { class: "muted", text: "A worker is computing the analysis…" }));
      this.timer = setTimeout(() => this.load().catch(e => showError(e, "Analysis")), 1500);
      return;
    }
    this.jobId = null;
    if (status === "ready") {
      jobText.textContent = a.job_id ? `computed by job ${short(a.job_id)}` : "";
      this.render(a);
    } else if (status === "failed") {
      jobText.textContent = `job ${short(job.id)} failed`;
      body.replaceChildren(h("p", { class: "error-text", text: `The analysis job failed: ${job.error || "no error was recorded"}` }));
    } else {
      jobText.textContent = "";
      body.replaceChildren(h("p", { class: "muted", text: "Not computed for this model yet: press “Compute analysis”." }));
    }
  },

  async compute() {
    const r = await api(`/models/${this.model}/analysis`, { method: "POST" });
    this.jobId = r.job_id;
    clearError();
    this.setStatus("running");
    $("#analysis-job").textContent = `job ${short(r.job_id)}: queued`;
    await this.load();
  },

  render(a) {
    const body = $("#analysis-body");
    const layers = {};
    for (const u of a.units || []) (layers[u.layer] = layers[u.layer] || []).push(u);
    const sections = Object.keys(layers).sort().map(layer => h("div", { class: "card", dataset: { layer } },
      h("h2", { text: `${layer}: top-activating images per unit` }),
      h("div", { class: "units" }, ...layers[layer].map(u => h("div", { class: "unit", dataset: { layer, unit: String(u.unit) } },
        h("h3", {}, `unit ${u.unit}`, h("span", { class: "muted small", text: ` receptive field ${u.receptive_field} px` })),
        h("div", { class: "unit-grid" }, ...(u.top || []).map(t => cropTile(t))))))));
    const neighbors = (a.neighbors || []).map(q => h("div", { class: "nn-row" },
      h("figure", { class: "thumb query" }, blobImg(q.query_sha256, "query"), h("figcaption", { text: "query" })),
      ...(q.neighbors || []).map(n => h("figure", { class: "thumb" }, blobImg(n.sha256, "neighbour"),
        h("figcaption", { text: typeof n.score === "number" ? n.score.toFixed(3) : "" })))));
    body.replaceChildren(...sections,
      h("div", { class: "card", id: "analysis-neighbors" }, h("h2", { text: "conv5 nearest neighbours" }),
        neighbors.length ? h("div", {}, ...neighbors) : h("p", { class: "muted", text: "No neighbour queries stored." })));
  },
};
pages.analysis = analysisPage;

/* A tile: the image region around a unit's receptive field, the field outlined. */
function cropTile(t, size = 96) {
  const canvas = h("canvas", { width: size, height: size, class: "tile", title: `activation ${num(t.activation)}`,
                               dataset: { sha256: t.sha256, box: JSON.stringify(t.box) } });
  const fig = h("figure", { class: "crop" }, canvas, h("figcaption", { class: "mono", text: num(t.activation) }));
  blobUrl(t.sha256).then(loadImage).then(img => {
    const [x0, y0, x1, y1] = t.box;
    const bw = Math.max(1, x1 - x0), bh = Math.max(1, y1 - y0);
    const side = Math.min(Math.max(img.width, img.height), Math.max(bw, bh) * 1.5);
    let sx = (x0 + x1) / 2 - side / 2, sy = (y0 + y1) / 2 - side / 2;
    sx = Math.max(0, Math.min(sx, img.width - side));
    sy = Math.max(0, Math.min(sy, img.height - side));
    const ctx = canvas.getContext("2d");
    ctx.fillStyle = "#111";
    ctx.fillRect(0, 0, size, size);
    const scale = size / side;
    ctx.drawImage(img, sx, sy, side, side, 0, 0, size, size);
    ctx.strokeStyle = "#facc15";
    ctx.lineWidth = 2;
    const rect = [(x0 - sx) * scale + 1, (y0 - sy) * scale + 1, bw * scale - 2, bh * scale - 2];
    ctx.strokeRect(...rect);
    canvas.dataset.rect = JSON.stringify(rect.map(v => Math.round(v)));
    canvas.dataset.drawn = "1";
  }).catch(e => { canvas.classList.add("broken"); canvas.title = e.message; });
  return fig;
}

// --- wiring ----------------------------------------------------------------------------------

document.addEventListener("DOMContentLoaded", () => {
  $("#login-form").addEventListener("submit", async ev => {
    ev.preventDefault();
    const value = $("#key-input").value.trim();
    if (!value) return;
    sessionStorage.setItem(KEY_STORE, value);
    $("#key-input").value = "";
    clearError();
    if (!location.hash || location.hash === "#login") location.hash = "#overview";
    else route();
  });
  $("#sign-out").addEventListener("click", () => {
    sessionStorage.removeItem(KEY_STORE);
    for (const p of blobUrls.values()) p.then(u => URL.revokeObjectURL(u)).catch(() => {});
    blobUrls.clear();
    clearError();
    route();
  });
  $("#error-close").addEventListener("click", clearError);
  $("#train-form").addEventListener("submit", ev => {
    ev.preventDefault();
    jobsPage.submit(ev.target).catch(e => showError(e, "Starting the job"));
  });
  $("#loop-form").addEventListener("submit", ev => {
    ev.preventDefault();
    jobsPage.submitLoop(ev.target).catch(e => showError(e, "Starting the loop"));
  });
  $("#job-detail-cancel").addEventListener("click", () => jobsPage.selected && jobsPage.cancel(jobsPage.selected));
  $("#jobs-refresh").addEventListener("click", () => jobsPage.refresh().catch(e => showError(e, "Refreshing jobs")));
  $("#try-form").addEventListener("submit", ev => {
    ev.preventDefault();
    pages.try.submit().catch(e => showError(e, "Try it"));
  });
  $("#analysis-model").addEventListener("change", ev => {
    analysisPage.model = ev.target.value;
    analysisPage.jobId = null;
    history.replaceState(null, "", `#analysis/${ev.target.value}`);
    analysisPage.load().catch(e => showError(e, "Analysis"));
  });
  $("#analysis-compute").addEventListener("click", () => analysisPage.compute().catch(e => showError(e, "Computing the analysis")));
  window.addEventListener("hashchange", route);
  route();
});
