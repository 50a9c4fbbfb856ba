// qtsd live: the page. No build step, no library: the state from /api/state, then one
// Server-Sent Event per cycle from /api/stream; the mimic and the trends are drawn as SVG.
"use strict";
const NS = "http://www.w3.org/2000/svg";
const TANKS = ["T1", "T2", "T3", "T4"];
const LOST_S = 5;  // no word from qtsd live (not even a heartbeat) this long: the page says so
let limits = null, last = null, trend = [], events = [], control = false, lastHeard = 0, fresh = null;

const $ = (id) => document.getElementById(id);
const mm = (h) => (h === null || h === undefined) ? "--" : (h * 1e3).toFixed(1);
const mls = (q) => (q === null || q === undefined) ? "--" : (q * 1e6).toFixed(2);

function el(tag, attrs, parent, text) {
  const e = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  if (parent) parent.appendChild(e);
  return e;
}

// -- the mimic: T1 and T2 share a wall (hole a1), as do T3 and T4 (a3); pump A feeds T1 and
// T4 (split gamma_a to T4), pump B feeds T3 and T2 (gamma_b to T2), as in the paper's rig.
const X = {T1: 60, T2: 180, T3: 380, T4: 500}, W = 100, TOP = 70, BOTTOM = 270;
const SIDE = {T1: 45, T2: 295, T3: 365, T4: 615};  // where each tank's feed pipe rises, beside it
function drawMimic() {
  const svg = $("mimic");
  svg.replaceChildren();
  const height = limits ? limits.tank_height_m : 0.2;
  const y = (h) => BOTTOM - Math.max(0, Math.min(h / height, 1.05)) * (BOTTOM - TOP);
  const q = last ? last.pump_flow_m3s : [null, null];
  // the configured split (docs/live.md), as the pump story and the safety layer's blind-time budget reckon
  // each tank's inflow; the split an adaptation's model uses is on the model line (docs/adaptation.md)
  const ga = limits ? limits.gamma_a : null, gb = limits ? limits.gamma_b : null;
  const pump = (name, cx, flow, pipeY, to1, to2, g) => {
    const color = flow ? "#3a86d4" : "#aab";
    [[to1, g === null ? null : 1 - g], [to2, g]].forEach(([t, share]) => {
      const tx = X[t] + W / 2, sx = SIDE[t];
      el("polyline", {points: `${cx},${318} ${cx},${pipeY} ${sx},${pipeY} ${sx},${TOP - 22} ${tx},${TOP - 22} ${tx},${TOP - 4}`,
                      fill: "none", stroke: color, "stroke-width": 2}, svg);
      const part = (flow === null || flow === undefined || share === null) ? "--" : mls(flow * share);
      el("text", {id: `inflow-${t}`, x: tx, y: TOP - 28, "text-anchor": "middle", fill: "#245"}, svg,
         `${part} ml/s from ${name}`);
    });
    el("circle", {cx, cy: 334, r: 16, fill: color, stroke: "#445"}, svg);
    el("text", {x: cx, y: 338, "text-anchor": "middle", fill: "#fff", "font-weight": 600}, svg, name);
    const limit = last && last.pumps ? last.pumps.pumps[name === "A" ? 0 : 1].limit : null;
    el("text", {id: `flow-${name}`, x: cx, y: 364, "text-anchor": "middle", fill: limit ? "#b3261e" : "#1b1f24"}, svg,
       `${mls(flow)} ml/s` + (limit ? ` (at ${limit} limit)` : ""));
    el("text", {x: cx + (name === "A" ? -22 : 22), y: 330, "text-anchor": name === "A" ? "end" : "start",
                fill: "#667"}, svg, g === null ? "" : `γ${name.toLowerCase()} = ${g.toFixed(2)}`);
  };
  pump("A", 250, q[0], 312, "T1", "T4", ga);
  pump("B", 410, q[1], 304, "T3", "T2", gb);
  TANKS.forEach((t, i) => {
    const x = X[t], h = last ? last.levels_m[i] : null, est = last ? last.estimate_m[i] : null;
    el("rect", {x, y: TOP, width: W, height: BOTTOM - TOP, fill: "#eef3f8", stroke: "#445"}, svg);
    if (h !== null && h !== undefined)
      el("rect", {id: `water-${t}`, x: x + 1, y: y(h), width: W - 2, height: BOTTOM - y(h), fill: "#3a86d4"}, svg);
    // under the tank's name, not mid-tank where the setpoint's label may be
    else el("text", {x: x + W / 2, y: TOP + 32, "text-anchor": "middle", fill: "#b3261e"}, svg, "not measured");
    if (limits) {
      const line = (v, color, dash, label, dy) => {
        el("line", {x1: x, x2: x + W, y1: y(v), y2: y(v), stroke: color, "stroke-dasharray": dash,
                    "stroke-width": 1.5}, svg);
        if (t === "T1") el("text", {x: x - 20, y: y(v) + dy, "text-anchor": "end", fill: color}, svg, label);
      };
      line(limits.trip_level_m[i], "#b3261e", "", "trip", -3);
      line(limits.level_max_m, "#666", "4 3", "max", 11);
      line(limits.level_min_m, "#666", "4 3", "min", 4);
    }
    if (last && (t === "T2" || t === "T4")) {
      const r = last.setpoint_m[t === "T2" ? 0 : 1];
      el("line", {x1: x, x2: x + W, y1: y(r), y2: y(r), stroke: "#1f7a3a", "stroke-width": 2.5}, svg);
      el("text", {x: x + 3, y: y(r) - 4, fill: "#1f7a3a", "font-weight": 600}, svg, `r ${mm(r)}`);
    }
    el("text", {x: x + W / 2, y: TOP + 16, "text-anchor": "middle", "font-weight": 600}, svg, t);
    el("text", {id: `level-${t}`, x: x + W / 2, y: BOTTOM + 13, "text-anchor": "middle"}, svg, `${mm(h)} mm`);
    el("text", {id: `estimate-${t}`, x: x + W / 2, y: BOTTOM + 27, "text-anchor": "middle", fill: "#556"}, svg,
       `est. ${mm(est)} mm`);
  });
  el("text", {x: X.T2 - 10, y: BOTTOM - 6, "text-anchor": "middle", fill: "#445"}, svg, "a1→");
  el("text", {x: X.T4 - 10, y: BOTTOM - 6, "text-anchor": "middle", fill: "#445"}, svg, "a3→");
}

