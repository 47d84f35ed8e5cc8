// pfleet live view: plain JS, no build step, no libraries, no network but this server.
// Snapshots arrive over the WebSocket /ws (fields: docs/webview.md); the map is a canvas
// in local east/north metres with the latitude/longitude grid the server computed.
"use strict";

const PALETTE = ["#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b",
                 "#e377c2", "#7f7f7f", "#bcbd22", "#393b79", "#637939", "#8c6d31"];
const DASH = [[], [6, 4], [2, 3], [8, 3, 2, 3]];
const DASH_NAMES = ["solid", "dashed", "dotted", "dash-dot"];
const TOKEN = new URLSearchParams(location.search).get("token");
const $ = (id) => document.getElementById(id);

let snap = null;
let times = [];
const colours = {};
const filterDash = {};
const layers = { trails: true, particles: true, bearings: true, ellipses: true, truth: true, grid: true };
let filtersShown = {};
let controlsBuilt = "";

function colour(id) {
  if (!(id in colours)) colours[id] = PALETTE[Object.keys(colours).length % PALETTE.length];
  return colours[id];
}
function dash(f) {
  if (!(f in filterDash)) filterDash[f] = DASH[Object.keys(filterDash).length % DASH.length];
  return filterDash[f];
}
function fmt(x, d = 1) { return x === null || x === undefined ? "-" : Number(x).toFixed(d); }
function el(tag, text, cls) {
  const e = document.createElement(tag);
  if (text !== undefined) e.textContent = text;
  if (cls) e.className = cls;
  return e;
}
function row(cells, numeric = []) {
  const tr = document.createElement("tr");
  cells.forEach((c, i) => tr.appendChild(el("td", c, numeric.includes(i) ? "num" : "")));
  return tr;
}

// ------------------------------------------------------------------ connection
function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.onopen = () => { $("conn").textContent = "live"; };
  ws.onmessage = (ev) => {
    const s = JSON.parse(ev.data);
    if (!s.seq && s.seq !== 0) return;
    const now = performance.now();
    times.push(now);
    times = times.filter((t) => now - t < 4000);
    snap = s;
    render();
  };
  ws.onclose = () => { $("conn").textContent = "disconnected, retrying..."; setTimeout(connect, 1000); };
}

// ------------------------------------------------------------------ controls
async function send(req) {
  const headers = { "Content-Type": "application/json" };
  if (TOKEN) headers["X-Pfleet-Token"] = TOKEN;
  $("ctl-reply").textContent = "sending...";
  try {
    const r = await fetch("/api/control", { method: "POST", headers, body: JSON.stringify(req) });
    const body = await r.json();
    $("ctl-reply").textContent = body.ok ? `sent: ${body.what} (${body.ids.length} command(s); acks below)`
                                         : `refused: ${body.error}`;
  } catch (e) {
    $("ctl-reply").textContent = `failed: ${e}`;
  }
}
function selectedLinks() {
  const f = $("ctl-from").value, t = $("ctl-to").value, agents = snap ? snap.links.agents : [];
  if (f === "*" && t === "*") return ["*"];
  const out = [];
  for (const s of (f === "*" ? agents : [f]))
    for (const r of (t === "*" ? agents : [t])) if (s !== r) out.push(`${s}>${r}`);
  return out;
}
function linksText(links) { return links.length === 1 && links[0] === "*" ? "all links" : links.join(", "); }
function labelButtons() {
  const links = selectedLinks(), secs = Number($("ctl-secs").value);
  $("btn-dropout").setAttribute("aria-label", `Dropout ${linksText(links)} for ${secs} s`);
  $("btn-dropout").textContent = `Dropout ${linksText(links)} for ${secs} s`;
  $("btn-clear").setAttribute("aria-label", `Clear link loss on ${linksText(links)}`);
  $("btn-clear").textContent = `Clear link loss on ${linksText(links)}`;
  const none = links.length === 0;
  $("btn-dropout").disabled = none;
  $("btn-clear").disabled = none;
}
function buildControls(s) {
  const key = JSON.stringify([s.controls, s.links.agents, s.vehicles.map((v) => v.id)]);
  if (key === controlsBuilt) return;
  controlsBuilt = key;
  $("readonly").hidden = s.controls;
  $("ctl-body").hidden = !s.controls;
  for (const id of ["ctl-from", "ctl-to"]) {
    const sel = $(id), old = sel.value;
    sel.replaceChildren();
    sel.appendChild(new Option("all agents", "*"));
    for (const a of s.links.agents) sel.appendChild(new Option(a, a));
    if (old) sel.value = old;
  }
  labelButtons();
  const box = $("veh-ctl");
  box.replaceChildren();
  for (const v of s.vehicles) {
    if (v.role === "target") continue;
    const div = el("div", undefined, "row");
    div.appendChild(el("span", v.id));
    const acts = [
      ["Hold", `Hold ${v.id} where it is (station keep)`, { action: "vehicle", vehicle: v.id, kind: "station_keep", params: {} }],
      ["Stop", `Stop ${v.id}`, { action: "vehicle", vehicle: v.id, kind: "stop", params: {} }],
      ["Resume plan", `Resume ${v.id} mission plan`, { action: "resume", vehicle: v.id }],
    ];
    for (const [text, label, req] of acts) {
      const b = el("button", text);
      b.type = "button";
      b.setAttribute("aria-label", label);
      b.onclick = () => send(req);
      div.appendChild(b);
    }
    box.appendChild(div);
  }
}

