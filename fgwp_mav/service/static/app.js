// fgwp-mav operator's page: plain JS + SVG, no build step. Reads /api/events (SSE) and /api/decisions.
"use strict";
const TOKEN = new URLSearchParams(location.search).get("token");
const q = (path, extra) => {
  const p = new URLSearchParams(extra || {});
  if (TOKEN) p.set("token", TOKEN);
  const s = p.toString();
  return path + (s ? "?" + s : "");
};
const NS = "http://www.w3.org/2000/svg";
const PX_PER_M = 22, PAD_M = 1.5, LABEL_PX = 70;  // room right of the venue for the labels
// matplotlib's RdYlGn, normalised over [-3, 15] dB: the scale of demo.png (service/demo.py)
const RDYLGN = ["#a50026", "#d73027", "#f46d43", "#fdae61", "#fee08b", "#ffffbf",
                "#d9ef8b", "#a6d96a", "#66bd63", "#1a9850", "#006837"];
const MARGIN_LO = -3, MARGIN_HI = 15;

function marginColour(m) {
  if (m === null || m === undefined) return "#999";
  const u = Math.min(1, Math.max(0, (m - MARGIN_LO) / (MARGIN_HI - MARGIN_LO))) * (RDYLGN.length - 1);
  const i = Math.min(RDYLGN.length - 2, Math.floor(u)), f = u - i;
  const a = hex(RDYLGN[i]), b = hex(RDYLGN[i + 1]);
  return "rgb(" + a.map((c, k) => Math.round(c + (b[k] - c) * f)).join(",") + ")";
}
function hex(h) { return [1, 3, 5].map(i => parseInt(h.slice(i, i + 2), 16)); }
function el(name, attrs, parent) {
  const e = document.createElementNS(NS, name);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}
const fmt = (x, d = 1) => (x === null || x === undefined) ? "-" : Number(x).toFixed(d);
const sgn = (x, d = 1) => (x === null || x === undefined) ? "-" : (x >= 0 ? "+" : "") + Number(x).toFixed(d);

