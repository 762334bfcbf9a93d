// The ofvl dashboard: reads the JSON API and draws storage growth, accuracy per scene and the
// job queue. Plain JS and inline SVG, no libraries, nothing loaded from elsewhere.
//
// Flow: refresh() fetches /v1/storage, /v1/scenes and /v1/jobs every REFRESH_MS and redraws
// the three sections; each unfinished job also gets an EventSource on /v1/jobs/{id}/events
// whose events update that job's row as they come.
//
// Everything from the API enters the page as text (textContent, setAttribute), never as
// markup, so a scene name cannot inject HTML.
"use strict";

const REFRESH_MS = 10_000;
const TOKEN_KEY = "ofvl.token";
const SVG_NS = "http://www.w3.org/2000/svg";
// One color per scene (by its position in the list), the same in the table and the curves.
const PALETTE = ["#4e79a7", "#f28e2b", "#e15759", "#76b7b2", "#59a14f",
                 "#edc948", "#b07aa1", "#ff9da7", "#9c755f", "#bab0ac"];
// The paper's accuracy threshold: a pose within 5 cm and 5 degrees counts as localized.
const THRESHOLD_CM = 5;
const THRESHOLD_DEG = 5;

// ---------------------------------------------------------------------------------------
// Small helpers

const $ = (id) => document.getElementById(id);

/** An element with attributes and children (strings become text): el("td", {class: "num"}, "3.2"). */
function el(tag, attrs = {}, ...children) {
  return build(document.createElement(tag), attrs, children);
}

/** The same for SVG elements, which live in their own namespace. */
function svg(tag, attrs = {}, ...children) {
  return build(document.createElementNS(SVG_NS, tag), attrs, children);
}

function build(node, attrs, children) {
  for (const [name, value] of Object.entries(attrs)) {
    if (value != null) node.setAttribute(name, value);
  }
  node.append(...present(children));
  return node;
}

/** Children without the null, undefined and false ones, so `cond && child` can be passed. */
const present = (children) => children.flat().filter((c) => c != null && c !== false);

/** An empty state: what is missing and what to do about it. */
function empty(what, todo) {
  return el("div", { class: "empty" }, el("strong", {}, what), " ", todo);
}

// ---------------------------------------------------------------------------------------
// Formatting

/** Bytes in binary units: 3932160 -> "3.75 MiB". */
function formatBytes(n) {
  const units = ["B", "KiB", "MiB", "GiB", "TiB"];
  let i = 0;
  while (Math.abs(n) >= 1024 && i < units.length - 1) {
    n /= 1024;
    i += 1;
  }
  return i === 0 ? `${n} B` : `${threeDigits(n)} ${units[i]}`;
}

/** A count in decimal units: 1234567 -> "1.23 M". */
function formatCount(n) {
  const units = ["", " k", " M", " G"];
  let i = 0;
  while (Math.abs(n) >= 1000 && i < units.length - 1) {
    n /= 1000;
    i += 1;
  }
  return i === 0 ? String(n) : `${threeDigits(n)}${units[i]}`;
}

/** An axis label without trailing zeros: "8.00 MiB" -> "8 MiB", "2.50 MiB" -> "2.5 MiB". */
const trimZeros = (label) => label.replace(/\.(\d*?)0+\b/, (_, digits) => (digits ? `.${digits}` : ""));

/** Three significant digits for values in 1..1024. */
function threeDigits(x) {
  return x.toFixed(Math.abs(x) >= 100 ? 0 : Math.abs(x) >= 10 ? 1 : 2);
}

/** `format(x)` for a finite number, else a dash (NaN reaches JSON as null). */
const finite = (x, format) => (Number.isFinite(x) ? format(x) : "–");

/** Meters as centimeters: 0.021 -> "2.1 cm". */
const formatMeters = (m) => finite(m, (x) => `${(100 * x).toFixed(1)} cm`);

/** A share in 0..1 as a percentage: 0.853 -> "85.3%". */
const formatPercent = (share) => `${(100 * share).toFixed(1)}%`;

