// lowfc dashboard: watches the loop through the SSE stream and GET /status, steers it through REST.
// Plain canvas drawing, no library, nothing fetched from outside the control plane.
"use strict";

const SPAN_MS = 600_000;        // the time plots: the last 10 minutes (GET /telemetry/history on load)
const MIN_DT_MS = 100;          // at most a point every 0.1 s, as the service keeps them
const hist = { t: [], residual: [], latency: [], estimates: [] };  // t: the service's clock, ms
const view = { status: null, lastCounts: null, frames: 0, telemetry: 0, streamOpen: false };
const $ = (id) => document.getElementById(id);

// ---------------------------------------------------------------- colour maps
function lerpStops(stops, x) {
  x = Math.min(1, Math.max(0, x));
  for (let i = 1; i < stops.length; i++) {
    if (x <= stops[i][0]) {
      const [x0, c0] = stops[i - 1], [x1, c1] = stops[i];
      const f = (x - x0) / (x1 - x0 || 1);
      return c0.map((v, k) => Math.round(v + f * (c1[k] - v)));
    }
  }
  return stops[stops.length - 1][1];
}
const INFERNO = [[0, [0, 0, 4]], [0.25, [87, 16, 110]], [0.5, [188, 55, 84]], [0.75, [249, 142, 9]], [1, [252, 255, 164]]];
const DIVERGING = [[0, [49, 54, 149]], [0.5, [240, 240, 240]], [1, [165, 0, 38]]];
const LUT = Array.from({ length: 256 }, (_, i) => lerpStops(INFERNO, i / 255));

// ---------------------------------------------------------------- drawing
function clear(ctx, w, h) { ctx.fillStyle = "#0b0f13"; ctx.fillRect(0, 0, w, h); }

// A plot canvas draws at the width it is shown at (crisp lines and text at any window size).
function fit(cv) {
  const w = Math.round(cv.clientWidth);
  if (w > 0 && cv.width !== w) cv.width = w;
  return cv;
}

function drawFrame(doc) {
  const [ny, nx] = doc.shape;
  const bytes = Uint8Array.from(atob(doc.data), (c) => c.charCodeAt(0));
  if (bytes.length !== ny * nx) return;
  const off = document.createElement("canvas");
  off.width = nx; off.height = ny;
  const octx = off.getContext("2d");
  const img = octx.createImageData(nx, ny);
  for (let i = 0; i < bytes.length; i++) {
    const c = LUT[bytes[i]];
    img.data[4 * i] = c[0]; img.data[4 * i + 1] = c[1]; img.data[4 * i + 2] = c[2]; img.data[4 * i + 3] = 255;
  }
  octx.putImageData(img, 0, 0);
  const cv = $("frame"), ctx = cv.getContext("2d");
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(off, 0, 0, cv.width, cv.height);
  drawColorbar(doc.log10_min, doc.log10_max);
  $("frame-id").textContent = `frame ${doc.frame_id}`;
  $("frame-units").textContent = doc.units;
  view.frames += 1;
  document.body.dataset.frames = String(view.frames);
}

function drawColorbar(lo, hi) {
  const cv = $("colorbar"), ctx = cv.getContext("2d");
  clear(ctx, cv.width, cv.height);
  const h = cv.height - 20;
  for (let y = 0; y < h; y++) {
    const c = LUT[Math.round(255 * (1 - y / (h - 1)))];
    ctx.fillStyle = `rgb(${c[0]},${c[1]},${c[2]})`;
    ctx.fillRect(0, y + 10, 16, 1);
  }
  ctx.fillStyle = "#d8dee6"; ctx.font = "11px sans-serif";
  for (let k = 0; k <= 4; k++) {
    const v = hi - (k / 4) * (hi - lo);
    ctx.fillText(v.toFixed(1), 20, 14 + (k / 4) * (h - 4));
  }
}