// one projection of the venue: axes i (right) and j (up) of ENU, to scale
function view(svg, st, i, j) {
  const lo = st.venue.min, hi = st.venue.max;
  const w = (hi[i] - lo[i] + 2 * PAD_M) * PX_PER_M + LABEL_PX, h = (hi[j] - lo[j] + 2 * PAD_M) * PX_PER_M;
  svg.setAttribute("width", w); svg.setAttribute("height", h);
  svg.setAttribute("viewBox", `0 0 ${w} ${h}`);
  const X = p => (p[i] - lo[i] + PAD_M) * PX_PER_M, Y = p => (hi[j] - p[j] + PAD_M) * PX_PER_M;
  svg.replaceChildren();
  const id = svg.id;
  for (let g = Math.ceil(lo[i]); g <= hi[i]; g += 5) el("line", {class: "grid", x1: X([g, g, g]), x2: X([g, g, g]), y1: 0, y2: h}, svg);
  el("rect", {class: "venue", x: X(lo), y: Y(hi), width: (hi[i] - lo[i]) * PX_PER_M, height: (hi[j] - lo[j]) * PX_PER_M}, svg);
  // every FGW (several may be flown together); each FAP's link goes to its nearest FGW
  const fgwList = st.vehicles.filter(v => v.role === "fgw" && v.position_enu_m);
  const dist2 = (a, b) => a.reduce((s, x, k) => s + (x - b[k]) ** 2, 0);
  const binds = new Set((st.plan && st.plan.separation_binds) || []);
  const faps = st.vehicles.filter(v => v.role === "fap" && v.position_enu_m);
  for (const v of faps) {  // links first, under the markers
    if (!fgwList.length) continue;
    const p = v.position_enu_m;
    const fgwPos = fgwList.reduce((b, g) => dist2(g.position_enu_m, p) < dist2(b.position_enu_m, p) ? g : b).position_enu_m;
    el("line", {id: `${id}-link-${v.system_id}`, class: "link", x1: X(p), y1: Y(p), x2: X(fgwPos), y2: Y(fgwPos),
                stroke: v.alive ? marginColour(v.margin_db) : "#ccc", "stroke-width": 3,
                "data-margin": v.margin_db === null ? "" : v.margin_db}, svg);
  }
  const tgt = st.plan && st.plan.fgw_target_enu_m;
  for (const v of faps) {
    if (!binds.has(v.system_id) || !tgt) continue;
    const p = v.position_enu_m;
    el("circle", {id: `${id}-sep-${v.system_id}`, class: "sep", cx: X(p), cy: Y(p), r: st.min_separation_m * PX_PER_M}, svg);
  }
  const path = (st.fgw && st.fgw.path_enu_m) || [];
  if (path.length > 1) el("polyline", {id: `${id}-path`, class: "path", points: path.map(p => `${X(p)},${Y(p)}`).join(" ")}, svg);
  for (const v of faps) {
    const p = v.position_enu_m, x = X(p), y = Y(p);
    el("path", {id: `${id}-fap-${v.system_id}`, class: "fap" + (v.alive ? "" : " lost"),
                d: `M${x},${y - 8} L${x + 7},${y + 5} L${x - 7},${y + 5} Z`, "data-enu": p.join(",")}, svg);
    const t = el("text", {x: x + 9, y: y - 4}, svg);
    t.textContent = `FAP ${v.system_id}` + (v.alive ? (v.margin_db === null ? "" : ` ${sgn(v.margin_db)} dB`) : " lost");
  }
  if (tgt) {
    const x = X(tgt), y = Y(tgt);
    el("circle", {id: `${id}-target`, class: "target", cx: x, cy: y, r: 7}, svg);
    el("path", {class: "target", d: `M${x - 10},${y} H${x + 10} M${x},${y - 10} V${y + 10}`}, svg);
  }
  for (const fgw of fgwList) {
    const fgwPos = fgw.position_enu_m;
    const one = fgwList.length === 1;  // one FGW keeps its old element id
    const x = X(fgwPos), y = Y(fgwPos);
    const pts = [];
    for (let k = 0; k < 10; k++) {
      const r = k % 2 ? 4.5 : 11, a = -Math.PI / 2 + k * Math.PI / 5;
      pts.push(`${(x + r * Math.cos(a)).toFixed(1)},${(y + r * Math.sin(a)).toFixed(1)}`);
    }
    el("polygon", {id: one ? `${id}-fgw` : `${id}-fgw-${fgw.system_id}`, class: "fgw" + (fgw.alive ? "" : " lost"), points: pts.join(" "),
                   "data-enu": fgwPos.map(c => c.toFixed(2)).join(",")}, svg);
    const t = el("text", {x: x + 12, y: y + 14}, svg);
    t.textContent = `FGW ${fgw.system_id}` + (fgw.alive ? "" : " lost");
  }
}

function drawScale() {
  const svg = document.getElementById("scale");
  for (let k = 0; k < 50; k++) {
    const m = MARGIN_LO + (MARGIN_HI - MARGIN_LO) * k / 49;
    el("rect", {x: 5 + k * 5, y: 2, width: 5, height: 14, fill: marginColour(m)}, svg);
  }
  for (const m of [-3, 0, 5, 10, 15]) {
    const t = el("text", {x: 5 + (m - MARGIN_LO) / (MARGIN_HI - MARGIN_LO) * 245 - 6, y: 30}, svg);
    t.textContent = m;
  }
}

function series(svgId, lines) {  // lines: [{name, points: [[t, y]...]}]
  const svg = document.getElementById(svgId);
  const W = 360, H = 110, L = 34, B = 16;
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  svg.replaceChildren();
  const all = lines.flatMap(l => l.points);
  if (!all.length) return;
  let t0 = Math.min(...all.map(p => p[0])), t1 = Math.max(...all.map(p => p[0]));
  let y0 = Math.min(...all.map(p => p[1])), y1 = Math.max(...all.map(p => p[1]));
  if (t1 - t0 < 1) t0 = t1 - 1;
  if (y1 - y0 < 1) { y0 -= 0.5; y1 += 0.5; }
  const X = t => L + (t - t0) / (t1 - t0) * (W - L - 4), Y = y => 4 + (y1 - y) / (y1 - y0) * (H - B - 8);
  el("line", {class: "grid", x1: L, x2: W, y1: Y(y0), y2: Y(y0)}, svg);
  for (const [y, lab] of [[y1, fmt(y1)], [y0, fmt(y0)]]) { const t = el("text", {x: 2, y: Y(y) + 4}, svg); t.textContent = lab; }
  const tl = el("text", {x: L, y: H - 3}, svg); tl.textContent = `last ${Math.round(t1 - t0)} s`;
  const palette = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"];
  lines.forEach((l, k) => {
    if (!l.points.length) return;
    el("polyline", {fill: "none", stroke: palette[k % palette.length], "stroke-width": 1.5,
                    points: l.points.map(p => `${X(p[0]).toFixed(1)},${Y(p[1]).toFixed(1)}`).join(" ")}, svg);
    if (lines.length > 1) { const t = el("text", {x: W - 60 + 0 * k, y: 12 + 11 * k, fill: palette[k % palette.length]}, svg); t.textContent = l.name; }
  });
  if (y0 < 0 && y1 > 0) el("line", {stroke: "#d73027", "stroke-dasharray": "2 2", x1: L, x2: W, y1: Y(0), y2: Y(0)}, svg);
}