/** Seconds as "1 h 5 min", "3 min 20 s" or "42 s". */
function formatDuration(seconds) {
  const s = Math.max(0, Math.round(seconds));
  if (s >= 3600) return `${Math.floor(s / 3600)} h ${Math.floor((s % 3600) / 60)} min`;
  if (s >= 60) return `${Math.floor(s / 60)} min ${s % 60} s`;
  return `${s} s`;
}

/** How long ago a millisecond timestamp was: "5 min ago". */
const formatAgo = (ms) => `${formatDuration((Date.now() - ms) / 1000)} ago`;

/** Any JSON value, briefly: numbers to 3 significant digits. */
function formatValue(v) {
  if (typeof v === "number") return Number.isInteger(v) ? String(v) : v.toPrecision(3);
  return typeof v === "string" ? v : JSON.stringify(v);
}

// ---------------------------------------------------------------------------------------
// The API

/** A failed API call: its path, HTTP status (none if the service could not be reached). */
class ApiError extends Error {
  constructor(path, status, message) {
    super(message);
    this.path = path;
    this.status = status;
  }
}

/** GETs a JSON endpoint, with the saved bearer token if there is one. */
async function api(path) {
  const token = localStorage.getItem(TOKEN_KEY);
  let response;
  try {
    response = await fetch(path, { headers: token ? { Authorization: `Bearer ${token}` } : {} });
  } catch (err) {
    throw new ApiError(path, null, `cannot reach the service (${err.message})`);
  }
  if (!response.ok) {
    // The API's errors read {"error": {"code", "message"}}; a proxy's error page may not.
    const body = await response.json().catch(() => null);
    throw new ApiError(path, response.status, body?.error?.message ?? response.statusText);
  }
  return response.json();
}

// ---------------------------------------------------------------------------------------
// Refreshing

let refreshTimer = null;

/**
 * Fetches everything and redraws; on failure keeps what is shown and says what went wrong.
 * `body[data-state]` says how the last refresh went (loading, ready, error); tests wait on it.
 */
async function refresh() {
  try {
    const [storage, scenes, jobs] = await Promise.all([
      api("/v1/storage"),
      api("/v1/scenes"),
      api("/v1/jobs?limit=50"),
    ]);
    showError(null);
    followJobs(jobs);
    $("storage-body").replaceChildren(...present(storageSection(storage)));
    $("accuracy-body").replaceChildren(...present(accuracySection(scenes)));
    $("jobs-body").replaceChildren(...present(jobsSection(jobs)));
    $("updated").textContent = new Date().toLocaleTimeString();
    document.body.dataset.state = "ready";
  } catch (err) {
    showError(err);
    document.body.dataset.state = "error";
  }
  // A job's end also refreshes, so two refreshes may overlap: keep only one timer.
  clearTimeout(refreshTimer);
  refreshTimer = setTimeout(refresh, REFRESH_MS);
}

/** Shows an API failure in the banner at the top, or hides the banner for `null`. */
function showError(err) {
  const banner = $("alert");
  const tokenForm = $("token-form");
  banner.hidden = err == null;
  tokenForm.classList.toggle("needs-token", err?.status === 401);
  if (err == null) return;
  if (err.status === 401) {
    const hasToken = localStorage.getItem(TOKEN_KEY) != null;
    banner.replaceChildren(
      el("strong", {}, "401 Unauthorized: "),
      hasToken
        ? "the service refused the saved bearer token. Enter the right one above."
        : "this service needs a bearer token to read. Enter it above; it is kept in this " +
          "browser only (localStorage) and sent as Authorization: Bearer.",
    );
  } else {
    const status = err.status == null ? "" : ` (HTTP ${err.status})`;
    banner.replaceChildren(el("strong", {}, `GET ${err.path} failed${status}: `), err.message);
  }
}

function initTokenForm() {
  const input = $("token");
  input.value = localStorage.getItem(TOKEN_KEY) ?? "";
  $("token-form").addEventListener("submit", (event) => {
    event.preventDefault();
    const token = input.value.trim();
    if (token) localStorage.setItem(TOKEN_KEY, token);
    else localStorage.removeItem(TOKEN_KEY);
    refresh();
  });
  $("token-clear").addEventListener("click", () => {
    input.value = "";
    localStorage.removeItem(TOKEN_KEY);
    refresh();
  });
}