// x of a time (ms, the service's clock) on a plot of width w: the newest point at the right edge, the
// window as long as the history (at least a minute, at most SPAN_MS)
function timeAxis(w) {
  const n = hist.t.length, end = n ? hist.t[n - 1] : 0;
  const span = Math.min(SPAN_MS, Math.max(60_000, n ? end - hist.t[0] : 0));
  return { x: (t) => w - ((end - t) / span) * w, span };
}

function drawTimeTicks(ctx, w, h, axis) {
  const steps = [10e3, 30e3, 60e3, 120e3, 300e3];
  const step = steps.find((s) => axis.span / s <= 6) || 600e3;
  ctx.fillStyle = "#8a96a3"; ctx.strokeStyle = "#2a3440"; ctx.font = "10px sans-serif";
  for (let dt = 0; dt <= axis.span; dt += step) {
    const x = w - (dt / axis.span) * w;
    ctx.beginPath(); ctx.moveTo(x, 0); ctx.lineTo(x, h - 12); ctx.stroke();
    const label = dt === 0 ? "now" : (dt < 60e3 ? `-${dt / 1e3} s` : `-${dt / 60e3} min`);
    if (x > 60) ctx.fillText(label, Math.min(x - 12, w - 24), h - 2);
  }
}

function drawLines(id, series, { log = false, colors = ["#5fb3ff", "#ffb35f"], floor = null } = {}) {
  const cv = fit($(id)), ctx = cv.getContext("2d"), w = cv.width, h = cv.height;
  clear(ctx, w, h);
  const axis = timeAxis(w);
  drawTimeTicks(ctx, w, h, axis);
  const vals = series.flat().filter((v) => Number.isFinite(v) && (!log || v > 0));
  if (!vals.length) return;
  let lo = Math.min(...vals), hi = Math.max(...vals);
  if (log) { lo = Math.log10(lo); hi = Math.log10(hi); }
  if (hi - lo < 1e-9) { hi += 0.5; lo -= 0.5; }
  const Y = (v) => h - 14 - ((log ? Math.log10(v) : v) - lo) / (hi - lo) * (h - 24);
  if (floor !== null) {
    ctx.strokeStyle = "#444"; ctx.setLineDash([4, 4]); ctx.beginPath();
    ctx.moveTo(0, Y(floor)); ctx.lineTo(w, Y(floor)); ctx.stroke(); ctx.setLineDash([]);
  }
  series.forEach((s, k) => {
    ctx.strokeStyle = colors[k % colors.length]; ctx.beginPath();
    let pen = false;  // a gap (no estimate: open loop, a refusal) breaks the line
    s.forEach((v, i) => {
      if (!Number.isFinite(v) || (log && v <= 0)) { pen = false; return; }
      const x = axis.x(hist.t[i]);
      pen ? ctx.lineTo(x, Y(v)) : ctx.moveTo(x, Y(v));
      pen = true;
    });
    ctx.stroke();
  });
  ctx.fillStyle = "#8a96a3"; ctx.font = "11px sans-serif";
  const fmt = (v) => (log ? Math.pow(10, v) : v).toPrecision(3);
  ctx.fillText(fmt(hi), 4, 12); ctx.fillText(fmt(lo), 4, h - 2);
}

function drawModes() {
  const cv = fit($("modes")), ctx = cv.getContext("2d"), w = cv.width, h = cv.height;
  clear(ctx, w, h);
  const est = hist.estimates, last = est.filter((e) => e).pop();
  if (!last) return;
  const m = last.length, axis = timeAxis(w);
  let amax = 1e-6;
  est.forEach((e) => e && e.forEach((v) => { amax = Math.max(amax, Math.abs(v)); }));
  const rh = (h - 24) / m;
  est.forEach((e, i) => {
    if (!e || e.length !== m) return;
    const x0 = axis.x(hist.t[i]), x1 = i + 1 < est.length ? axis.x(hist.t[i + 1]) : w;
    e.forEach((v, k) => {
      const c = lerpStops(DIVERGING, 0.5 + 0.5 * v / amax);
      ctx.fillStyle = `rgb(${c[0]},${c[1]},${c[2]})`;
      ctx.fillRect(x0, k * rh, Math.max(1, Math.ceil(x1 - x0)), Math.ceil(rh));
    });
  });
  drawTimeTicks(ctx, w, h, axis);
  ctx.fillStyle = "#8a96a3"; ctx.font = "11px sans-serif";
  ctx.fillText(`colour: -${amax.toPrecision(2)} .. +${amax.toPrecision(2)} rad; rows: modes`, 4, h - 14);
}

