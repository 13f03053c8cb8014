// uwb-gateway view: draws what the server pushes on /events (Server-Sent Events).
//
// The server sends at most ~30 frames a second, each with only what changed: per gateway
// the newest pose, the health figures, the body (once). This script keeps a short
// history per agent (trail and time series), and redraws on requestAnimationFrame only
// what changed, so the page runs at display rate whatever the pose rate.
//
// The 3D view is hand-written on a 2D canvas (perspective projection, orbit, zoom): a
// few dozen points and lines need no scene graph, and it works where WebGL does not
// (headless browsers, VMs, old laptops). Units on the wire: metres, seconds, µs.
"use strict";

const LIMB = "#ff8c1a";       // limbs: the test looks for this colour in the screenshot
const AGENT = "#26c6da";
const ANCHOR = "#9fb3c8";
const JOINT = "#f2f2f2";
const AXES = ["#e06666", "#6abf69", "#6f8ee8"];   // x, y, z
// Series colours, one per agent (16 before one repeats), none near the limb orange.
const PALETTE = ["#26c6da", "#ba68c8", "#9ccc65", "#f06292", "#4db6ac", "#7986cb",
                 "#e6ee9c", "#90a4ae", "#4fc3f7", "#fff176", "#ce93d8", "#a1887f",
                 "#64b5f6", "#81c784", "#b39ddb", "#f48fb1"];
const TRAIL_S = 2.0;          // trail length, s of gateway time
const SERIES_S = 20.0;        // time-series window, s
const DEFAULT_VIEW = { yaw: 0.4, pitch: 0.3, zoom: 1.0 };  // from the front-left, above

// --- errors: shown on the page and reported to the server (the tests read both) ------
const errorsBox = document.getElementById("errors");
function reportError(text) {
  errorsBox.hidden = false;
  errorsBox.textContent += text + "\n";
  try {
    fetch("/api/client-error", { method: "POST", body: String(text).slice(0, 4000) })
      .catch(() => {});
  } catch (e) { /* reporting must never throw */ }
}
window.addEventListener("error", (ev) => {
  reportError(`error: ${ev.message} at ${ev.filename}:${ev.lineno}:${ev.colno}`);
});
window.addEventListener("unhandledrejection", (ev) => {
  reportError(`unhandled rejection: ${ev.reason}`);
});
const consoleError = console.error.bind(console);
console.error = (...args) => { consoleError(...args); reportError("console.error: " + args.join(" ")); };

// --- state ------------------------------------------------------------------------------
const gateways = new Map();   // id -> panel state
let frames = 0;
let posesReceived = 0;

const fmt = (v, digits = 1, unit = "") =>
  (v === null || v === undefined || Number.isNaN(v)) ? "–" : `${Number(v).toFixed(digits)}${unit}`;

const scaled = (v, k) => (v === null || v === undefined) ? null : v * k;

function setupCanvas(canvas) {
  // Draw in device pixels so lines stay sharp; the CSS size stays fixed.
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth || canvas.width, h = canvas.clientHeight || canvas.height;
  if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
    canvas.width = Math.round(w * dpr);
    canvas.height = Math.round(h * dpr);
  }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  return { ctx, w, h };
}

function panel(id) {
  let g = gateways.get(id);
  if (g) return g;
  const node = document.getElementById("gateway-template").content.firstElementChild.cloneNode(true);
  node.dataset.gateway = id;
  node.querySelector(".gid").textContent = id;
  document.getElementById("empty")?.remove();
  const main = document.getElementById("gateways");
  const after = [...main.children].find((c) => c.dataset.gateway > id);
  main.insertBefore(node, after || null);
  g = { id, node, scene: node.querySelector("canvas.scene"), body: null, infoError: null,
        alive: null, poses: 0, rate: null, pose: null, health: null, history: new Map(),
        view: { ...DEFAULT_VIEW }, sceneDirty: true, healthDirty: true, seriesDirty: true,
        received: 0, lastPoseAt: null };
  attachOrbit(g);
  gateways.set(id, g);
  return g;
}

function onFrame(frame) {
  frames += 1;
  document.getElementById("frames").textContent = frames;
  const m = document.getElementById("malformed");
  m.textContent = `malformed ${frame.malformed}`;
  m.title = frame.last_malformed || "samples that did not follow the schema, skipped";
  m.className = frame.malformed ? "pill bad" : "";
  for (const item of frame.gateways) {
    const g = panel(item.id);
    g.alive = item.alive; g.poses = item.poses; g.rate = item.rate_hz;
    if ("body" in item) { g.body = item.body; g.infoError = item.info_error; g.sceneDirty = true; }
    if ("health" in item) g.health = item.health;
    if (item.pose) {
      addPose(g, item.pose);
      posesReceived += 1;
      g.received += 1;
      g.node.dataset.poses = g.received;
      document.getElementById("poses-received").textContent = posesReceived;
    }
    g.healthDirty = true;
  }
}