// -- the trends: along x the records' wall-clock stamps (their log time), ticked in the browser's local
// time; the limits of the log's configuration as dashed lines, each named beside the plot. Each trend is
// drawn at its own width in CSS pixels (its viewBox follows the window), so that its 11 px text stays
// 11 px however wide the window: a fixed 1000-unit viewBox shrank it to 8 px in an 800 px window ---------
const TICK_STEPS_S = [10, 15, 30, 60, 120, 300, 600, 900, 1800, 3600];
const MAX_TICKS = 8, LABEL_GAP = 13;  // limit labels at least a line apart (11 px text)
const TICK_SPACING = 70;  // px from one HH:MM:SS label (about 50 px at 11 px) to the next, at least
const pad2 = (n) => String(n).padStart(2, "0");
const clock = (ms) => { const d = new Date(ms); return `${pad2(d.getHours())}:${pad2(d.getMinutes())}:${pad2(d.getSeconds())}`; };

function timeTicks(startMs, endMs, maxTicks) {
  // every whole step of the local clock (so a zone 5:30 or 5:45 off UTC ticks at its own round minutes)
  const step = (TICK_STEPS_S.find((s) => (endMs - startMs) / 1e3 / s <= maxTicks) || 3600) * 1e3;
  const local = (ms) => ms - new Date(ms).getTimezoneOffset() * 60e3;
  const ticks = [];
  for (let t = startMs + ((step - local(startMs) % step) % step + step) % step; t <= endMs; t += step) ticks.push(t);
  return ticks;
}

function limitGroups(limitList) {
  // limits of the same value share one line and one label ("trip h2, trip h4"), so no two labels lie on each other
  const groups = [];
  limitList.forEach(([name, v]) => {
    if (v === null || v === undefined) return;
    const g = groups.find((x) => Math.abs(x.value - v) < 1e-12);
    if (g) g.names.push(name); else groups.push({value: v, names: [name]});
  });
  return groups;
}

function spreadLabels(items, top, bottom) {
  // each label at its line's height, pushed apart to LABEL_GAP and kept within [top, bottom]
  items.sort((a, b) => a.y - b.y);
  items.forEach((it, i) => { it.ly = i ? Math.max(it.y, items[i - 1].ly + LABEL_GAP) : Math.max(it.y, top); });
  for (let i = items.length - 1; i >= 0; i--)
    items[i].ly = Math.min(items[i].ly, i === items.length - 1 ? bottom : items[i + 1].ly - LABEL_GAP);
}