// the number of the first mode: its Noll index in Zernike modes, 1 in another basis
function firstModeNumber(st) {
  const m = st && st.modes;
  if (!m) return 2;
  return m.basis === "zernike-noll" ? (m.first_noll || 2) : 1;
}

function drawCommand(cmd) {
  const cv = fit($("command")), ctx = cv.getContext("2d"), w = cv.width, h = cv.height;
  clear(ctx, w, h);
  if (!cmd || !cmd.length) return;
  const amax = Math.max(1e-6, ...cmd.map(Math.abs)), mid = (h - 14) / 2, bw = w / cmd.length;
  const first = firstModeNumber(view.status);
  ctx.font = "10px sans-serif";
  cmd.forEach((v, k) => {
    const bh = (v / amax) * (mid - 4);
    ctx.fillStyle = v >= 0 ? "#ffb35f" : "#5fb3ff";
    ctx.fillRect(k * bw + 2, mid - Math.max(bh, 0), bw - 4, Math.abs(bh));
    ctx.fillStyle = "#8a96a3"; ctx.fillText(String(first + k), k * bw + 3, h - 2);
  });
  ctx.fillStyle = "#8a96a3"; ctx.fillText(`full scale ${amax.toPrecision(2)} rad`, w - 110, 10);
}

// ---------------------------------------------------------------- data
function onTelemetry(doc) {
  view.telemetry += 1;
  document.body.dataset.telemetry = String(view.telemetry);
  if (doc.residual_rms_rad != null) $("v-residual").textContent = `${doc.residual_rms_rad.toFixed(3)} rad rms`;
  if (doc.command_rad) drawCommand(doc.command_rad);
  if (record(doc)) drawTimePlots();
}

// one point of the time plots (a telemetry document or a point of the history); false: too soon after the last
function record(p) {
  if (p.t_ns == null) return false;
  const t = p.t_ns / 1e6, n = hist.t.length;
  if (n && t - hist.t[n - 1] < MIN_DT_MS) return false;
  hist.t.push(t);
  hist.residual.push(p.residual_rms_rad != null ? p.residual_rms_rad : NaN);
  hist.latency.push(p.latency_ms != null ? p.latency_ms : NaN);
  hist.estimates.push(p.residual_rms_rad != null && p.estimate_rad ? p.estimate_rad : null);
  while (hist.t.length && hist.t[0] < t - SPAN_MS) Object.values(hist).forEach((a) => a.shift());
  return true;
}

function drawTimePlots() {
  drawLines("residual", [hist.residual], { log: true, floor: 0.1 });
  drawLines("latency", [hist.latency]);
  drawModes();
}

async function loadHistory() {
  try {
    const r = await fetch("/telemetry/history", { cache: "no-store" });
    if (!r.ok) return;
    const { points } = await r.json();
    // the history comes before what the stream brought meanwhile: merge by time
    const live = hist.t.map((t, i) => ({ t_ns: t * 1e6, residual_rms_rad: hist.residual[i], latency_ms: hist.latency[i],
                                        estimate_rad: hist.estimates[i] }));
    Object.values(hist).forEach((a) => { a.length = 0; });
    [...points, ...live].sort((a, b) => a.t_ns - b.t_ns).forEach(record);
    document.body.dataset.history = String(points.length);
    drawTimePlots();
  } catch (e) { /* the status poll reports the connection */ }
}