// ---------------------------------------------------------------------------------------
// Charts: an SVG with a y axis and grid lines; the callers draw into its plot area.

/** The smallest of 1, 2, 2.5, 5 x 10^k that is at least x. */
function niceCeil(x) {
  if (!(x > 0)) return 1;
  const power = 10 ** Math.floor(Math.log10(x));
  return [1, 2, 2.5, 5, 10].map((m) => m * power).find((v) => v >= x * (1 - 1e-9));
}

/** Tick step and axis end for values up to `max`, in about `ticks` steps. */
function axisRange(max, ticks = 4) {
  const step = niceCeil(max / ticks);
  return { step, max: step * Math.max(1, Math.ceil(max / step - 1e-9)) };
}

/** Like axisRange, for bytes: steps are round numbers of one binary unit (2 MiB, not 2.1 MB). */
function byteAxisRange(max) {
  const unit = 1024 ** Math.max(0, Math.min(4, Math.floor(Math.log(max) / Math.log(1024))));
  const { step, max: end } = axisRange(max / unit);
  return { step: step * unit, max: end * unit };
}

/**
 * An SVG chart with its y axis (0..y.max in steps of y.step, labelled by y.format) and an x
 * axis title. Returns the svg, the plot area's pixel bounds and the value-to-pixel y scale.
 */
function chart(id, { width, height, y, xTitle, yTitle }) {
  const left = 72;
  const right = width - 16;
  const top = 16;
  const bottom = height - 48;
  const scaleY = (v) => bottom - (v / y.max) * (bottom - top);
  const root = svg("svg", { id, class: "chart", viewBox: `0 0 ${width} ${height}`, role: "img" });
  for (let v = 0; v <= y.max * (1 + 1e-9); v += y.step) {
    root.append(
      svg("line", { class: "grid", x1: left, x2: right, y1: scaleY(v), y2: scaleY(v) }),
      svg("text", { class: "tick", x: left - 6, y: scaleY(v), "text-anchor": "end",
                    "dominant-baseline": "middle" }, y.format(v)),
    );
  }
  root.append(
    svg("line", { class: "axis", x1: left, x2: left, y1: top, y2: bottom }),
    svg("line", { class: "axis", x1: left, x2: right, y1: bottom, y2: bottom }),
    svg("text", { class: "axis-title", x: (left + right) / 2, y: height - 6,
                  "text-anchor": "middle" }, xTitle),
    svg("text", { class: "axis-title", x: 14, y: (top + bottom) / 2, "text-anchor": "middle",
                  transform: `rotate(-90 14 ${(top + bottom) / 2})` }, yTitle),
  );
  return { root, left, right, top, bottom, scaleY };
}

/** A legend entry: a colored swatch (CSS class or color) and its label. */
function legendItem(swatch, label) {
  const mark = el("span", { class: `swatch ${swatch.class ?? ""}` });
  if (swatch.color) mark.style.background = swatch.color;
  return el("span", { class: "legend-item" }, mark, label);
}

// ---------------------------------------------------------------------------------------
// Storage

function storageSection(report) {
  if (report.base_models.length === 0 && report.growth.length === 0) {
    return [empty("No models stored yet.", "Train a base model (ofvl train-base), then add " +
                  "scenes with POST /v1/scenes; storage grows here scene by scene.")];
  }
  const saved = report.separate_bytes > 0 ? 1 - report.stored_bytes / report.separate_bytes : 0;
  const cards = el("div", { class: "cards" },
    card("stored-total", "Stored", formatBytes(report.stored_bytes),
         `${formatCount(report.stored_params)} parameters, each blob once`),
    card("separate-total", "As separate models", formatBytes(report.separate_bytes),
         `${formatCount(report.separate_params)} parameters, shared + scene per version`),
    card("saved-total", "Saved", report.separate_bytes > 0 ? formatPercent(saved) : "–",
         report.stored_bytes > 0 && report.separate_bytes > 0
           ? `${(report.separate_bytes / report.stored_bytes).toFixed(1)}× smaller than separate`
           : "once scenes are added"),
    card("scene-count", "Scenes", String(report.scenes.length),
         `on ${report.base_models.length} base model${report.base_models.length === 1 ? "" : "s"}`),
  );
  const bases = el("ul", { class: "base-models" }, report.base_models.map((m) =>
    el("li", {}, el("strong", {}, m.name), `: shared blob ${formatBytes(m.bytes)}, `,
       `${formatCount(m.params)} parameters, used by ${m.scenes} scene${m.scenes === 1 ? "" : "s"}`)));
  return [cards, storageChart(report.growth), bases];
}