function drawTrend(id, series, limitList, unit, scale, digits) {
  const svg = $(id), h = +svg.getAttribute("viewBox").split(" ")[3], L = 60, R = 130, B = h - 22, T = 26;
  const w = Math.max(L + R + 2 * TICK_SPACING, Math.round(svg.getBoundingClientRect().width) || 1000);
  svg.setAttribute("viewBox", `0 0 ${w} ${h}`);  // one unit a CSS pixel (the svg is as wide as its section)
  svg.replaceChildren();
  const windowMs = +$("window").value * 1e3;
  const stamped = trend.filter((p) => p.wall_ms !== null && p.wall_ms !== undefined);
  const tEnd = stamped.length ? stamped[stamped.length - 1].wall_ms : Date.now(), tStart = tEnd - windowMs;
  const pts = stamped.filter((p) => p.wall_ms >= tStart);
  const groups = limitGroups(limitList);
  const values = groups.map((g) => g.value);
  pts.forEach((p) => series.forEach((s) => { if (p[s.key] !== null) values.push(p[s.key]); }));
  let lo = Math.min(...values), hi = Math.max(...values);
  if (!isFinite(lo)) { lo = 0; hi = 1; }
  if (hi - lo < 1e-9) { hi += 1e-6; lo -= 1e-6; }
  const pad = (hi - lo) * 0.06; lo -= pad; hi += pad;
  const right = w - R;
  const X_ = (t) => L + (t - tStart) / windowMs * (right - L), Y_ = (v) => B - (v - lo) / (hi - lo) * (B - T);
  el("rect", {x: L, y: T, width: right - L, height: B - T, fill: "#fafbfc", stroke: "#ccd"}, svg);
  for (let k = 0; k <= 4; k++) {
    const v = lo + (hi - lo) * k / 4;
    el("text", {class: "tick-value", x: L - 4, y: Y_(v) + 4, "text-anchor": "end", fill: "#556"}, svg, (v * scale).toFixed(1));
  }
  const HALF_CLOCK = 26;  // half an HH:MM:SS label: none so near an end that it runs into the value ticks
  const maxTicks = Math.min(MAX_TICKS, Math.floor((right - L) / TICK_SPACING));  // fewer in a narrow window
  timeTicks(tStart, tEnd, maxTicks).filter((t) => X_(t) >= L + HALF_CLOCK && X_(t) <= right - HALF_CLOCK).forEach((t) => {
    el("line", {x1: X_(t), x2: X_(t), y1: T, y2: B, stroke: "#e3e6ea"}, svg);
    el("text", {class: "tick-time", x: X_(t), y: B + 15, "text-anchor": "middle", fill: "#556"}, svg, clock(t));
  });
  el("text", {class: "unit", x: L, y: 16, fill: "#556"}, svg, unit);
  const labels = groups.map((g) => ({...g, y: Y_(g.value)}));
  spreadLabels(labels, T + 4, B + 4);
  labels.forEach((g) => {
    el("line", {class: "limit-line", x1: L, x2: right, y1: g.y, y2: g.y, stroke: "#b3261e", "stroke-dasharray": "6 4"}, svg);
    el("text", {class: "limit-label", x: right + 6, y: g.ly + 4, fill: "#b3261e"}, svg,
       `${g.names.join(", ")} ${(g.value * scale).toFixed(digits)}`);
  });
  series.forEach((s, n) => {
    const d = pts.filter((p) => p[s.key] !== null).map((p) => `${X_(p.wall_ms).toFixed(1)},${Y_(p[s.key]).toFixed(1)}`);
    el("polyline", {id: `${id}-${s.key}`, points: d.join(" "), fill: "none", stroke: s.color,
                    "stroke-width": s.dash ? 1.5 : 2, "stroke-dasharray": s.dash || ""}, svg);
    el("text", {class: "series", x: L + 100 + n * 110, y: 16, fill: s.color, "font-weight": 600}, svg, s.label);
  });
}

function drawTrends() {
  const lim = limits || {}, trip = lim.trip_level_m || [];
  drawTrend("trend-levels", [{key: "h2", label: "h2", color: "#1f5fa8"}, {key: "r2", label: "h2 setpoint", color: "#1f5fa8", dash: "5 4"},
                             {key: "h4", label: "h4", color: "#c0561a"}, {key: "r4", label: "h4 setpoint", color: "#c0561a", dash: "5 4"}],
            [["level min", lim.level_min_m], ["level max", lim.level_max_m], ["trip h2", trip[1]], ["trip h4", trip[3]]],
            "level [mm]", 1e3, 1);
  drawTrend("trend-flows", [{key: "qa", label: "pump A", color: "#1f5fa8"}, {key: "qb", label: "pump B", color: "#c0561a"}],
            [["flow min", lim.flow_min_m3s], ["flow max", lim.flow_max_m3s]], "flow [ml/s]", 1e6, 2);
}