function table(st) {
  const tb = document.querySelector("#vehicles tbody");
  tb.replaceChildren();
  for (const v of st.vehicles) {
    const tr = document.createElement("tr");
    tr.id = `row-${v.system_id}`;
    if (!v.alive) tr.className = "lost";
    const bat = v.battery_pct !== null && v.battery_pct !== undefined ? `${fmt(v.battery_pct, 0)} %` : "";
    const batv = v.battery_v !== null && v.battery_v !== undefined ? `${fmt(v.battery_v, 1)} V` : "";
    const geo = v.position_geo ? `${v.position_geo.lat.toFixed(6)}, ${v.position_geo.lon.toFixed(6)}` : "-";
    const cells = [
      v.system_id, v.role.toUpperCase(), v.alive ? "alive" : "LOST", v.mode, v.armed ? "armed" : "disarmed",
      [bat, batv].filter(Boolean).join(" ") || "-",
      v.position_enu_m ? v.position_enu_m.map(c => c.toFixed(1)).join(", ") : "-", geo,
      v.demand_mbps === null ? "-" : fmt(v.demand_mbps) + (v.demand_stale ? " (stale)" : ""),
      `${fmt(v.tx_power_set_dbm, 0)} / ${fmt(v.tx_power_confirmed_dbm, 0)}`,
      sgn(v.margin_db), v.mcs === null ? "-" : v.mcs,
      v.loss_10s === null ? "-" : (100 * v.loss_10s).toFixed(1) + " %",
      v.last_heard_s === null ? "-" : fmt(v.last_heard_s) + " s",
    ];
    cells.forEach((c, k) => {
      const td = document.createElement("td");
      td.textContent = c;
      if (k === 10 && v.margin_db !== null && v.margin_db < 0) td.className = "neg";
      tr.appendChild(td);
    });
    tb.appendChild(tr);
  }
}

function alarms(st) {
  const box = document.getElementById("alarms");
  box.replaceChildren();
  const active = new Set(st.active_alarms.map(a => a.t + a.kind));
  for (const a of st.alarms.slice(0, 8)) {
    const d = document.createElement("div");
    d.className = "alarm " + a.kind + (active.has(a.t + a.kind) ? " active" : (a.active === false ? " cleared" : ""));
    d.dataset.kind = a.kind;
    d.textContent = `${new Date(a.t * 1000).toLocaleTimeString()} ${a.kind}: ${a.text}`;
    box.appendChild(d);
  }
}

// followed by number (seq, the order written), not by time: a dispatch's entry is written when it
// ends, after the entries of the plans made meanwhile, and carries its plan's (older) time
let lastSeq = 0;
const shown = [];
async function decisions() {
  const r = await fetch(q("api/decisions", {after_seq: lastSeq}));
  if (!r.ok) return;
  const doc = await r.json();
  for (const e of doc.decisions) {
    if ((e.seq || 0) <= lastSeq) continue;  // two fetches crossing: each entry once
    shown.push(e); lastSeq = e.seq;
  }
  shown.splice(0, Math.max(0, shown.length - 15));
  const tb = document.querySelector("#decisions tbody");
  tb.replaceChildren();
  for (const e of shown.slice().reverse()) {
    const tr = document.createElement("tr");
    const tgt = e.fgw_target_enu_m ? e.fgw_target_enu_m.map(c => c.toFixed(1)).join(", ") : "-";
    // a dispatch whose switch to offboard failed flew nothing: say so, not just the action planned
    const refused = e.mode !== undefined && e.mode !== null && e.mode !== "confirmed";
    if (refused) { tr.className = "refused"; tr.title = e.detail || ""; }
    const action = e.action + (refused ? ` (offboard ${e.mode}: the FGW was not flown)` : "");
    for (const c of [new Date(e.t * 1000).toLocaleTimeString(), e.reason + (e.why ? ` (${e.why})` : ""), action,
                     e.status, fmt(e.tx_power_dbm, 0), tgt, fmt(e.plan_ms, 1)]) {
      const td = document.createElement("td"); td.textContent = c === undefined ? "-" : c; tr.appendChild(td);
    }
    tb.appendChild(tr);
  }
}

