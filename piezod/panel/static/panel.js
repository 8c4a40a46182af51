// piezod panel: one EventSource for the daemons' state (2 Hz), fetch() POSTs for the actions.
// No library: the plot is a canvas. docs/panel.md.
"use strict";
const PARAMS = {
  // piezod's kinds with values slow enough to watch (the daemon's defaults are 50 Hz, 80 ms)
  trapezoid: {low_nm: -100, high_nm: 100, rise_s: 0.2, hold_high_s: 0.3, fall_s: 0.2, hold_low_s: 0.3, duration_s: 5},
  square: {low_nm: 0, high_nm: 10, period_s: 1, duty: 0.5, duration_s: 5},
  sine: {offset_nm: 0, amplitude_nm: 100, frequency_hz: 1, duration_s: 5},
  triangle: {low_nm: -100, high_nm: 100, period_s: 1, duration_s: 5},
};
const WINDOW_S = 10;          // the plot's span
const SERVER_DEAD_MS = 1500;  // no update for this long (three pushes): the panel's server is not answering
const axes = {};              // name -> {el, points: [], last}
let lastMsg = 0;
window.panelLog = [];         // [what, performance.now()] for the benchmark

function h(tag, attrs = {}, ...kids) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v; else if (k.startsWith("on")) e.addEventListener(k.slice(2), v); else e.setAttribute(k, v);
  }
  for (const k of kids) e.append(k);
  return e;
}
// The page touches the DOM only where a value changed: every write, even of the same text, makes the
// browser recompute style and repaint, and on a 2-core lab PC its CPU is the loops' (docs/panel.md).
function setText(e, t) { if (e.textContent !== t) e.textContent = t; }
function setData(e, k, v) { if (e.dataset[k] !== v) e.dataset[k] = v; }
function setClass(e, c) { if (e.className !== c) e.className = c; }
function setDisabled(list, d) { for (const b of list) if (b.disabled !== d) b.disabled = d; }
const fmt = (v, d = 1, u = "") => (v === null || v === undefined || Number.isNaN(v)) ? "—" : `${Number(v).toFixed(d)}${u}`;

async function post(url, body) {
  const r = await fetch(url, {method: "POST", headers: {"Content-Type": "application/json", "X-Piezod-Panel": "1"},
                              body: JSON.stringify(body || {})});
  let doc; try { doc = await r.json(); } catch (e) { doc = {ok: false, code: "http", message: `HTTP ${r.status}`}; }
  return doc;
}
function say(ax, doc, what) {
  const m = ax.el.querySelector(".message");
  if (doc.ok) { m.className = "message ok"; m.textContent = `${what}: ok${doc.state ? " (" + doc.state + ")" : ""}${doc.run_id ? " — run " + doc.run_id : ""}`; }
  else { m.className = "message refused"; m.textContent = `${what} refused — ${doc.code}${doc.field ? " (" + doc.field + ")" : ""}: ${doc.message}`; }
}
async function command(name, cmd) {
  if (cmd === "estop") window.panelLog.push(["estop-click", name, performance.now(), Date.now()]);
  const doc = await post(`/api/axis/${name}/cmd/${cmd}`);
  if (cmd === "estop") window.panelLog.push(["estop-reply", name, performance.now(), Date.now()]);
  say(axes[name], doc, cmd);
}

function paramInputs(name, kind) {
  const box = axes[name].el.querySelector(".params");
  box.replaceChildren();
  for (const [k, v] of Object.entries(PARAMS[kind])) {
    box.append(h("label", {}, k, " ", h("input", {name: k, value: String(v), class: "param"})));
  }
}
async function start(name) {
  const el = axes[name].el;
  const spec = {kind: el.querySelector("select.kind").value};
  for (const inp of el.querySelectorAll("input.param")) {
    const t = inp.value.trim();
    if (t === "") continue;
    const n = Number(t);
    spec[inp.name] = Number.isFinite(n) ? n : t;   // the daemon validates: a word is refused in its words
  }
  say(axes[name], await post(`/api/axis/${name}/run`, spec), "start " + spec.kind);
}
async function replay(name, runId) {
  const doc = await post(`/api/axis/${name}/runs/${encodeURIComponent(runId)}/replay`);
  if (doc.ok) window.open(doc.url, "_blank"); else say(axes[name], doc, "open in Rerun");
}