// -- the state panel ---------------------------------------------------------------------
function list(id, items, render) {
  const ul = $(id);
  ul.replaceChildren();
  if (!items.length) { const li = document.createElement("li"); li.textContent = "none"; ul.appendChild(li); }
  items.forEach((x) => { const li = document.createElement("li"); render(li, x); ul.appendChild(li); });
}

function drawState() {
  if (last) {
    $("mode").textContent = last.mode; $("mode").className = `mode ${last.mode}`;
    $("time").textContent = `cycle ${last.cycle ?? "–"}, t = ${last.t_s.toFixed(1)} s`;
    const ms = (s) => (s === null || s === undefined) ? "--" : (s * 1e3).toFixed(2);
    $("timing").textContent = `start error ${ms(last.start_error_s)} ms, took ${ms(last.cycle_s)} ms` +
      (last.overrun ? ", OVERRUN" : "");
    $("solver").textContent = `${last.qp_status}, ${last.qp_iterations} iterations, ${ms(last.qp_solve_s)} ms`;
    $("fault").textContent = last.fault || "none";
    $("model").textContent = modelText();
    list("trips", last.trips, (li, t) => { li.textContent = t; });
    $("pumps-why").textContent = last.pumps ? last.pumps.summary : last.mode;
    const rows = last.alarm_list || [];
    const waiting = rows.filter((r) => r.state.endsWith("_unacknowledged")).length;
    $("alarms-waiting").textContent = waiting ? `(${waiting} unacknowledged)` : "";
    list("alarms", rows, (li, r) => {
      li.className = r.state;
      const s = document.createElement("span"); s.className = "state"; s.textContent = r.state.replace("_", ", ");
      li.appendChild(s);
      const when = r.raised_t_s === null || r.raised_t_s === undefined ? "" : ` (t=${r.raised_t_s.toFixed(0)} s` +
        (r.cleared_t_s !== null && r.cleared_t_s !== undefined ? `, cleared t=${r.cleared_t_s.toFixed(0)} s)` : ")");
      li.appendChild(document.createTextNode(`${r.alarm}${when}${r.detail ? ": " + r.detail : ""}`));
      if (control && r.state.endsWith("_unacknowledged")) {
        const b = document.createElement("button"); b.textContent = "ack"; b.dataset.ack = r.alarm;
        b.addEventListener("click", () => send({cmd: "ack", alarm: r.alarm}));
        li.appendChild(b);
      }
    });
  }
  list("events", events.slice().reverse(), (li, e) => {
    const s = document.createElement("span"); s.textContent = `t=${e.t_s.toFixed(0)} s ${e.kind}: `;
    li.appendChild(s); li.appendChild(document.createTextNode(e.detail));
  });
}

function modelText() {
  // model.adaptation as the last record has it (the words of qtsd ctl model status; the outlets a2, a4 in mm²)
  const adaptation = limits ? limits.adaptation : undefined;
  const split = (g) => `γa ${g[0].toFixed(3)}, γb ${g[1].toFixed(3)}`;
  if (!adaptation || adaptation === "off" || !last.model_gamma)
    return limits ? `adaptation off: ${split([limits.gamma_a, limits.gamma_b])} (configured)` : "–";
  const mm2 = (a) => (a * 1e6).toFixed(3);
  const outlets = (a, w) => `a2 ${mm2(a[0])}${w ? " ± " + mm2(w[0]) : ""}, a4 ${mm2(a[1])}${w ? " ± " + mm2(w[1]) : ""} mm²`;
  const inUse = last.model_outlets_m2 ? `, outlets ${outlets(last.model_outlets_m2)}` : "";
  const est = last.split_estimate, hw = last.split_half_width, oe = last.outlet_estimate_m2;
  const estimate = est && est[0] !== null ? `estimate γa ${est[0].toFixed(3)} ± ${hw[0].toFixed(3)}, γb ` +
    `${est[1].toFixed(3)} ± ${hw[1].toFixed(3)}` + (oe && oe[0] !== null ?
      `, outlets ${outlets(oe, last.outlet_half_width_m2)}` : "") : "no informative window yet";
  const adopting = last.adaptation_frozen ? "adoption FROZEN by the operator" :
    adaptation === "adopt" ? "adopting" : "advising only";
  return `${split(last.model_gamma)}${inUse} in use; ${estimate}; advice ${last.adaptation_advice}; ${adopting}`;
}