function logEvent(doc, bad = false) {
  const li = document.createElement("li");
  const t = doc.t_ns ? new Date(doc.t_ns / 1e6).toLocaleTimeString() : new Date().toLocaleTimeString();
  li.textContent = `${t} ${doc.kind || ""}: ${doc.message || ""}`;
  if (bad || /error|interlock|reject|refused/.test(doc.kind || "")) li.className = "bad";
  const ol = $("events");
  ol.prepend(li);
  while (ol.children.length > 200) ol.removeChild(ol.lastChild);
}

function showStatus(st) {
  view.status = st;
  $("instrument").textContent = `${st.instrument} · ${st.preset} · ${st.frame_shape.join("x")} px · ${st.modes.count} modes`;
  $("first-noll").textContent = st.modes.basis === "zernike-noll" ? `Noll from ${st.modes.first_noll}`
                                                                  : `${st.modes.basis} modes from 1`;
  $("state").textContent = st.state; $("state").dataset.state = st.state;
  $("v-state").textContent = st.state;
  const b = st.building;
  $("v-algorithm").textContent = st.algorithm + (b ? ` (${b.state} ${b.algorithm}, ${b.elapsed_s.toFixed(0)} s)` : "");
  $("v-algorithm").title = b ? b.message : "";
  const opened = st.last_opened;
  $("v-opened").textContent = opened ? `${opened.reason}: ${opened.message}` : "never";
  $("v-model").textContent = st.model || "none";
  $("v-gains").textContent = `${st.gain} / ${st.leak}`;
  // the controls show what the service runs, except a field the operator is editing
  const n = st.frames_per_estimate || 1;
  $("v-averaging").textContent = n > 1 ? `${n} (${st.frames_averaging || 0} averaged)` : "1";
  for (const [id, value] of [["gain", st.gain], ["leak", st.leak], ["frames-per-estimate", n]]) live($(id), String(value));
  if (st.model) live($("model"), st.model);
  $("v-counts").textContent = `${st.frames_in} / ${st.commands_out}`;
  const cam = st.camera || {};
  $("v-camera").textContent = cam.state ? `${cam.state}${cam.frame_age_s != null ? ` · last frame ${cam.frame_age_s.toFixed(1)} s ago` : ""}` : "-";
  $("v-camera").className = cam.state === "stalled" ? "bad" : "";
  $("v-dropped").textContent = String(st.dropped);
  const rej = Object.entries(st.rejected || {});
  $("v-rejected").textContent = rej.length ? rej.map(([k, v]) => `${k} ${v}`).join(", ") : "0";
  const lat = st.latency || {};
  $("v-latency").textContent = lat.p50_ms != null ? `${lat.p50_ms.toFixed(2)} / ${lat.p99_ms.toFixed(2)} ms` : "-";
  const now = performance.now();
  if (view.lastCounts) {
    const dt = (now - view.lastCounts.t) / 1000;
    if (dt > 0.2) $("v-rate").textContent = `${((st.frames_in - view.lastCounts.n) / dt).toFixed(1)} frames/s`;
  }
  view.lastCounts = { t: now, n: st.frames_in };
  const sel = $("algorithm");
  const algs = (st.algorithms || []).join(",");
  if (sel.dataset.algs !== algs) {
    sel.innerHTML = "";
    (st.algorithms || []).forEach((a) => { const o = document.createElement("option"); o.value = o.textContent = a; sel.append(o); });
    sel.dataset.algs = algs;
  }
  if (document.activeElement !== sel) sel.value = st.algorithm;
  document.body.dataset.state = st.state;
}

function live(el, value) {
  if (document.activeElement !== el && el.dataset.edited !== "true") el.value = value;
}

function setConnected(ok, why) {
  const c = $("conn");
  c.dataset.ok = String(ok);
  c.textContent = ok ? "live" : (why || "disconnected: retrying");
}

async function pollStatus() {
  try {
    const r = await fetch("/status", { cache: "no-store" });
    if (!r.ok) throw new Error(`status ${r.status}`);
    showStatus(await r.json());
    setConnected(view.streamOpen);
  } catch (e) {
    setConnected(false);
  }
}