// ------------------------------------------------------------------ tables
function render() {
  const s = snap;
  $("seq").textContent = s.seq;
  $("rate").textContent = times.length > 1 ? fmt((times.length - 1) * 1000 / (times[times.length - 1] - times[0])) : "-";
  $("mission").textContent = `mission ${s.mission}`;
  $("clock").textContent = `t = ${fmt(s.mission_time)} s · heard ${s.heard} · rejected ${s.rejected}`;
  const ls = $("linkstate");
  ls.textContent = s.windows.length ? "LINK LOSS: " + s.windows.map((w) =>
    `${w.rule} on ${w.links.join(",")} [${w.source}${w.left === null ? "" : `, ${fmt(w.left)} s left`}]`).join("; ")
    : "links: nominal";
  ls.className = s.windows.length ? "warn" : "";
  const rs = $("realstate"), real = s.real_outages || [];
  rs.hidden = real.length === 0;
  rs.textContent = real.length ? "REAL OUTAGES (sender>receiver): " + real.map((o) =>
    `${o.link} ${fmt(o.seconds, 0)} s${o.gone ? " gone" : ""}`).join("; ") : "";
  rs.className = real.length ? "warn" : "";
  const al = $("alerts"), alerts = s.alerts || [];  // what the tty view marks "!!"
  al.hidden = alerts.length === 0;
  al.textContent = alerts.map((a) => a.replace(/^!! /, "")).join(" · ");
  al.className = alerts.length ? "warn" : "";
  buildControls(s);

  const vb = $("vehicles").tBodies[0];
  vb.replaceChildren(...s.vehicles.map((v) => {
    const tr = row([v.id, v.role, fmt(v.east), fmt(v.north), fmt(v.heading_deg, 0), fmt(v.speed),
      v.mode || "?", v.armed ? "armed" : "disarmed", v.status || "-",
      v.silent ? "SILENT" : `${fmt(v.age)} s`], [2, 3, 4, 5]);
    tr.dataset.vehicle = v.id;
    tr.firstChild.style.color = v.role === "target" ? "#d62728" : colour(v.id);
    if (v.silent) tr.lastChild.className = "warn";
    return tr;
  }));
  const eb = $("estimates").tBodies[0];
  eb.replaceChildren(...s.estimates.map((e) => {
    const tr = row([e.agent, e.filter, fmt(e.east), fmt(e.north), `${fmt(e.ellipse[0])}/${fmt(e.ellipse[1])}`,
      fmt(e.error, 2), fmt(e.lambda_max, 2), e.dropout ? "DROPOUT" : "-"], [2, 3, 4, 5, 6]);
    tr.dataset.agent = e.agent;
    if (e.dropout) tr.lastChild.className = "warn";
    return tr;
  }));
  const lt = $("links");
  const agents = s.links.agents, cells = {};
  for (const c of s.links.cells) cells[`${c.from}>${c.to}`] = c;
  const head = document.createElement("tr");
  head.appendChild(el("th", "from \\ to"));
  agents.forEach((a) => head.appendChild(el("th", a)));
  const rows = [head];
  for (const a of agents) {
    const tr = document.createElement("tr");
    tr.appendChild(el("th", a));
    for (const b of agents) {
      const c = cells[`${a}>${b}`];
      if (!c) { tr.appendChild(el("td", "·")); continue; }
      const out = c.real_outage === null || c.real_outage === undefined ? "" : ` · OUT ${fmt(c.real_outage, 0)} s`;
      const td = el("td", `${fmt(c.rate)}/s · ${c.drop_pct === null ? "-" : fmt(c.drop_pct, 0) + " %"}` +
                          (c.rules.length ? ` · ${c.rules.join(",")}` : "") + out);
      td.setAttribute("aria-label", `link ${a} to ${b}`);
      td.title = "click: choose this link in the controls";
      td.onclick = () => { $("ctl-from").value = a; $("ctl-to").value = b; labelButtons(); };
      td.classList.toggle("lossy", c.rules.length > 0 || (c.drop_pct || 0) > 50);
      td.classList.toggle("real", out !== "");
      tr.appendChild(td);
    }
    rows.push(tr);
  }
  lt.replaceChildren(...rows);
  $("commands").tBodies[0].replaceChildren(...s.commands.map((c) => {
    const tr = row([c.to, c.label, String(c.sends), c.state]);
    tr.dataset.command = c.id;
    tr.dataset.state = c.state;
    return tr;
  }));
  $("events").replaceChildren(...s.events.slice().reverse().map((t) => el("li", t)));
  buildLayers(s);
  draw();
}