function card(id, label, value, note) {
  return el("div", { id, class: "card" },
    el("div", { class: "card-label" }, label),
    el("div", { class: "card-value" }, value),
    el("div", { class: "card-note" }, note));
}

/** What a ledger event did, as a short x-axis label. */
function eventLabel(entry) {
  const version = entry.version > 1 ? ` v${entry.version}` : "";
  switch (entry.event) {
    case "shared_blob_added": return "base";
    case "shared_blob_removed": return "− base";
    case "scene_version_added": return `${entry.scene_name}${version}`;
    default: return `− ${entry.scene_name}${version}`;
  }
}

/**
 * Stacked bars, one per storage event (base model stored, scene added, ...): the shared
 * blobs stored so far at the bottom, the scene blobs stored so far on top; together they are
 * the bytes really stored. The dashed line is the separate-models total after each event.
 */
function storageChart(growth) {
  let shared = 0;
  let scenes = 0;
  const steps = growth.map((entry) => {
    if (entry.event.startsWith("shared_blob")) shared += entry.stored_delta;
    else scenes += entry.stored_delta;
    return { entry, shared, scenes, separate: entry.separate_bytes };
  });
  const highest = Math.max(1, ...steps.map((s) => Math.max(s.shared + s.scenes, s.separate)));
  const c = chart("storage-chart", {
    width: 900, height: 300, y: { ...byteAxisRange(highest), format: (v) => trimZeros(formatBytes(v)) },
    xTitle: "storage events, oldest first (each added scene or version)", yTitle: "bytes",
  });
  const band = (c.right - c.left) / Math.max(1, steps.length);
  const barWidth = Math.min(56, band * 0.7);
  const center = (i) => c.left + band * (i + 0.5);
  // Label at most one bar per 64 pixels, so names do not overlap.
  const labelEvery = Math.ceil(64 / band);
  steps.forEach((s, i) => {
    const x = center(i) - barWidth / 2;
    const label = eventLabel(s.entry);
    const bar = (series, from, to, what) => svg("rect", {
      class: `bar-${series}`, "data-series": series, "data-step": i, x, width: barWidth,
      y: c.scaleY(to), height: Math.max(0, c.scaleY(from) - c.scaleY(to)),
    }, svg("title", {}, `${label}: ${what} ${formatBytes(to - from)}`));
    c.root.append(
      bar("shared", 0, s.shared, "shared blobs"),
      bar("scene", s.shared, s.shared + s.scenes, "scene blobs"),
    );
    if (i % labelEvery === 0) {
      c.root.append(svg("text", { class: "tick", x: center(i), y: c.bottom + 16,
                                  "text-anchor": "middle" }, label.slice(0, 14)));
    }
  });
  const points = steps.map((s, i) => `${center(i)},${c.scaleY(s.separate)}`).join(" ");
  c.root.append(svg("polyline", { class: "line-separate", "data-series": "separate", points }));
  steps.forEach((s, i) => c.root.append(svg("circle", {
    class: "dot-separate", cx: center(i), cy: c.scaleY(s.separate), r: 3.5,
  }, svg("title", {}, `${eventLabel(s.entry)}: separate models ${formatBytes(s.separate)}`))));
  const legend = el("div", { class: "legend" },
    legendItem({ class: "bar-shared" }, "shared blobs (stored once)"),
    legendItem({ class: "bar-scene" }, "scene blobs"),
    legendItem({ class: "line-separate" }, "one separate model per scene"));
  return el("figure", {}, c.root, legend);
}

// ---------------------------------------------------------------------------------------
// Accuracy