function drawBanner() {
  const b = $("banner"), quiet = (Date.now() - lastHeard) / 1e3;
  let text, ok = false;
  if (quiet > LOST_S) text = `NO DATA: qtsd live itself is not answering (for ${quiet.toFixed(0)} s)`;
  else if (!fresh || fresh.age_s === null) text = `NO DATA yet: ${fresh ? fresh.status : "connecting"}`;
  else if (fresh.stopped) text = `DAEMON STOPPED: the run ended ${fresh.age_s.toFixed(0)} s ago; waiting for the next run`;
  else if (fresh.stale) text = `NO DATA: the log has not advanced for ${fresh.age_s.toFixed(0)} s (daemon stopped or stalled?)`;
  else { text = `live: last cycle ${fresh.age_s.toFixed(1)} s ago`; ok = true; }
  b.textContent = text;
  b.className = ok ? "live" : "stale";
}

function draw() { drawMimic(); drawTrends(); drawState(); drawBanner(); }

// the model's buttons: with control allowed, and only where the run's model.adaptation estimates something
function gateModel() {
  $("model-control").hidden = !control || !limits || !limits.adaptation || limits.adaptation === "off";
}

// -- data ----------------------------------------------------------------------------------
async function loadState() {
  const s = await (await fetch("/api/state", {cache: "no-store"})).json();
  limits = s.limits; last = s.last; trend = s.trend; events = s.events; fresh = s.freshness;
  control = s.control; lastHeard = Date.now();
  $("control").hidden = !control;
  gateModel();
  $("run").textContent = s.run ? `run ${s.run}` : "";
  draw();
}

function connect() {
  const es = new EventSource("/api/stream");
  es.addEventListener("cycle", (m) => {
    const d = JSON.parse(m.data);
    last = d.cycle; trend.push(d.trend);
    const keep = d.trend.t_s - 3600;
    while (trend.length && (trend[0].t_s < keep || trend.length > 4000)) trend.shift();
    lastHeard = Date.now(); draw();
  });
  es.addEventListener("event", (m) => {
    const e = JSON.parse(m.data);
    if (e.last) { last = e.last; delete e.last; drawMimic(); }  // the stop's safe outputs, not the last cycle's flows
    events.push(e); if (events.length > 30) events.shift();
    lastHeard = Date.now(); drawState();
  });
  es.addEventListener("file", (m) => {
    const d = JSON.parse(m.data);
    if (d.new_run) { trend = []; events = []; }
    limits = d.limits || limits; $("run").textContent = `run ${d.run}`; lastHeard = Date.now(); gateModel();
  });
  es.addEventListener("fresh", (m) => { fresh = JSON.parse(m.data); lastHeard = Date.now(); drawBanner(); });
  es.onerror = () => { drawBanner(); };  // EventSource reconnects by itself
}

// -- control ---------------------------------------------------------------------------------
async function send(request) {
  const reply = $("control-reply");
  reply.textContent = "…"; reply.className = "";
  try {
    const r = await fetch("/api/control", {method: "POST", headers: {"Content-Type": "application/json",
      "Authorization": `Bearer ${$("token").value}`}, body: JSON.stringify(request)});
    const body = await r.json();
    if (r.ok && body.ok) {
      // a model command's reply says what it did: the split before and after
      reply.textContent = request.cmd === "model" && body.done ? `accepted: ${body.done}` : `accepted: ${request.cmd}`;
      reply.className = "accepted";
    }
    else { reply.textContent = `refused (${r.status}): ${body.error}`; reply.className = "refused"; }
  } catch (e) { reply.textContent = `not sent: ${e}`; reply.className = "refused"; }
}

$("sp-send").addEventListener("click", () => send({cmd: "setpoint", h2_m: +$("sp-h2").value / 1e3,
                                                    h4_m: +$("sp-h4").value / 1e3}));
document.querySelectorAll("[data-mode]").forEach((b) => b.addEventListener("click",
  () => send({cmd: "mode", mode: b.dataset.mode})));
$("reset").addEventListener("click", () => send({cmd: "reset"}));
document.querySelectorAll("[data-model]").forEach((b) => b.addEventListener("click",
  () => send({cmd: "model", action: b.dataset.model})));
$("ack-all").addEventListener("click", () => send({cmd: "ack"}));
$("window").addEventListener("change", drawTrends);
window.addEventListener("resize", drawTrends);  // each trend's viewBox follows its width
setInterval(drawBanner, 1000);
loadState().then(connect, (e) => { $("banner").textContent = `cannot load the state: ${e}`; connect(); });