function buildLayers(s) {
  const box = $("layers");
  const filters = [...new Set(s.estimates.map((e) => e.filter))];
  const want = [...Object.keys(layers), ...filters.map((f) => "filter:" + f)];
  if (box.dataset.keys === want.join()) return;
  box.dataset.keys = want.join();
  box.replaceChildren(el("legend", "show"));
  for (const k of want) {
    if (k.startsWith("filter:") && !(k.slice(7) in filtersShown)) filtersShown[k.slice(7)] = true;
    const lab = el("label");
    const cb = document.createElement("input");
    cb.type = "checkbox";
    cb.checked = k.startsWith("filter:") ? filtersShown[k.slice(7)] : layers[k];
    cb.onchange = () => { if (k.startsWith("filter:")) filtersShown[k.slice(7)] = cb.checked; else layers[k] = cb.checked; draw(); };
    lab.appendChild(cb);
    lab.appendChild(document.createTextNode(" " + (k.startsWith("filter:") ? `filter ${k.slice(7)}` : k) + " "));
    box.appendChild(lab);
  }
}

// ------------------------------------------------------------------ map
function extent(s) {
  let box = null;
  const add = (e, n) => {
    if (e === null || n === null) return;
    box = box ? [Math.min(box[0], e), Math.min(box[1], n), Math.max(box[2], e), Math.max(box[3], n)] : [e, n, e, n];
  };
  if (s.area) { add(s.area.xmin, s.area.ymin); add(s.area.xmax, s.area.ymax); }
  for (const v of s.vehicles) add(v.east, v.north);
  if (!box) box = [-50, -50, 50, 50];
  const m = Math.max(box[2] - box[0], box[3] - box[1], 20) * 0.12;
  return [box[0] - m, box[1] - m, box[2] + m, box[3] + m];
}

