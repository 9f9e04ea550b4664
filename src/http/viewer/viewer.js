// eapshape viewer: plain JavaScript on top of the documented JSON API
// (/openapi.json). Nothing here is a second API: every figure comes from
// GET /v1/jobs, /v1/jobs/{id}, /v1/jobs/{id}/result and .../plots/*.svg.
// An API key, when the server needs one, is kept in this tab's
// sessionStorage and sent as "Authorization: Bearer KEY".
"use strict";

const KEY = "eapshape-api-key";
// Frames the animation loads at most (a range of the result beyond it).
const MAX_VIEW_FRAMES = 20000;
const PLOTS = ["shapes", "tip", "angles", "rates"];

function $(selector) { return document.querySelector(selector); }

function say(text, error) {
  const box = $("#message");
  box.textContent = text;
  box.classList.toggle("error", !!error);
  box.classList.toggle("hidden", !text);
}

// fetch with the key; an error answer becomes an Error with the API's message.
async function api(path, options = {}) {
  const headers = new Headers(options.headers || {});
  const key = sessionStorage.getItem(KEY);
  if (key) headers.set("Authorization", "Bearer " + key);
  const response = await fetch(path, { ...options, headers });
  if (!response.ok) {
    let message = response.status + " " + response.statusText;
    try { message = (await response.json()).error.message; } catch (_) { /* not JSON */ }
    if (response.status === 401) {
      say("This server needs an API key: enter it above (it is kept in this tab only).", true);
      $("#key").focus();
    }
    const error = new Error(message);
    error.status = response.status;
    throw error;
  }
  return response;
}

function setUpKeyBox() {
  const input = $("#key");
  input.value = sessionStorage.getItem(KEY) || "";
  $("#key-box").addEventListener("submit", (event) => {
    event.preventDefault();
    const key = input.value.trim();
    if (key) sessionStorage.setItem(KEY, key); else sessionStorage.removeItem(KEY);
    location.reload();
  });
}

function percent(progress) {
  return progress.total ? Math.round(100 * progress.done / progress.total) + " %" : "";
}

function isFinal(status) { return ["succeeded", "failed", "cancelled"].includes(status); }

// ---- GET / : recent jobs ----------------------------------------------------

async function jobsPage() {
  const body = $("#jobs tbody");
  async function refresh() {
    const page = await (await api("/v1/jobs?limit=50")).json();
    body.replaceChildren(...page.jobs.map((job) => {
      const row = document.createElement("tr");
      const link = document.createElement("a");
      link.href = "/jobs/" + job.id;
      link.textContent = job.id;
      link.className = "mono";
      const cells = [link, job.status, percent(job.progress), job.kind,
        new Date(job.created_at_ms).toLocaleString()];
      for (const value of cells) {
        const cell = document.createElement("td");
        if (value instanceof Node) cell.append(value); else cell.textContent = value;
        row.append(cell);
      }
      row.children[1].className = "status-" + job.status;
      return row;
    }));
    $("#empty").classList.toggle("hidden", page.jobs.length > 0);
    if (page.jobs.some((job) => !isFinal(job.status))) setTimeout(() => refresh().catch(failed), 2000);
  }
  await refresh();
}

// ---- GET /jobs/{id} : one job, animated --------------------------------------

async function jobPage() {
  const id = decodeURIComponent(location.pathname.split("/").pop());
  $("#job-id").textContent = id;
  let job;
  for (;;) {
    job = await (await api("/v1/jobs/" + encodeURIComponent(id))).json();
    $("#status").textContent = job.status;
    $("#status").className = "status-" + job.status;
    $("#progress").max = job.progress.total || 1;
    $("#progress").value = job.progress.done;
    $("#progress-text").textContent = job.progress.done + " / " + job.progress.total + " frames";
    if (isFinal(job.status)) break;
    await new Promise((resolve) => setTimeout(resolve, 500));
  }
  if (job.status !== "succeeded") {
    const error = $("#job-error");
    error.textContent = job.error || "The job was " + job.status + "; it has no result.";
    error.classList.remove("hidden");
    return;
  }
  const base = "/v1/jobs/" + encodeURIComponent(id);
  const report = await (await api(base + "/result?to=" + MAX_VIEW_FRAMES)).json();
  showFigures(report, job);
  animate(report);
  showPlots(base);
  setUpDownloads(base);
  $("#result").classList.remove("hidden");
}