function addPose(g, pose) {
  g.pose = pose;
  g.lastPoseAt = performance.now();
  for (const a of pose.agents) {
    let h = g.history.get(a.name);
    if (!h) { h = []; g.history.set(a.name, h); }
    const p = a.valid ? a.position : null;
    h.push({ t: pose.time, p, std: a.valid ? a.std : null });
    while (h.length && h[0].t < pose.time - SERIES_S) h.shift();
  }
  g.sceneDirty = g.seriesDirty = true;
}

// --- 3D: a perspective camera orbiting the body -------------------------------------------
// Body frame (docs/body.md): x across the body, y downwards, z forwards. Displayed with
// "up" = -y, so the person stands upright.
function bodyBounds(g) {
  const pts = [];
  if (g.body) {
    for (const p of [...g.body.anchors, ...g.body.joints]) pts.push(p.position);
  }
  if (g.pose) for (const a of g.pose.agents) if (a.valid) pts.push(a.position);
  if (!pts.length) return { c: [0, 0, 0], r: 0.5 };
  const lo = [0, 1, 2].map((k) => Math.min(...pts.map((p) => p[k])));
  const hi = [0, 1, 2].map((k) => Math.max(...pts.map((p) => p[k])));
  let reach = 0;
  if (g.body) for (const a of g.body.agents) reach += a.length_m;
  const c = [0, 1, 2].map((k) => (lo[k] + hi[k]) / 2);
  const r = Math.max(0.3, ...[0, 1, 2].map((k) => (hi[k] - lo[k]) / 2), Math.min(reach, 1.0) * 0.8);
  return { c, r };
}

function camera(g, w, h) {
  if (!g.frame || !g.frameFrozen) {
    g.frame = bodyBounds(g);
    // Freeze the framing once the body and a pose are known, so the camera does not
    // follow every movement of the limbs.
    g.frameFrozen = Boolean(g.body && g.pose);
  }
  const { c, r } = g.frame;
  const v = g.view;
  const dist = (r * 3.0) / v.zoom;
  const f = Math.min(w, h);
  const cy = Math.cos(v.yaw), sy = Math.sin(v.yaw), cp = Math.cos(v.pitch), sp = Math.sin(v.pitch);
  return (p) => {
    const x = p[0] - c[0], y = -(p[1] - c[1]), z = p[2] - c[2];
    const x1 = x * cy - z * sy, z1 = x * sy + z * cy;
    const y2 = y * cp - z1 * sp, z2 = y * sp + z1 * cp;
    const depth = Math.max(dist - z2, 1e-3);
    const s = f / depth;
    return { x: w / 2 + x1 * s, y: h / 2 - y2 * s, s, depth };
  };
}

function positions(g) {
  // Every named point: anchors and joints fixed, agents from the newest pose.
  const at = new Map();
  if (g.body) for (const p of [...g.body.anchors, ...g.body.joints]) at.set(p.name, p.position);
  if (g.pose) for (const a of g.pose.agents) if (a.valid) at.set(a.name, a.position);
  return at;
}