function accuracySection(scenes) {
  if (scenes.length === 0) {
    return [empty("No scenes yet:", "add one with POST /v1/scenes (or ofvl add-scene); its " +
                  "fine-tune job shows under Jobs and its evaluation here.")];
  }
  const colored = scenes.map((scene, i) => ({ scene, color: PALETTE[i % PALETTE.length] }));
  const head = el("tr", {}, ["", "Scene", "Version", "Status", "Median translation",
    "Median rotation", "Within 5 cm, 5°", "Frames"].map((title) => el("th", {}, title)));
  const table = el("table", { id: "accuracy-table" }, el("thead", {}, head),
                   el("tbody", {}, colored.map(sceneRow)));
  return [table, ...errorCurves(colored)];
}

function sceneRow({ scene, color }) {
  const swatch = el("span", { class: "swatch" });
  swatch.style.background = color;
  const ev = scene.current?.evaluation;
  const version = `v${scene.current_version}` +
    (scene.latest_version > scene.current_version ? ` (latest v${scene.latest_version})` : "");
  const share = el("td", { class: "num within", "data-value": ev?.within_5cm_5deg },
                   finite(ev?.within_5cm_5deg, formatPercent));
  return el("tr", { "data-scene": scene.name },
    el("td", {}, swatch),
    el("td", {}, el("strong", {}, scene.name)),
    el("td", {}, version),
    el("td", {}, el("span", { class: `badge state-${scene.status}` }, scene.status)),
    el("td", { class: "num" }, formatMeters(ev?.median_translation_m)),
    el("td", { class: "num" }, finite(ev?.median_rotation_deg, (deg) => `${deg.toFixed(2)}°`)),
    share,
    el("td", { class: "num" }, ev ? frameCount(ev) : "–"));
}

/** "25", or "25 (24 localized)" when the evaluation says some frames got no pose. */
function frameCount(ev) {
  const localized = ev.extra?.localized;
  return typeof localized === "number" && localized < ev.frames
    ? `${ev.frames} (${localized} localized)` : String(ev.frames);
}

/**
 * Per-frame errors of a scene's evaluation, sorted, or null if it recorded none. A frame
 * that got no pose has error null; it counts as never within any error (Infinity).
 */
function frameErrors(scene, key, scale) {
  const values = scene.current?.evaluation?.extra?.[key];
  if (!Array.isArray(values) || values.length === 0) return null;
  return values.map((v) => (typeof v === "number" ? v * scale : Infinity))
    .sort((a, b) => a - b);
}

/** The two cumulative error plots of the paper: share of frames with error <= x. */
function errorCurves(colored) {
  const series = colored.map(({ scene, color }) => ({
    scene, color,
    translation: frameErrors(scene, "translation_errors_m", 100),
    rotation: frameErrors(scene, "rotation_errors_deg", 1),
  }));
  const withErrors = series.filter((s) => s.translation || s.rotation);
  if (withErrors.length === 0) {
    return [empty("No per-frame errors recorded.", "Cumulative error curves appear when an " +
                  "evaluation's extra holds translation_errors_m and rotation_errors_deg.")];
  }
  const missing = series.filter((s) => !(s.translation || s.rotation)).map((s) => s.scene.name);
  return [
    el("div", { class: "curves" },
      curve("translation-curve", withErrors, "translation", " cm", THRESHOLD_CM,
            "translation error (cm)"),
      curve("rotation-curve", withErrors, "rotation", "°", THRESHOLD_DEG,
            "rotation error (degrees)")),
    missing.length > 0 &&
      el("p", { class: "note" }, `No per-frame errors recorded for ${missing.join(", ")}.`),
  ];
}

/**
 * One cumulative plot: for each scene a step line through (e_i, i/n) over its sorted errors.
 * The x axis ends where 95% of the worst scene's frames are in (at least twice the
 * threshold), so one far outlier does not squash the rest; lines leave at the right edge.
 */