function card(name) {
  const kinds = h("select", {class: "kind", onchange: (e) => paramInputs(name, e.target.value)});
  for (const k of Object.keys(PARAMS)) kinds.append(h("option", {value: k}, k));
  const el = h("section", {class: "axis", id: `axis-${name}`},
    h("div", {class: "banner"}, ""),
    h("h2", {}, name, h("span", {class: "state live"}, "…"),
      h("button", {class: "estop", onclick: () => command(name, "estop")}, "ESTOP")),
    h("div", {class: "nums live"},
      "run", h("b", {class: "run"}, "—"), "position", h("b", {class: "position"}, "—"),
      "setpoint", h("b", {class: "setpoint"}, "—"), "output", h("b", {class: "voltage"}, "—"),
      "missed deadlines", h("b", {class: "missed"}, "—"), "profile", h("b", {class: "profile"}, "—")),
    h("div", {class: "live"}, "last fault: ", h("span", {class: "fault"}, "none")),
    h("canvas", {class: "plot live", width: "700", height: "220"}),
    h("div", {class: "controls"},
      h("button", {class: "hold act", onclick: () => command(name, "hold")}, "hold"),
      h("button", {class: "stop act", onclick: () => command(name, "stop")}, "stop"),
      h("button", {class: "reset act", onclick: () => command(name, "reset")}, "reset"),
      kinds, h("span", {class: "params"}),
      h("button", {class: "start act", onclick: () => start(name)}, "start")),
    h("div", {class: "message"}),
    h("table", {class: "runs live"}, h("thead", {}, h("tr", {}, ...["run", "outcome", "rms error", "max error", "peak V", ""].map((t) => h("th", {}, t)))),
      h("tbody")));
  document.getElementById("axes").append(el);
  axes[name] = {el, points: [], runsKey: ""};
  paramInputs(name, "trapezoid");
}

function drawPlot(ax, nowUnix) {
  const c = ax.el.querySelector("canvas.plot"), g = c.getContext("2d");
  const W = c.width, H = c.height, top = H * 0.62;
  g.clearRect(0, 0, W, H);
  const pts = ax.points.filter((p) => p[1] >= nowUnix - WINDOW_S);
  setData(c, "npoints", String(ax.points.length));
  const last = ax.points[ax.points.length - 1];
  setData(c, "lastPosition", last ? String(last[2]) : "");
  setData(c, "lastT", last ? String(last[1]) : "");
  if (!pts.length) return;
  const x = (t) => (t - (nowUnix - WINDOW_S)) / WINDOW_S * W;
  const strip = (i0, i1, y0, y1, cols) => {
    let lo = Infinity, hi = -Infinity;
    for (const p of pts) for (const i of [i0, i1]) if (i !== null && p[i] !== null) { lo = Math.min(lo, p[i]); hi = Math.max(hi, p[i]); }
    if (!Number.isFinite(lo)) return;
    if (hi - lo < 1) { lo -= 0.5; hi += 0.5; }
    const y = (v) => y1 - (v - lo) / (hi - lo) * (y1 - y0 - 8) - 4;
    [[i0, cols[0]], [i1, cols[1]]].forEach(([i, col]) => {
      if (i === null) return;
      g.strokeStyle = col; g.beginPath(); let pen = false;
      for (const p of pts) { if (p[i] === null) { pen = false; continue; } if (pen) g.lineTo(x(p[1]), y(p[i])); else g.moveTo(x(p[1]), y(p[i])); pen = true; }
      g.stroke();
    });
    g.fillStyle = "#555"; g.font = "11px sans-serif";
    g.fillText(`${hi.toFixed(1)} nm`, 4, y0 + 11); g.fillText(`${lo.toFixed(1)} nm`, 4, y1 - 3);
  };
  strip(3, 2, 0, top, ["#9aa0a6", "#1a5fd0"]);        // setpoint, position
  strip(4, null, top, H, ["#c5221f", null]);          // error
  g.strokeStyle = "#ddd"; g.beginPath(); g.moveTo(0, top); g.lineTo(W, top); g.stroke();
  g.fillStyle = "#333"; g.fillText("position (blue), setpoint (grey)", W - 190, 12); g.fillText("error", W - 40, top + 12);
}