function render(st) {
  const p = st.plan;
  document.getElementById("plan-line").textContent = p
    ? `plan ${p.status}: ${fmt(p.tx_power_dbm, 0)} dBm, FGW to (${(p.fgw_target_enu_m || []).map(c => c.toFixed(1)).join(", ")}) m, ` +
      `${st.counters.plans} plans, ${st.counters.dispatches} dispatches, plan age ${fmt(p.age_s)} s`
    : "no plan yet";
  const dry = document.getElementById("dry-run");
  dry.hidden = !st.dry_run;
  if (st.dry_run) {
    dry.textContent = "DRY RUN: nothing is sent to the fleet; " + (st.dry_run.would || "no plan dispatched yet") +
      (st.dry_run.refused_frames ? ` (refused frames: ${st.dry_run.refused_frames})` : "");
  }
  alarms(st);
  view(document.getElementById("top"), st, 0, 1);
  view(document.getElementById("side"), st, 0, 2);
  table(st);
  const h = st.history || [];
  series("ts-power", [{name: "dBm", points: h.filter(x => x.power_dbm !== null).map(x => [x.t, x.power_dbm])}]);
  series("ts-plan", [{name: "ms", points: h.filter(x => x.plan_ms !== null).map(x => [x.t, x.plan_ms])}]);
  const ids = [...new Set(h.flatMap(x => Object.keys(x.margins_db || {})))].sort((a, b) => a - b);
  series("ts-margin", ids.map(id => ({name: `FAP ${id}`, points: h.filter(x => x.margins_db && x.margins_db[id] !== undefined && x.margins_db[id] !== null).map(x => [x.t, x.margins_db[id]])})));
  if (st.last_decision && st.last_decision.seq !== lastSeq) decisions();
  document.body.dataset.updated = String(st.t);
}

// The server sends the status at least every 0.5 s (web.SSE_MAX_GAP_S). An EventSource only
// reconnects by itself when the connection fails: a stream that stays open but stops delivering
// (a stalled server, a buffering proxy, a half-open connection), or an EventSource that gave up
// (an HTTP error on its reconnect), would leave the page showing an old fleet as "live". So: no
// event for STALE_AFTER_S -> the page says "stale" (and greys the views) and opens a new stream.
const STALE_AFTER_S = 5;
let stream = null, streamSinceMs = 0, lastEventMs = Date.now(), reconnects = 0;
function setConn(text, cls) {
  const conn = document.getElementById("conn");
  conn.textContent = text;
  conn.className = "conn " + cls;
}
function connect() {
  if (stream) stream.close();
  const es = stream = new EventSource(q("api/events"));
  streamSinceMs = Date.now();  // a new stream gets STALE_AFTER_S for its first event
  es.onmessage = ev => {
    if (es !== stream) return;  // a late event of a stream already replaced
    lastEventMs = Date.now();
    delete document.body.dataset.stale;
    try {
      render(JSON.parse(ev.data));
      setConn("live", "on");
    } catch (e) {  // a status the page cannot draw: say so, not "live" over an old picture
      console.error(e);
      setConn("not shown: " + e.message, "off");
    }
  };
  es.onerror = () => { if (es === stream) setConn("reconnecting", "off"); };
}
function watchStream() {
  const now = Date.now(), gap_s = (now - lastEventMs) / 1000;
  if ((now - Math.max(lastEventMs, streamSinceMs)) / 1000 < STALE_AFTER_S) return;
  setConn(`stale: no update for ${Math.round(gap_s)} s, reconnecting`, "off stale");
  document.body.dataset.stale = String(Math.round(gap_s));
  document.body.dataset.reconnects = String(++reconnects);
  connect();
}
drawScale();
decisions();
connect();
setInterval(watchStream, 1000);
document.addEventListener("visibilitychange", () => { if (!document.hidden) watchStream(); });