function curve(id, series, key, unit, threshold, xTitle) {
  const p95 = (errors) => {
    const localized = errors.filter(Number.isFinite);
    return localized[Math.floor(0.95 * (localized.length - 1))] ?? 0;
  };
  const drawn = series.filter((s) => s[key]);
  const xRange = axisRange(Math.max(2 * threshold, ...drawn.map((s) => p95(s[key]))), 5);
  const c = chart(id, {
    width: 440, height: 280, xTitle, yTitle: "share of frames",
    y: { max: 1, step: 0.25, format: (v) => `${Math.round(100 * v)}%` },
  });
  const scaleX = (v) => c.left + (v / xRange.max) * (c.right - c.left);
  for (let v = 0; v <= xRange.max * (1 + 1e-9); v += xRange.step) {
    c.root.append(svg("text", { class: "tick", x: scaleX(v), y: c.bottom + 16,
                                "text-anchor": "middle" }, formatValue(Number(v.toFixed(6)))));
  }
  c.root.append(
    svg("line", { class: "threshold", x1: scaleX(threshold), x2: scaleX(threshold),
                  y1: c.top, y2: c.bottom }),
    svg("text", { class: "threshold-label", x: scaleX(threshold) + 4, y: c.bottom - 6 },
        `${threshold}${unit}`),
  );
  for (const s of drawn) {
    const errors = s[key];
    let d = `M${scaleX(0)},${c.scaleY(0)}`;
    let share = 0;
    for (const [i, e] of errors.entries()) {
      if (e > xRange.max) break;
      share = (i + 1) / errors.length;
      d += ` H${scaleX(e)} V${c.scaleY(share)}`;
    }
    d += ` H${scaleX(xRange.max)}`;
    const localized = errors.filter(Number.isFinite).length;
    c.root.append(svg("path", {
      class: "curve", d, stroke: s.color, "data-scene": s.scene.name,
      "data-frames": errors.length, "data-localized": localized,
    }, svg("title", {}, `${s.scene.name}: ${localized} of ${errors.length} frames localized`)));
  }
  const legend = el("div", { class: "legend" },
    drawn.map((s) => legendItem({ color: s.color }, s.scene.name)));
  return el("figure", {}, c.root, legend);
}

// ---------------------------------------------------------------------------------------
// Jobs

const isFinished = (state) => ["succeeded", "failed", "cancelled"].includes(state);

function jobsSection(jobs) {
  if (jobs.length === 0) {
    return [empty("No jobs yet.", "Adding a scene (POST /v1/scenes) queues its fine-tune " +
                  "job; a worker (ofvl worker) runs it and its progress shows here live.")];
  }
  const head = el("tr", {}, ["Job", "State", "Progress", "Details", "Attempts", "Created"]
    .map((title) => el("th", {}, title)));
  const table = el("table", { id: "jobs-table" }, el("thead", {}, head),
                   el("tbody", {}, jobs.map(jobRow)));
  const refused = [...liveStreams.values()].some((stream) => stream === null);
  return [table, refused && el("p", { class: "note" }, "Live updates were refused for some " +
    "jobs (reads may need a token, which EventSource cannot send); the list still refreshes " +
    `every ${REFRESH_MS / 1000} s.`)];
}

/** How far a job is, in 0..1, from its opaque progress JSON; null if it does not say. */
function jobFraction(job) {
  if (job.state === "succeeded") return 1;
  const p = job.progress ?? {};
  if (typeof p.step === "number" && typeof p.max_steps === "number" && p.max_steps > 0) {
    return Math.min(1, p.step / p.max_steps);
  }
  return typeof p.fraction === "number" ? Math.min(1, p.fraction) : null;
}

// Progress fields the worker reports (server/src/jobs.rs) that read better with a label and a
// unit, in the order they are shown; other fields follow under their own names.
const PROGRESS_FIELDS = {
  phase: ["", String],
  views: ["features of", (n, progress) => `${n} / ${progress.max_views} views`],
  evaluated: ["evaluated", (n, progress) => `${n} / ${progress.frames} frames`],
  loss: ["loss", formatValue],
  cell_error_m: ["cell error", formatMeters],
  heldout_error_m: ["held-out error", formatMeters],
  elapsed_s: ["elapsed", formatDuration],
  eta_s: ["ETA", formatDuration],
};
// Fields shown by the bar (or, for frames and views, with `evaluated` and `views`).
const PROGRESS_HIDDEN = ["step", "max_steps", "fraction", "frames", "max_views"];