function drawScene(g) {
  const { ctx, w, h } = setupCanvas(g.scene);
  ctx.clearRect(0, 0, w, h);
  const P = camera(g, w, h);
  const line = (a, b, color, width, dash = []) => {
    const p = P(a), q = P(b);
    ctx.strokeStyle = color; ctx.lineWidth = width; ctx.setLineDash(dash);
    ctx.beginPath(); ctx.moveTo(p.x, p.y); ctx.lineTo(q.x, q.y); ctx.stroke();
    ctx.setLineDash([]);
  };
  // Floor grid under the body (10 cm) for depth, and the body frame's axes at the origin.
  const { c, r } = g.frame;
  const floor = c[1] + r, n = Math.ceil(r / 0.1) + 1;
  for (let k = -n; k <= n; k++) {
    const u = k * 0.1;
    line([c[0] + u, floor, c[2] - n * 0.1], [c[0] + u, floor, c[2] + n * 0.1], "#232831", 1);
    line([c[0] - n * 0.1, floor, c[2] + u], [c[0] + n * 0.1, floor, c[2] + u], "#232831", 1);
  }
  for (let k = 0; k < 3; k++) {
    const e = [0, 0, 0]; e[k] = 0.08;
    line([0, 0, 0], e, AXES[k], 1.5);
  }
  ctx.font = "12px system-ui, sans-serif";
  ctx.fillStyle = "#5d6673";
  ctx.fillText("grid 10 cm · spheres: position_std · trail 2 s", 10, h - 10);
  if (!g.body) {
    ctx.fillStyle = "#8a94a3";
    ctx.fillText(g.infoError ? `body unusable: ${g.infoError}` : "fetching the body (uwb/" +
      g.id + "/info)…", 12, 20);
  }
  const at = positions(g);
  // Limbs: parent (fixed joint or agent) to agent.
  if (g.body) {
    for (const a of g.body.agents) {
      const p = at.get(a.parent), q = at.get(a.name);
      if (p && q) line(p, q, LIMB, 5);
    }
    for (const a of g.body.anchors) {
      const p = P(a.position);
      ctx.fillStyle = ANCHOR;
      ctx.fillRect(p.x - 4, p.y - 4, 8, 8);
      ctx.fillStyle = "#8a94a3";
      ctx.fillText(a.name, p.x + 7, p.y - 6);
    }
    for (const j of g.body.joints) {
      const p = P(j.position);
      ctx.fillStyle = JOINT;
      ctx.beginPath(); ctx.arc(p.x, p.y, 4.5, 0, 2 * Math.PI); ctx.fill();
    }
  }
  if (!g.pose) return;
  const tNow = g.pose.time;
  for (const a of g.pose.agents) {
    // Trail: the last TRAIL_S seconds, fading out.
    const hist = g.history.get(a.name) || [];
    let prev = null;
    for (const s of hist) {
      if (s.t < tNow - TRAIL_S || !s.p) { prev = null; continue; }
      const q = P(s.p);
      if (prev) {
        ctx.strokeStyle = AGENT;
        ctx.globalAlpha = Math.max(0.05, 1 - (tNow - s.t) / TRAIL_S) * 0.7;
        ctx.lineWidth = 1.5;
        ctx.beginPath(); ctx.moveTo(prev.x, prev.y); ctx.lineTo(q.x, q.y); ctx.stroke();
      }
      prev = q;
    }
    ctx.globalAlpha = 1;
    if (!a.valid) continue;
    const p = P(a.position);
    // Uncertainty: position_std is √trace of the covariance, a single number, so the
    // ellipsoid is a sphere of that radius; drawn as its outline and two great circles.
    if (a.std !== null && a.std !== undefined) {
      const rad = a.std;
      ctx.fillStyle = "rgba(38,198,218,0.18)";
      ctx.strokeStyle = "rgba(38,198,218,0.8)";
      ctx.lineWidth = 1;
      ctx.beginPath(); ctx.arc(p.x, p.y, Math.max(rad * p.s, 1), 0, 2 * Math.PI);
      ctx.fill(); ctx.stroke();
      for (const plane of [[0, 2], [1, 2]]) {
        ctx.beginPath();
        for (let k = 0; k <= 32; k++) {
          const ang = (k / 32) * 2 * Math.PI, e = [...a.position];
          e[plane[0]] += rad * Math.cos(ang); e[plane[1]] += rad * Math.sin(ang);
          const q = P(e);
          if (k) ctx.lineTo(q.x, q.y); else ctx.moveTo(q.x, q.y);
        }
        ctx.stroke();
      }
    }
    ctx.fillStyle = AGENT;
    ctx.beginPath(); ctx.arc(p.x, p.y, 5.5, 0, 2 * Math.PI); ctx.fill();
    ctx.fillStyle = "#d8dee6";
    ctx.fillText(a.name, p.x + 9, p.y + 4);
  }
}

function attachOrbit(g) {
  const c = g.scene;
  let drag = null;
  c.addEventListener("pointerdown", (ev) => {
    drag = { x: ev.clientX, y: ev.clientY }; c.setPointerCapture(ev.pointerId);
  });
  c.addEventListener("pointermove", (ev) => {
    if (!drag) return;
    g.view.yaw += (ev.clientX - drag.x) * 0.01;
    g.view.pitch = Math.max(-1.5, Math.min(1.5, g.view.pitch + (ev.clientY - drag.y) * 0.01));
    drag = { x: ev.clientX, y: ev.clientY };
    g.sceneDirty = true;
  });
  const end = () => { drag = null; };
  c.addEventListener("pointerup", end);
  c.addEventListener("pointercancel", end);
  c.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    g.view.zoom = Math.max(0.2, Math.min(20, g.view.zoom * Math.exp(-ev.deltaY * 0.001)));
    g.sceneDirty = true;
  }, { passive: false });
  c.addEventListener("dblclick", () => { g.view = { ...DEFAULT_VIEW }; g.sceneDirty = true; });
}