function draw() {
  const s = snap, cv = $("map");
  if (!s) return;
  const dpr = window.devicePixelRatio || 1, W = cv.clientWidth, H = cv.clientHeight;
  if (cv.width !== W * dpr || cv.height !== H * dpr) { cv.width = W * dpr; cv.height = H * dpr; }
  const g = cv.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.clearRect(0, 0, W, H);
  const [x0, y0, x1, y1] = extent(s);
  const k = Math.min(W / (x1 - x0), H / (y1 - y0));
  const ox = (W - k * (x1 - x0)) / 2, oy = (H - k * (y1 - y0)) / 2;
  const X = (e) => ox + k * (e - x0), Y = (n) => H - oy - k * (n - y0);
  const line = (pts) => { g.beginPath(); pts.forEach(([e, n], i) => (i ? g.lineTo(X(e), Y(n)) : g.moveTo(X(e), Y(n)))); g.stroke(); };

  if (layers.grid && s.grid) {
    g.strokeStyle = "#b8c6d3"; g.lineWidth = 1; g.fillStyle = "#6a7380"; g.font = "10px sans-serif";
    const nd = Math.max(0, Math.ceil(-Math.log10(s.grid.step_deg)));
    for (const l of s.grid.lat) { line(l.line); g.fillText(`${l.deg.toFixed(nd)}°`, 4, Y(l.line[0][1]) - 3); }
    let lastX = -1e9;
    for (const l of s.grid.lon) {
      line(l.line);
      const x = X(l.line[0][0]) + 2;
      if (x - lastX > 70) { g.fillText(`${l.deg.toFixed(nd)}°`, x, 12); lastX = x; }
    }
  }
  // scale bar
  const bar = Math.pow(10, Math.floor(Math.log10((x1 - x0) / 4)));
  g.strokeStyle = "#1d232b"; g.lineWidth = 2; line([[x0 + (x1 - x0) * 0.05, y0 + (y1 - y0) * 0.05], [x0 + (x1 - x0) * 0.05 + bar, y0 + (y1 - y0) * 0.05]]);
  g.fillStyle = "#1d232b"; g.fillText(`${bar} m`, X(x0 + (x1 - x0) * 0.05), Y(y0 + (y1 - y0) * 0.05) - 4);
  if (s.area) {
    g.setLineDash([5, 4]); g.strokeStyle = "#5b6b7a"; g.lineWidth = 1;
    const a = s.area;
    line([[a.xmin, a.ymin], [a.xmax, a.ymin], [a.xmax, a.ymax], [a.xmin, a.ymax], [a.xmin, a.ymin]]);
    g.setLineDash([]);
  }
  if (layers.bearings) {
    g.lineWidth = 1;
    const L = 2 * Math.hypot(x1 - x0, y1 - y0);
    for (const b of s.bearings) {
      g.strokeStyle = colour(b.agent) + "99";
      line([[b.east, b.north], [b.east + L * Math.cos(b.bearing), b.north + L * Math.sin(b.bearing)]]);
    }
  }
  if (layers.particles) {
    for (const c of s.clouds) {
      if (filtersShown[c.filter] === false) continue;
      g.fillStyle = colour(c.agent) + "66";
      for (const [e, n] of c.points) g.fillRect(X(e) - 1, Y(n) - 1, 2.5, 2.5);
    }
  }
  if (layers.trails) {
    g.lineWidth = 1.5;
    for (const v of s.vehicles) {
      if (v.target && !layers.truth) continue;
      g.strokeStyle = (v.target ? "#d62728" : colour(v.id)) + "aa";
      if (v.trail.length > 1) line(v.trail);
    }
  }
  for (const e of s.estimates) {
    if (filtersShown[e.filter] === false || e.east === null) continue;
    const c = colour(e.agent);
    g.strokeStyle = c; g.fillStyle = c; g.lineWidth = 1.5; g.setLineDash(dash(e.filter));
    if (layers.ellipses && e.ellipse[0] !== null) {
      g.beginPath();
      g.ellipse(X(e.east), Y(e.north), Math.max(k * e.ellipse[0], 1), Math.max(k * e.ellipse[1], 1), -e.ellipse[2], 0, 2 * Math.PI);
      g.stroke();
    }
    g.setLineDash([]);
    const px = X(e.east), py = Y(e.north);
    g.beginPath(); g.moveTo(px - 5, py - 5); g.lineTo(px + 5, py + 5); g.moveTo(px - 5, py + 5); g.lineTo(px + 5, py - 5); g.stroke();
  }
  g.setLineDash([]);
  for (const v of s.vehicles) {
    if (v.east === null || (v.target && !layers.truth)) continue;
    const px = X(v.east), py = Y(v.north), h = (v.heading_deg || 0) * Math.PI / 180;
    g.save(); g.translate(px, py); g.rotate(h);
    g.beginPath(); g.moveTo(0, -11); g.lineTo(6, 7); g.lineTo(0, 4); g.lineTo(-6, 7); g.closePath();
    g.fillStyle = v.target ? "#d62728" : colour(v.id);
    g.globalAlpha = v.silent ? 0.35 : 1; g.fill();
    g.lineWidth = v.armed ? 2 : 1; g.strokeStyle = v.armed ? "#111" : "#fff"; g.stroke();
    g.restore();
    g.fillStyle = "#1d232b"; g.font = "11px sans-serif";
    g.fillText(`${v.id}${v.target ? " (truth)" : ""} ${v.mode || ""}${v.armed ? "" : " disarmed"}${v.silent ? " SILENT" : ""}`, px + 9, py - 8);
  }
  const legend = $("legend");
  const items = s.estimates.map((e) => e.filter).filter((f, i, a) => a.indexOf(f) === i)
    .map((f) => `${f}: ${DASH_NAMES[DASH.indexOf(dash(f))]}`);
  legend.textContent = `△ vehicle (heading; bold = armed) · red = target (truth) · × estimate with 2σ ellipse ` +
    `(${items.join(", ")}) · dots = gossiped particles · lines = bearings · dashed box = search area`;
}

window.addEventListener("resize", draw);
window.addEventListener("DOMContentLoaded", () => {
  for (const id of ["ctl-from", "ctl-to", "ctl-secs"]) $(id).addEventListener("input", labelButtons);
  $("btn-dropout").onclick = () => send({ action: "dropout", links: selectedLinks(), seconds: Number($("ctl-secs").value) });
  $("btn-clear").onclick = () => send({ action: "clear", links: selectedLinks() });
  connect();
});