/** "training · loss 0.0312 · held-out error 4.7 cm · ETA 1 min 35 s" from a progress report. */
function progressDetails(progress) {
  const known = Object.keys(PROGRESS_FIELDS);
  const rank = (name) => (known.includes(name) ? known.indexOf(name) : known.length);
  return Object.entries(progress)
    .filter(([name, value]) => value != null && !PROGRESS_HIDDEN.includes(name))
    .sort(([a], [b]) => rank(a) - rank(b))
    .map(([name, value]) => {
      const [label, format] = PROGRESS_FIELDS[name] ?? [name.replaceAll("_", " "), formatValue];
      return [label, format(value, progress)].filter(Boolean).join(" ");
    });
}

/** A job's table row. */
function jobRow(job) {
  const progress = job.progress ?? {};
  const live = liveStreams.get(job.id) != null;
  const fraction = jobFraction(job);
  const bar = el("div", { class: "progress", "data-progress": fraction ?? "" },
                 el("div", { class: "progress-fill" }));
  bar.firstChild.style.width = `${100 * (fraction ?? 0)}%`;
  const steps = typeof progress.step === "number" && typeof progress.max_steps === "number"
    ? `${progress.step} / ${progress.max_steps} steps` : null;
  const progressText = fraction != null
    ? [steps, formatPercent(fraction)].filter(Boolean).join(" · ")
    : job.state === "queued" ? "waiting for a worker" : "–";
  const details = progressDetails(progress);
  if (job.error) details.push(`error: ${job.error}`);
  // What the job is about: the payload's plain fields (e.g. the scene's name).
  const about = Object.entries(job.payload ?? {})
    .filter(([, value]) => typeof value !== "object")
    .map(([name, value]) => `${name} ${value}`);
  // The id's end: ids are time-ordered, so their starts look alike.
  const shortId = `…${job.id.slice(-8)}`;
  return el("tr", { id: `job-${job.id}`, "data-job": job.id, "data-state": job.state,
                    "data-live": live ? "true" : null },
    el("td", { class: "nowrap" }, el("strong", {}, job.kind),
       el("div", { class: "job-about" }, ...about.map((a) => `${a} · `),
          el("span", { class: "mono", title: job.id }, shortId))),
    el("td", { class: "nowrap" }, el("span", { class: `badge state-${job.state}` }, job.state),
       live && el("span", { class: "live", title: "follows the job's event stream" }, "live")),
    el("td", { class: "progress-cell" }, bar, el("div", { class: "progress-text" }, progressText)),
    el("td", { class: job.error ? "details error" : "details" }, details.join(" · ") || "–"),
    el("td", { class: "num" }, `${job.attempts} / ${job.max_attempts}`),
    el("td", { title: new Date(job.created_at).toLocaleString() }, formatAgo(job.created_at)));
}

// The event stream of each unfinished job, by job id; null once the server refused one.
// Rows of jobs with a stream show a "live" mark.
const liveStreams = new Map();

/** Opens an event stream for each unfinished job that has none yet. */
function followJobs(jobs) {
  for (const job of jobs) {
    if (isFinished(job.state) || liveStreams.has(job.id)) continue;
    const source = new EventSource(`/v1/jobs/${encodeURIComponent(job.id)}/events`);
    source.addEventListener("progress", (event) => updateJobRow(JSON.parse(event.data)));
    source.addEventListener("done", (event) => {
      source.close();
      liveStreams.delete(job.id);
      updateJobRow(JSON.parse(event.data));
      refresh(); // A finished job may have added a scene version: redraw everything.
    });
    source.addEventListener("error", () => {
      // EventSource reconnects by itself after a dropped connection; it gives up (CLOSED)
      // only when the server answers with an error, e.g. 401. Then the periodic refresh
      // is all there is for this job.
      if (source.readyState === EventSource.CLOSED) liveStreams.set(job.id, null);
    });
    liveStreams.set(job.id, source);
  }
}

/** Redraws one job's row from the job JSON an event carried. */
function updateJobRow(job) {
  $(`job-${job.id}`)?.replaceWith(jobRow(job));
}

initTokenForm();
refresh();