// --- health --------------------------------------------------------------------------------
function drawHealth(g) {
  const h = g.health || {};
  const alive = g.node.querySelector(".alive");
  alive.textContent = g.alive === false ? "gone" : g.alive ? "alive" : "?";
  alive.className = "alive pill " + (g.alive === false ? "bad" : g.alive ? "ok" : "wait");
  g.node.querySelector(".bodyname").textContent = g.body ? g.body.name : "";
  g.node.querySelector(".seq").textContent = g.pose ? `seq ${g.pose.seq} · ${g.pose.status}` : "";
  const ageS = g.lastPoseAt === null ? null : (performance.now() - g.lastPoseAt) / 1000;
  const hub = h.hub;
  const ranges = h.ranges || {};
  const rows = [
    ["serial", `${h.serial_state ?? "–"}${h.serial_port ? " · " + h.serial_port : ""}`,
      h.serial_state === "connected" ? "ok" : h.serial_state ? "bad" : "", h.serial_error || ""],
    ["pose rate", `${fmt(g.rate, 1, " Hz")} (hub ${fmt(h.round_rate_hz, 1, " Hz")})`, ""],
    ["serial bytes", `${fmt(scaled(h.serial_bytes_per_s, 1e-3), 1, " kB/s")} · ` +
      `${fmt(scaled(h.serial_line_use, 100), 0, " % of the line")}`,
      h.serial_line_use > 0.9 ? "bad" : "", "bytes received per second and the share of the baud rate they use"],
    ["latency p50 / p99", `${fmt(h.latency_p50_us, 0)} / ${fmt(h.latency_p99_us, 0)} µs`, ""],
    ["skipped rounds", `${h.skipped ?? "–"}${h.keeping_up === false ? " · BEHIND" : ""}`,
      h.skipped ? "warn" : "", "rounds the solver skipped to stay fresh (newest wins)"],
    ["deadline misses", `${h.deadline_misses ?? "–"}`, h.deadline_misses ? "warn" : ""],
    ["rejected ranges", `${h.rejected_ranges ?? "–"}`, h.rejected_ranges ? "warn" : "",
      Object.entries(ranges).map(([k, v]) => `${k} ${v ?? "–"}`).join(", ")],
    ["frame errors · seq gaps · reboots",
      `${h.frame_errors ?? "–"} · ${h.seq_gaps ?? "–"} · ${h.hub_reboots ?? "–"}`, ""],
    ["hub anchors", hub ? `${hub.anchors_healthy ? hub.anchors_healthy.length : "–"} / ${hub.n_anchors ?? "–"} healthy` : "–",
      hub && hub.anchors_healthy && hub.n_anchors !== null && hub.anchors_healthy.length < hub.n_anchors ? "bad" : ""],
    ["hub blinks lost · temperature", hub ? `${hub.blinks_lost ?? "–"} · ${fmt(hub.temperature_c, 1, " °C")}` : "–", ""],
    ["hub status age", hub ? fmt(hub.age_s, 1, " s") : "–", ""],
    ["poses (gateway · here)", `${g.poses} · ${g.received}`, "",
      "poses the server received · frames with a pose this page received (coalesced)"],
    ["last pose", ageS === null ? "–" : `${fmt(ageS, 1, " s")} ago`, ageS !== null && ageS > 2 ? "bad" : ""],
  ];
  const table = g.node.querySelector("table.health");
  table.replaceChildren(...rows.map(([k, v, cls, title]) => {
    const tr = document.createElement("tr");
    const th = document.createElement("th"); th.textContent = k;
    const td = document.createElement("td"); td.textContent = v;
    if (cls) td.className = cls;
    if (title) tr.title = title;
    tr.append(th, td);
    return tr;
  }));
}