function figure(value, label) {
  const box = document.createElement("div");
  box.className = "figure";
  const b = document.createElement("b");
  b.textContent = value;
  const span = document.createElement("span");
  span.textContent = label;
  box.append(b, span);
  return box;
}

function showFigures(report, job) {
  const mm = (v) => v.toPrecision(3) + " mm";
  const counts = report.status_counts;
  const items = [
    figure(report.method, "method"),
    figure(report.links + " links", report.length_mm + " mm long"),
    figure(job.progress.total, "frames"),
    figure(mm(report.rms.x), "tip RMS x"),
    figure(mm(report.rms.y), "tip RMS y"),
    figure(mm(report.max_residual_mm), "largest residual"),
    figure(counts.ok + " ok", counts.unreachable + " unreachable, " + counts.outlier + " outliers" +
      (counts.at_max_deflection ? ", " + counts.at_max_deflection + " at the tip-deflection bound" : "")),
  ];
  if (report.noise_mm !== undefined) items.push(figure(mm(report.noise_mm), "tip noise σ (estimated or given)"));
  $("#figures").replaceChildren(...items);
  if (job.progress.total > report.frames.length) {
    const partial = $("#partial");
    partial.textContent = "The animation shows the first " + report.frames.length + " of " +
      job.progress.total + " frames; the pictures below and the downloads cover every frame.";
    partial.classList.remove("hidden");
  }
}