async function loadModels() {
  try {
    const r = await fetch("/models", { cache: "no-store" });
    if (!r.ok) return;
    const { models } = await r.json();
    const sel = $("model"), names = models.filter((m) => !m.error).map((m) => m.name);
    if (sel.dataset.names === names.join(",")) return;
    sel.innerHTML = "";
    names.forEach((n) => { const o = document.createElement("option"); o.value = o.textContent = n; sel.append(o); });
    sel.dataset.names = names.join(",");
  } catch (e) { /* the status poll reports the connection */ }
}

let source = null;
function connect() {
  if (source) source.close();
  source = new EventSource("/telemetry/stream");
  source.addEventListener("open", () => { view.streamOpen = true; setConnected(true); });
  source.addEventListener("status", (e) => showStatus(JSON.parse(e.data)));
  source.addEventListener("telemetry", (e) => onTelemetry(JSON.parse(e.data)));
  source.addEventListener("frame", (e) => drawFrame(JSON.parse(e.data)));
  source.addEventListener("event", (e) => logEvent(JSON.parse(e.data)));
  source.addEventListener("error", () => {
    view.streamOpen = false;
    setConnected(false);
    if (source.readyState === EventSource.CLOSED) setTimeout(connect, 2000);  // the service went away: try again
  });
}

// ---------------------------------------------------------------- controls
async function send(method, path, body) {
  const headers = { "Content-Type": "application/json" };
  const token = $("token").value.trim();
  if (token) headers.Authorization = `Bearer ${token}`;
  sessionStorage.setItem("lowfc-token", token);
  const refusal = $("refusal");
  try {
    const r = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
    const doc = await r.json().catch(() => ({}));
    if (!r.ok) {
      let detail = doc.detail;
      if (Array.isArray(detail)) detail = detail.map((d) => `${(d.loc || []).join(".")}: ${d.msg}`).join("; ");
      refusal.textContent = `the control plane refused ${method} ${path} (${r.status}): ${detail || r.statusText}`;
      refusal.hidden = false;
      document.body.dataset.refused = String(r.status);
      logEvent({ kind: "refused", message: refusal.textContent }, true);
      return null;
    }
    refusal.hidden = true;
    document.body.dataset.refused = "";
    $("answer").textContent = `${method} ${path}: ok`;
    if (doc && doc.state) showStatus(doc);
    return doc;
  } catch (e) {
    refusal.textContent = `no answer from the control plane for ${method} ${path}: ${e}`;
    refusal.hidden = false;
    return null;
  }
}

function wire() {
  $("token").value = sessionStorage.getItem("lowfc-token") || "";
  for (const id of ["btn-close", "btn-open", "btn-pause"]) {
    $(id).addEventListener("click", (e) => send("PUT", "/loop", { state: e.target.dataset.state }));
  }
  $("btn-reset").addEventListener("click", () => send("POST", "/loop/reset"));
  $("btn-algorithm").addEventListener("click", () => send("PUT", "/estimator", { algorithm: $("algorithm").value }));
  for (const id of ["gain", "leak", "model", "frames-per-estimate"]) $(id).addEventListener("input", (e) => { e.target.dataset.edited = "true"; });
  // a field set is live again; one refused keeps what the operator typed
  const sent = (...ids) => (doc) => { if (doc) ids.forEach((id) => { $(id).dataset.edited = ""; }); };
  $("btn-gains").addEventListener("click", () =>
    send("PUT", "/gains", { gain: parseFloat($("gain").value), leak: parseFloat($("leak").value) })
      .then(sent("gain", "leak")));
  $("btn-averaging").addEventListener("click", () =>
    send("PUT", "/averaging", { frames_per_estimate: parseInt($("frames-per-estimate").value, 10) })
      .then(sent("frames-per-estimate")));
  $("btn-model").addEventListener("click", () => {
    const name = $("model").value;
    if (name) send("POST", "/models/load", { name }).then(sent("model"));
  });
}

wire();
loadHistory();
connect();
pollStatus();
loadModels();
setInterval(pollStatus, 1000);
setInterval(loadModels, 10000);