// --- time series ---------------------------------------------------------------------------
function plot(canvas, series, tEnd, label, unit, zeroBased) {
  const { ctx, w, h } = setupCanvas(canvas);
  ctx.clearRect(0, 0, w, h);
  let lo = Infinity, hi = -Infinity;
  for (const s of series) for (const [, v] of s.points) { if (v < lo) lo = v; if (v > hi) hi = v; }
  if (!Number.isFinite(lo)) { lo = 0; hi = 1; }
  if (zeroBased) lo = 0;
  if (hi - lo < 1e-3) { hi += 5e-4; lo -= zeroBased ? 0 : 5e-4; }
  const pad = 16, left = 52;
  const X = (t) => left + ((t - (tEnd - SERIES_S)) / SERIES_S) * (w - left - 6);
  const Y = (v) => h - pad - ((v - lo) / (hi - lo)) * (h - 2 * pad);
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillStyle = "#8a94a3";
  ctx.fillText(label, left, 11);
  ctx.fillText(`${(hi * 100).toFixed(1)} cm`, 2, pad + 4);
  ctx.fillText(`${(lo * 100).toFixed(1)} cm`, 2, h - pad + 4);
  ctx.strokeStyle = "#232831"; ctx.lineWidth = 1;
  ctx.beginPath(); ctx.moveTo(left, Y(lo)); ctx.lineTo(w, Y(lo)); ctx.moveTo(left, Y(hi)); ctx.lineTo(w, Y(hi)); ctx.stroke();
  for (const s of series) {
    ctx.strokeStyle = s.color; ctx.lineWidth = 1.5;
    ctx.beginPath();
    let pen = false;
    for (const [t, v] of s.points) {
      if (v === null) { pen = false; continue; }
      if (pen) ctx.lineTo(X(t), Y(v)); else ctx.moveTo(X(t), Y(v));
      pen = true;
    }
    ctx.stroke();
  }
}

function drawSeries(g) {
  if (!g.pose) return;
  const tEnd = g.pose.time;
  const names = g.pose.agents.map((a) => a.name);
  const legend = g.node.querySelector(".legend");
  if (legend.dataset.names !== names.join(",")) {
    legend.dataset.names = names.join(",");
    legend.replaceChildren(document.createTextNode(`position_std (m) and position (m) over ${SERIES_S} s: `),
      ...names.map((n, k) => { const b = document.createElement("b"); b.textContent = `● ${n}`; b.style.color = PALETTE[k % PALETTE.length]; return b; }),
      ...["x", "y", "z"].map((n, k) => { const b = document.createElement("b"); b.textContent = `— ${n}`; b.style.color = AXES[k]; return b; }));
  }
  plot(g.node.querySelector("canvas.std"),
    names.map((n, k) => ({ color: PALETTE[k % PALETTE.length],
      points: (g.history.get(n) || []).map((s) => [s.t, s.std]) })),
    tEnd, "position_std", "m", true);
  const box = g.node.querySelector(".agents");
  for (const n of names) {
    let c = box.querySelector(`canvas[data-agent="${CSS.escape(n)}"]`);
    if (!c) {
      c = document.createElement("canvas");
      c.className = "pos"; c.dataset.agent = n; c.width = 476; c.height = 80;
      box.append(c);
    }
    const hist = g.history.get(n) || [];
    const last = hist.length ? hist[hist.length - 1].p : null;
    const now = last ? `  [${last.map((v) => v.toFixed(3)).join(", ")}] m` : "  (invalid)";
    plot(c, [0, 1, 2].map((k) => ({ color: AXES[k], points: hist.map((s) => [s.t, s.p ? s.p[k] : null]) })),
      tEnd, n + now, "m", false);
  }
}

// --- the loop ------------------------------------------------------------------------------
function tick() {
  for (const g of gateways.values()) {
    try {
      if (g.sceneDirty) { g.sceneDirty = false; drawScene(g); }
      if (g.seriesDirty) { g.seriesDirty = false; drawSeries(g); }
      if (g.healthDirty) { g.healthDirty = false; drawHealth(g); }
    } catch (e) {
      reportError(`draw ${g.id}: ${e && e.stack ? e.stack : e}`);
    }
  }
  requestAnimationFrame(tick);
}
// "last pose … ago" must age even when nothing arrives.
setInterval(() => { for (const g of gateways.values()) g.healthDirty = true; }, 500);

function connect() {
  const link = document.getElementById("link");
  const es = new EventSource("/events");
  es.onopen = () => { link.textContent = "live"; link.className = "pill ok"; };
  es.onerror = () => { link.textContent = "reconnecting…"; link.className = "pill wait"; };
  es.onmessage = (ev) => {
    try { onFrame(JSON.parse(ev.data)); } catch (e) { reportError(`frame: ${e && e.stack ? e.stack : e}`); }
  };
}
connect();
requestAnimationFrame(tick);