function renderRuns(name, ax, runs) {
  const key = JSON.stringify(runs.map((r) => [r.run_id, r.outcome]));
  if (key === ax.runsKey) return;
  ax.runsKey = key;
  const tb = ax.el.querySelector("table.runs tbody");
  tb.replaceChildren();
  for (const r of runs) {
    const m = r.metrics || {};
    const links = h("td", {},
      h("a", {href: "#", class: "replay", onclick: (e) => { e.preventDefault(); replay(name, r.run_id); }}, "Rerun"), " ");
    for (const f of ["parquet", "csv", "hdf5"]) {
      links.append(h("a", {class: `export-${f}`, href: `/api/axis/${name}/runs/${encodeURIComponent(r.run_id)}/export?format=${f}`, download: ""}, f), " ");
    }
    tb.append(h("tr", {"data-run": r.run_id}, h("td", {}, r.run_id), h("td", {}, r.outcome || ""),
      h("td", {}, fmt(m.rms_error_nm, 2, " nm")), h("td", {}, fmt(m.max_error_nm, 2, " nm")),
      h("td", {}, fmt(m.peak_voltage_v, 2, " V")), links));
  }
}

function update(doc) {
  lastMsg = performance.now();
  const conn = document.getElementById("conn");
  setClass(conn, "ok"); setText(conn, "live");
  for (const [name, a] of Object.entries(doc.axes)) {
    if (!axes[name]) card(name);
    const ax = axes[name], el = ax.el, st = a.status || {};
    const grew = a.points.length > 0;
    ax.points.push(...a.points);
    const cut = doc.unix_s - WINDOW_S - 1;
    while (ax.points.length && ax.points[0][1] < cut) ax.points.shift();
    const was = el.className;
    el.classList.remove("stale");
    el.classList.toggle("dead", !a.answering);
    setData(el, "answering", String(a.answering));
    setData(el, "state", a.answering ? (st.state || "") : "not_answering");
    const q = (sel) => el.querySelector(sel);
    setText(q(".banner"), a.answering ? "" :
      `piezod ${name} is not answering${a.since_ok_s !== null ? " (last answer " + a.since_ok_s.toFixed(1) + " s ago)" : ""}: ${a.error || ""} — the values below are its last, not live`);
    setDisabled(el.querySelectorAll("button.act, select.kind, input.param"), !a.answering);
    const s = q(".state"); setText(s, st.state || "—"); setClass(s, `state live ${st.state || ""}`);
    setText(q(".run"), st.run ? `${st.run.run_id} (${st.run.tick}/${st.run.ticks})` : (st.armed ? `armed ${st.armed}` : "none"));
    setText(q(".position"), fmt(st.position_nm, 2, " nm"));
    setText(q(".setpoint"), fmt(st.setpoint_nm, 2, " nm"));
    setText(q(".voltage"), fmt(st.voltage_v, 3, " V"));
    setData(q(".voltage"), "value", st.voltage_v === undefined ? "" : String(st.voltage_v));
    setText(q(".missed"), st.loop ? String(st.loop.missed) : "—");
    setText(q(".profile"), st.profile || "—");
    const f = a.last_fault;
    setText(q(".fault"), f ? `${f.code}: ${f.text || ""}${st.fault ? "" : " (cleared)"}` : "none");
    renderRuns(name, ax, a.runs || []);
    // the plot scrolls with time: drawn when a point arrived or the card's look changed (an axis with
    // no new telemetry keeps its last picture; its banner says why)
    if (grew || was !== el.className || !ax.drawn) { drawPlot(ax, doc.unix_s); ax.drawn = true; }
  }
}

function watchdog() {
  if (performance.now() - lastMsg <= SERVER_DEAD_MS) return;
  const conn = document.getElementById("conn");
  setClass(conn, "bad");
  setText(conn, lastMsg ? `panel server not answering (no update for ${((performance.now() - lastMsg) / 1000).toFixed(1)} s): nothing below is live` : "connecting…");
  setData(document.body, "server", "dead");
  for (const [name, ax] of Object.entries(axes)) {
    ax.el.classList.add("stale");
    setData(ax.el, "answering", "unknown");
    setText(ax.el.querySelector(".banner"), `the panel server is not answering: ${name}'s values below are old, not live`);
    setDisabled(ax.el.querySelectorAll("button.act, select.kind, input.param"), true);
  }
}

async function main() {
  try {
    const info = await (await fetch("/api/info")).json();
    document.getElementById("role").textContent = `acting as: ${info.role}`;
    for (const a of info.axes) if (!axes[a]) card(a);
  } catch (e) { /* the stream's watchdog says the server is not answering */ }
  document.getElementById("estop-all").addEventListener("click", () => { for (const n of Object.keys(axes)) command(n, "estop"); });
  const es = new EventSource("/api/stream");
  es.onmessage = (e) => { setData(document.body, "server", "live"); update(JSON.parse(e.data)); };
  setInterval(watchdog, 200);
}
main();
