// pointd dashboard: draws the bus's state (docs/bus.md) on a top-down map of {H}.
// No framework: the server streams `state` and `event` as server-sent events.
"use strict";

const SVG = "http://www.w3.org/2000/svg";
const TRAIL = 400;            // points kept per trail
const EVENTS = 200;           // events kept in the log
const COLORS = ["#1f77b4", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf"];
const trails = {};            // name -> [[x, y], ...] in {H}
const color = {};
let hello = null;
let lastState = 0;            // performance.now() of the newest state

if (document.getElementById("login")) {
  document.getElementById("failed").hidden = !location.search.includes("failed");
} else {
  start();
}

function $(id) { return document.getElementById(id); }
function el(tag, attrs, parent) {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}
// {H}: x forward, y left, seen from above with x up the screen.
function sx(p) { return -p[1]; }
function sy(p) { return -p[0]; }
function fmt(v, d = 2) { return typeof v === "number" ? v.toFixed(d) : "-"; }
function pct(b) { return b && typeof b.fraction === "number" ? Math.round(b.fraction * 100) + "%" : "-"; }
function link(l) { return l ? l.state : "-"; }
function colorOf(name) {
  if (!(name in color)) color[name] = COLORS[Object.keys(color).length % COLORS.length];
  return color[name];
}

function toH(robot, estimate) {
  const T = robot.frame ? robot.frame.T_hr : estimate;
  if (!robot.pose || !T || T.length !== 4) return null;
  const [x, y, z, yaw] = T;
  const [px, py, pz] = robot.pose.position;
  const c = Math.cos(yaw), s = Math.sin(yaw);
  return [c * px - s * py + x, s * px + c * py + y, pz + z];
}

async function start() {
  const r = await fetch("/api/hello");
  if (r.status === 401) { location.href = "/login"; return; }
  hello = await r.json();
  $("node").textContent = hello.node;
  $("who").textContent = hello.logins ? `${hello.user} (${hello.role})` : "view only (no logins configured)";
  $("logout").hidden = !hello.logins;
  const estop = $("estop");
  estop.disabled = hello.role !== "operator";
  estop.title = estop.disabled ? "only operators may stop robots" : "stop every robot now";
  estop.addEventListener("click", onEstop);
  drawStatic();
  const es = new EventSource("/api/stream");
  es.addEventListener("error", () => { $("conn").textContent = "dashboard unreachable, retrying"; $("conn").className = "bad"; });
  es.addEventListener("state", (m) => { lastState = performance.now(); drawState(JSON.parse(m.data)); });
  setInterval(liveness, 500);
  liveness();
  es.addEventListener("event", (m) => addEvent(JSON.parse(m.data)));
  // each (re)connection starts with the trails, then the event backlog: start the log afresh
  es.addEventListener("trails", (m) => { $("events").replaceChildren(); for (const [n, t] of Object.entries(JSON.parse(m.data))) trails[n] = t; });
}

// "live" only while states arrive: a stopped daemon must not look like a quiet one.
function liveness() {
  const age = (performance.now() - lastState) / 1000;
  const conn = $("conn");
  if (lastState && age < 2) { conn.textContent = "live"; conn.className = "ok"; }
  else if (!conn.textContent.startsWith("dashboard")) {
    conn.textContent = lastState ? `no state for ${age.toFixed(0)} s: is pointd running?` : "waiting for pointd";
    conn.className = "bad";
  }
}

function drawStatic() {
  const g = hello.geofence, m = 0.5;
  const map = $("map");
  map.setAttribute("viewBox", [-g.max[1] - m, -g.max[0] - m, g.max[1] - g.min[1] + 2 * m, g.max[0] - g.min[0] + 2 * m].join(" "));
  const fence = $("geofence");
  fence.setAttribute("x", -g.max[1]); fence.setAttribute("y", -g.max[0]);
  fence.setAttribute("width", g.max[1] - g.min[1]); fence.setAttribute("height", g.max[0] - g.min[0]);
  const ko = $("keepout");
  ko.setAttribute("cx", 0); ko.setAttribute("cy", 0); ko.setAttribute("r", hello.keep_out_radius);
  const grid = $("grid");
  for (let v = Math.ceil(g.min[0]); v <= g.max[0]; v++) el("line", { x1: -g.max[1], x2: -g.min[1], y1: -v, y2: -v }, grid);
  for (let v = Math.ceil(g.min[1]); v <= g.max[1]; v++) el("line", { y1: -g.max[0], y2: -g.min[0], x1: -v, x2: -v }, grid);
}

function trail(name, p) {
  const t = (trails[name] = trails[name] || []);
  const last = t[t.length - 1];
  if (!last || Math.hypot(last[0] - p[0], last[1] - p[1]) > 0.01) t.push([p[0], p[1]]);
  if (t.length > TRAIL) t.shift();
  return t;
}

function drawState(s) {
  const marks = $("marks"), trailsG = $("trails"), rays = $("rays");
  marks.replaceChildren(); trailsG.replaceChildren(); rays.replaceChildren();
  for (const [name, u] of Object.entries(s.users || {})) {
    const o = u.ray ? u.ray.origin : [0, 0, 0];
    el("circle", { class: "user", cx: sx(o), cy: sy(o), r: 0.15, "data-user": name }, marks);
    el("text", { class: "label", x: sx(o) + 0.2, y: sy(o) + 0.1 }, marks).textContent = name;
    if (u.target) {
      el("line", { class: "ray", x1: sx(o), y1: sy(o), x2: sx(u.target), y2: sy(u.target) }, rays);
      el("circle", { class: "target", cx: sx(u.target), cy: sy(u.target), r: 0.12, stroke: "#333", "data-target": name }, marks);
    }
  }
  for (const [name, r] of Object.entries(s.robots || {})) {
    let p = toH(r);
    const loc = (s.localization || {})[name];
    if (!p && loc && loc.estimate) {  // localizing: where the newest estimate puts it
      const q = toH(r, loc.estimate);
      if (q) {
        el("circle", { class: "robot estimate", cx: sx(q), cy: sy(q), r: 0.18, "data-estimate": name }, marks);
        el("text", { class: "label", x: sx(q) + 0.22, y: sy(q) - 0.15 }, marks).textContent = `${name}? ${fmt(loc.residual_deg, 1)}°`;
      }
    }
    if (!p) continue;
    const t = trail(name, p);
    el("polyline", { class: "trail", stroke: colorOf(name), points: t.map((q) => `${sx(q)},${sy(q)}`).join(" ") }, trailsG);
    const dot = el("circle", { class: "robot", cx: sx(p), cy: sy(p), r: 0.18, fill: colorOf(name), "data-robot": name, "data-state": r.state }, marks);
    dot.appendChild(document.createElementNS(SVG, "title")).textContent = `${name}: ${r.state}, z ${fmt(p[2])} m`;
    el("text", { class: "label", x: sx(p) + 0.22, y: sy(p) - 0.15 }, marks).textContent = `${name} ${fmt(p[2], 1)} m`;
  }
  rows("robots", Object.entries(s.robots || {}).map(([n, r]) => {
    const p = toH(r);
    return [n, r.state, r.flight_state, link(r.link), pct(r.battery), r.owner || "-", p ? p.map((v) => fmt(v)).join(", ") : "not localized"];
  }));
  rows("users", Object.entries(s.users || {}).map(([n, u]) => [n, u.state + (u.stale ? " (stale)" : ""), u.workspace || "-", u.engaged_robot || "-", link(u.link), pct(u.battery)]));
  rows("localization", Object.entries(s.localization || {}).map(([n, l]) => {
    const r = (s.robots || {})[n] || {};
    const progress = r.state === "localizing" ? `flying ${r.pattern || "pattern"}` : (r.frame ? "frame known" : "not localized");
    const result = l.estimate ? (l.good_enough ? "good" : "not yet good") : "-";
    return [n, progress, l.residual_deg == null ? "-" : fmt(l.residual_deg, 1) + "°", l.estimate ? l.estimate.map((v) => fmt(v)).join(", ") : "-", result];
  }));
}

function rows(id, data) {
  const body = $(id).tBodies[0];
  body.replaceChildren(...data.map((cells) => {
    const tr = document.createElement("tr");
    tr.dataset.name = cells[0];
    for (const c of cells) tr.appendChild(document.createElement("td")).textContent = c;
    return tr;
  }));
}

function addEvent(e) {
  const li = document.createElement("li");
  li.dataset.kind = e.kind;
  const data = Object.entries(e.data || {}).map(([k, v]) => `${k}=${typeof v === "object" ? JSON.stringify(v) : v}`).join(" ");
  li.textContent = `${fmt(e.t, 2)} ${e.kind} ${data}`;
  if (e.kind === "emergency_stop" || e.kind === "refused" || e.kind.endsWith("failed")) li.className = "bad";
  const log = $("events");
  log.prepend(li);
  while (log.children.length > EVENTS) log.lastChild.remove();
}

async function onEstop() {
  const out = $("estop-result");
  out.textContent = "stopping...";
  try {
    const r = await fetch("/api/estop", { method: "POST", headers: { "Content-Type": "application/json" }, body: "{}" });
    const reply = await r.json();
    out.textContent = reply.ok ? `stopped: ${(reply.result.robots || []).join(", ")}` : reply.error;
    out.className = reply.ok ? "ok" : "bad";
  } catch (err) {
    out.textContent = `no answer from the dashboard: ${err}`;
    out.className = "bad";
  }
}