// The shape of frame k over the measured and model tip paths, in mm with y up.
function animate(report) {
  const frames = report.frames;
  const points = (pairs) => pairs.map((p) => p[0] + "," + p[1]).join(" ");
  const all = frames.flatMap((f) => [f.target, f.tip, ...f.joints]);
  const xs = all.map((p) => p[0]), ys = all.map((p) => p[1]);
  let [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  const pad = 0.06 * Math.max(x1 - x0, y1 - y0, 1e-6);
  [x0, x1, y0, y1] = [x0 - pad, x1 + pad, y0 - pad, y1 + pad];
  const view = $("#view");
  view.setAttribute("viewBox", x0 + " " + (-y1) + " " + (x1 - x0) + " " + (y1 - y0));
  $("#flip").setAttribute("transform", "scale(1,-1)");
  $("#measured").setAttribute("points", points(frames.map((f) => f.target)));
  $("#model").setAttribute("points", points(frames.map((f) => f.tip)));
  const dot = $("#tip-dot");
  dot.setAttribute("r", pad / 4);
  const svgNS = "http://www.w3.org/2000/svg";
  const flip = $("#flip");
  // Flagged frames (outliers, unreachable, at the deflection bound) marked
  // at their measured tips.
  for (const f of frames.filter((f) => f.status !== "ok")) {
    const mark = document.createElementNS(svgNS, "circle");
    mark.setAttribute("class", "flag flag-" + f.status);
    mark.setAttribute("cx", f.target[0]);
    mark.setAttribute("cy", f.target[1]);
    mark.setAttribute("r", pad / 5);
    flip.append(mark);
  }
  // The current shape's ±2σ band (track results): a disc per joint.
  const band = document.createElementNS(svgNS, "g");
  band.setAttribute("id", "band");
  flip.insertBefore(band, $("#shape"));
  const slider = $("#slider");
  slider.max = frames.length - 1;
  const shape = $("#shape");
  function show(k) {
    const f = frames[k];
    shape.setAttribute("points", points(f.joints));
    band.replaceChildren(...(f.joints_sd_mm || []).map((sd, j) => {
      const disc = document.createElementNS(svgNS, "circle");
      disc.setAttribute("cx", f.joints[j][0]);
      disc.setAttribute("cy", f.joints[j][1]);
      disc.setAttribute("r", 2 * Math.max(sd[0], sd[1]));
      return disc;
    }));
    shape.dataset.frame = k;
    dot.setAttribute("cx", f.tip[0]);
    dot.setAttribute("cy", f.tip[1]);
    slider.value = k;
    const sd = f.joints_sd_mm ? " · tip ±" + (2 * Math.max(...f.joints_sd_mm[f.joints_sd_mm.length - 1])).toPrecision(2) + " mm (2σ)" : "";
    $("#readout").textContent = "frame " + k + " of " + frames.length + " · t = " + f.t.toFixed(3) +
      " s · residual " + f.residual.toPrecision(3) + " mm · " + f.status + sd;
  }
  slider.addEventListener("input", () => { stop(); show(Number(slider.value)); });
  let timer = null;
  const play = $("#play");
  function stop() { if (timer) { clearInterval(timer); timer = null; play.textContent = "Play"; } }
  play.addEventListener("click", () => {
    if (timer) { stop(); return; }
    let k = Number(slider.value);
    if (k >= frames.length - 1) k = 0;
    // About five seconds for the whole track, whatever its length.
    const step = Math.max(1, Math.ceil(frames.length / 150));
    play.textContent = "Pause";
    timer = setInterval(() => {
      k = Math.min(k + step, frames.length - 1);
      show(k);
      if (k >= frames.length - 1) stop();
    }, 33);
  });
  show(0);
}

// The SVG pictures, fetched with the key (an <img> cannot send one).
function showPlots(base) {
  const holder = $("#plots");
  for (const kind of PLOTS) {
    const item = document.createElement("figure");
    const img = document.createElement("img");
    img.alt = kind + " picture";
    img.dataset.kind = kind;
    const caption = document.createElement("figcaption");
    const link = document.createElement("a");
    link.textContent = kind + ".svg";
    caption.append(link);
    item.append(img, caption);
    holder.append(item);
    api(base + "/plots/" + kind + ".svg")
      .then((r) => r.blob())
      .then((blob) => { const url = URL.createObjectURL(blob); img.src = url; link.href = url; })
      .catch((e) => { caption.textContent = kind + ": " + e.message; });
  }
}

function setUpDownloads(base) {
  const types = { json: "application/json", protobuf: "application/x-protobuf", ndjson: "application/x-ndjson" };
  for (const button of document.querySelectorAll("[data-download]")) {
    const format = button.dataset.download;
    button.addEventListener("click", async () => {
      const r = await api(base + "/result", { headers: { Accept: types[format] } });
      const url = URL.createObjectURL(await r.blob());
      const a = document.createElement("a");
      a.href = url;
      a.download = "result." + (format === "protobuf" ? "pb" : format);
      a.click();
    });
  }
}

// ---- GET /upload : a CSV track in, the job out --------------------------------

function uploadPage() {
  const drop = $("#drop");
  async function submit(file) {
    const params = new URLSearchParams();
    for (const [name, value] of new FormData($("#options"))) if (value) params.set(name, value);
    say("Submitting " + file.name + " …");
    const query = params.toString() ? "?" + params : "";
    const r = await api("/v1/jobs" + query, {
      method: "POST", headers: { "Content-Type": "text/csv" }, body: await file.text(),
    });
    const job = await r.json();
    location.href = "/jobs/" + job.id;
  }
  const take = (files) => { if (files && files[0]) submit(files[0]).catch(failed); };
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => { e.preventDefault(); drop.classList.remove("over"); take(e.dataTransfer.files); });
  $("#file").addEventListener("change", (e) => take(e.target.files));
}

function failed(error) {
  if (error.status !== 401) say(error.message, true);
}

document.addEventListener("DOMContentLoaded", () => {
  setUpKeyBox();
  // The page is known by its address (the pages share their header).
  const path = location.pathname;
  const [page, title] = path === "/upload" ? [uploadPage, "Upload a track"]
    : path.startsWith("/jobs/") ? [jobPage, "Job"] : [jobsPage, "Jobs"];
  document.title = title + " · eapshape";
  const run = page;
  Promise.resolve().then(run).catch(failed);
});
