// haskond view: map, robots and legend from the server's event stream (docs/view.md).
// Plain JavaScript, no library, nothing fetched but this server's own URLs.
"use strict";

(function () {
  const STALE_S = 3 * 2.0 + 1; // three missed stats ticks (server TICK_S = 2 s)
  const ROBOT_STALE_S = 10;     // a robot without a pose this long is greyed
  const canvas = document.getElementById("map");
  const ctx = canvas.getContext("2d");
  const tbody = document.querySelector("#legend tbody");
  const table = document.getElementById("legend");
  const conn = document.getElementById("conn");
  const robots = new Map(); // id -> {row, trail, truthTrail, particles, seenAt}
  let layer = { bounds: null, landmarks: [], aps: [], floorplan: null, allow_initialpose: false };
  let trailLen = 200;
  let stats = {};
  let lastEventAt = 0;
  let view = null; // {cx, cy (m, canvas centre), scale (CSS px per m)}
  let userMoved = false;
  let scheduled = false;
  let plan = null; // the floor-plan Image once loaded
  let placing = null; // initial pose tool: null, {stage: "armed"} or {x, y, u, v, du, dv}

  const now = () => performance.now() / 1000;
  const fmt = (v, d) => (v === null || v === undefined || !isFinite(v) ? "–" : Number(v).toFixed(d));

  // -- transform -----------------------------------------------------------------------------
  function size() {
    return { w: canvas.clientWidth, h: canvas.clientHeight };
  }
  function extent() {
    if (layer.bounds) return layer.bounds.slice();
    let b = null;
    for (const r of robots.values()) {
      if (r.row.x === undefined) continue;
      if (!b) b = [r.row.x, r.row.y, r.row.x, r.row.y];
      b = [Math.min(b[0], r.row.x), Math.min(b[1], r.row.y), Math.max(b[2], r.row.x), Math.max(b[3], r.row.y)];
    }
    if (!b) return [0, 0, 10, 10];
    const pad = Math.max(2, 0.1 * Math.max(b[2] - b[0], b[3] - b[1]));
    return [b[0] - pad, b[1] - pad, b[2] + pad, b[3] + pad];
  }
  function fit() {
    const { w, h } = size();
    const b = extent();
    const bw = Math.max(b[2] - b[0], 1e-3), bh = Math.max(b[3] - b[1], 1e-3);
    view = { cx: (b[0] + b[2]) / 2, cy: (b[1] + b[3]) / 2, scale: 0.92 * Math.min(w / bw, h / bh) };
    userMoved = false;
    publishTransform();
  }
  // metres -> CSS pixels of the canvas (y up in metres, down on the screen)
  function toCanvas(x, y) {
    const { w, h } = size();
    return [w / 2 + (x - view.cx) * view.scale, h / 2 - (y - view.cy) * view.scale];
  }
  function toMetres(u, v) {
    const { w, h } = size();
    return [view.cx + (u - w / 2) / view.scale, view.cy - (v - h / 2) / view.scale];
  }
  function publishTransform() {
    // u = origin_u + x * scale, v = origin_v - y * scale (CSS px): what the tests read
    const [u0, v0] = toCanvas(0, 0);
    canvas.dataset.scale = String(view.scale);
    canvas.dataset.originU = String(u0);
    canvas.dataset.originV = String(v0);
  }

  // -- drawing (on demand: once per animation frame after a change) -----------------------------
  function request() {
    if (scheduled) return;
    scheduled = true;
    requestAnimationFrame(draw);
  }
  function resize() {
    const dpr = window.devicePixelRatio || 1;
    const { w, h } = size();
    canvas.width = Math.round(w * dpr);
    canvas.height = Math.round(h * dpr);
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    if (!userMoved) fit();
    request();
  }
  function gridStep() {
    let step = 1;
    while (step * view.scale < 12) step *= 5;
    return step;
  }
  function drawGrid() {
    const { w, h } = size();
    const [x0, y1] = toMetres(0, 0), [x1, y0] = toMetres(w, h);
    const step = gridStep();
    ctx.lineWidth = 1;
    ctx.strokeStyle = "#e6e6e6";
    ctx.beginPath();
    for (let x = Math.ceil(x0 / step) * step; x <= x1; x += step) {
      const u = Math.round(toCanvas(x, 0)[0]) + 0.5;
      ctx.moveTo(u, 0); ctx.lineTo(u, h);
    }
    for (let y = Math.ceil(y0 / step) * step; y <= y1; y += step) {
      const v = Math.round(toCanvas(0, y)[1]) + 0.5;
      ctx.moveTo(0, v); ctx.lineTo(w, v);
    }
    ctx.stroke();
    ctx.fillStyle = "#999";
    ctx.font = "11px sans-serif";
    for (let x = Math.ceil(x0 / step) * step; x <= x1; x += step) {
      ctx.fillText(String(+x.toFixed(3)), toCanvas(x, 0)[0] + 2, h - 4);
    }
    for (let y = Math.ceil(y0 / step) * step; y <= y1; y += step) {
      ctx.fillText(String(+y.toFixed(3)), 2, toCanvas(0, y)[1] - 2);
    }
  }
  function drawPlan() {
    const fp = layer.floorplan;
    if (!plan || !fp) return;
    // the image's pixel (u, v) is the metre point ((u - ou) / s, (ov - v) / s)
    const [u, v] = toCanvas(-fp.origin_px[0] / fp.px_per_m, fp.origin_px[1] / fp.px_per_m);
    const k = view.scale / fp.px_per_m;
    ctx.globalAlpha = 0.6;
    ctx.drawImage(plan, u, v, plan.naturalWidth * k, plan.naturalHeight * k);
    ctx.globalAlpha = 1;
  }
  function drawLayer() {
    if (layer.bounds) {
      const [a, b] = toCanvas(layer.bounds[0], layer.bounds[3]);
      const [c, d] = toCanvas(layer.bounds[2], layer.bounds[1]);
      ctx.strokeStyle = "#888";
      ctx.lineWidth = 1;
      ctx.strokeRect(a, b, c - a, d - b);
    }
    ctx.fillStyle = "#aaa";
    for (const [x, y] of layer.landmarks) {
      const [u, v] = toCanvas(x, y);
      ctx.fillRect(u - 1.5, v - 1.5, 3, 3);
    }
    for (const ap of layer.aps) {
      const [u, v] = toCanvas(ap.x, ap.y);
      if (ap.sigma_m) {
        ctx.strokeStyle = "rgba(0, 90, 200, 0.35)";
        ctx.beginPath(); ctx.arc(u, v, 2 * ap.sigma_m * view.scale, 0, 2 * Math.PI); ctx.stroke();
      }
      ctx.fillStyle = "#005ac8";
      ctx.beginPath(); ctx.moveTo(u, v - 7); ctx.lineTo(u - 6, v + 5); ctx.lineTo(u + 6, v + 5); ctx.closePath(); ctx.fill();
      ctx.font = "10px sans-serif";
      ctx.fillText(ap.bssid.slice(-5), u + 7, v + 4);
    }
  }
  function polyline(points, style, dash) {
    if (points.length < 2) return;
    ctx.strokeStyle = style;
    ctx.lineWidth = 1.5;
    ctx.setLineDash(dash || []);
    ctx.beginPath();
    points.forEach(([x, y], i) => {
      const [u, v] = toCanvas(x, y);
      if (i) ctx.lineTo(u, v); else ctx.moveTo(u, v);
    });
    ctx.stroke();
    ctx.setLineDash([]);
  }
  function drawRobot(r) {
    const row = r.row;
    if (row.x === undefined) return;
    const faded = row.state === "offline" || now() - r.seenAt > ROBOT_STALE_S;
    ctx.globalAlpha = faded ? 0.4 : 1;
    if (r.particles) {
      ctx.fillStyle = row.colour;
      ctx.globalAlpha *= 0.35;
      const xs = r.particles.x, ys = r.particles.y;
      for (let i = 0; i < xs.length; i++) {
        const [u, v] = toCanvas(xs[i], ys[i]);
        ctx.fillRect(u - 1, v - 1, 2, 2);
      }
      ctx.globalAlpha = faded ? 0.4 : 1;
    }
    polyline(r.truthTrail, "#444", [4, 4]);
    polyline(r.trail, row.colour + "99");
    const [u, v] = toCanvas(row.x, row.y);
    const [a, b, angle] = row.ellipse;
    ctx.strokeStyle = row.colour;
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    ctx.ellipse(u, v, Math.max(a * view.scale, 0.5), Math.max(b * view.scale, 0.5), -angle, 0, 2 * Math.PI);
    ctx.stroke();
    if (row.truth) {
      const [tu, tv] = toCanvas(row.truth.x, row.truth.y);
      ctx.strokeStyle = "#222";
      ctx.lineWidth = 2;
      ctx.beginPath(); ctx.arc(tu, tv, 7, 0, 2 * Math.PI); ctx.stroke();
      ctx.beginPath(); ctx.moveTo(tu, tv);
      ctx.lineTo(tu + 14 * Math.cos(row.truth.theta), tv - 14 * Math.sin(row.truth.theta)); ctx.stroke();
    }
    // the pose: a filled disc at (x, y) and an arrow along theta (REP-103: from +x, ccw)
    const du = Math.cos(row.theta), dv = -Math.sin(row.theta);
    ctx.fillStyle = row.colour;
    ctx.strokeStyle = row.colour;
    ctx.lineWidth = 3;
    ctx.beginPath(); ctx.moveTo(u, v); ctx.lineTo(u + 22 * du, v + 22 * dv); ctx.stroke();
    ctx.beginPath();
    ctx.moveTo(u + 28 * du, v + 28 * dv);
    ctx.lineTo(u + 18 * du - 6 * dv, v + 18 * dv + 6 * du);
    ctx.lineTo(u + 18 * du + 6 * dv, v + 18 * dv - 6 * du);
    ctx.closePath(); ctx.fill();
    ctx.beginPath(); ctx.arc(u, v, 7, 0, 2 * Math.PI); ctx.fill();
    ctx.font = "12px sans-serif";
    ctx.fillText(row.id, u + 10, v + 18);
    ctx.globalAlpha = 1;
  }
  function drawPlacing() {
    if (!placing || placing.u === undefined) return;
    ctx.strokeStyle = "#000";
    ctx.lineWidth = 2;
    ctx.beginPath(); ctx.arc(placing.u, placing.v, 8, 0, 2 * Math.PI); ctx.stroke();
    ctx.beginPath(); ctx.moveTo(placing.u, placing.v); ctx.lineTo(placing.du, placing.dv); ctx.stroke();
  }
  let draws = 0; // frames drawn: the tests check that an idle page does not redraw
  function draw() {
    scheduled = false;
    draws += 1;
    if (!view) fit();
    const { w, h } = size();
    ctx.clearRect(0, 0, w, h);
    drawPlan();
    drawGrid();
    drawLayer();
    for (const r of robots.values()) drawRobot(r);
    drawPlacing();
  }

  // -- legend ----------------------------------------------------------------------------------
  function cell(tr, cls, text) {
    let td = tr.querySelector("td." + cls);
    if (!td) { td = document.createElement("td"); td.className = cls; tr.appendChild(td); }
    if (td.textContent !== text) td.textContent = text;
    return td;
  }
  function legendRow(r) {
    const row = r.row;
    let tr = document.getElementById("row-" + row.id);
    if (!tr) {
      tr = document.createElement("tr");
      tr.id = "row-" + row.id;
      tr.dataset.robot = row.id;
      const sw = document.createElement("td");
      sw.className = "c-colour";
      sw.innerHTML = '<span class="swatch"></span>';
      tr.appendChild(sw);
      tbody.appendChild(tr);
      const opt = document.createElement("option");
      opt.value = opt.textContent = row.id;
      document.getElementById("ip-robot").appendChild(opt);
    }
    tr.querySelector(".swatch").style.background = row.colour;
    tr.dataset.colour = row.colour;
    cell(tr, "c-id", row.id);
    cell(tr, "c-state", row.state);
    cell(tr, "c-x", fmt(row.x, 2));
    cell(tr, "c-y", fmt(row.y, 2));
    cell(tr, "c-theta", fmt(row.theta_deg, 1));
    cell(tr, "c-r95", fmt(row.r95_m, 2));
    cell(tr, "c-age", fmt(row.scan_age_s, 1));
    cell(tr, "c-err truth-col", row.truth ? fmt(row.truth.error_m, 2) : "–");
    if (row.truth) table.classList.add("has-truth");
    tr.className = row.state + (now() - r.seenAt > ROBOT_STALE_S ? " stale" : "");
  }
  function showStats() {
    const n = stats.malformed || 0;
    const bad = document.getElementById("bad");
    bad.textContent = "malformed: " + n;
    bad.className = n ? "some" : "";
    bad.dataset.count = String(n);
    document.getElementById("lasterr").textContent = stats.last_error || "";
    const m = document.getElementById("mqtt");
    m.textContent = stats.mqtt_connected === null || stats.mqtt_connected === undefined ? "replay"
      : stats.mqtt_connected ? "MQTT connected" : "MQTT disconnected";
    document.getElementById("ip-tools").hidden = !(layer.allow_initialpose && stats.allow_initialpose);
  }
  function setConn(state, text) {
    conn.dataset.state = state;
    conn.textContent = text;
  }

  // -- events ----------------------------------------------------------------------------------
  function onPose(row, trail, truthTrail) {
    let r = robots.get(row.id);
    if (!r) { r = { row, trail: [], truthTrail: [], particles: null, seenAt: now() }; robots.set(row.id, r); }
    const moved = row.seq !== r.row.seq || row.x !== r.row.x || row.y !== r.row.y;
    r.row = row;
    if (trail) { r.trail = trail; r.truthTrail = truthTrail || []; }
    else if (row.x !== undefined && moved) {
      r.trail.push([row.x, row.y]);
      if (r.trail.length > trailLen) r.trail.shift();
      if (row.truth) {
        r.truthTrail.push([row.truth.x, row.truth.y]);
        if (r.truthTrail.length > trailLen) r.truthTrail.shift();
      }
    }
    if (row.x !== undefined) r.seenAt = now();
    legendRow(r);
    return r;
  }
  function connect() {
    const es = new EventSource("events"); // retries by itself (the server says retry: 1 s)
    es.addEventListener("open", () => setConn("live", "live"));
    es.addEventListener("error", () => setConn("reconnecting", "reconnecting…"));
    es.addEventListener("snapshot", (e) => {
      const d = JSON.parse(e.data);
      lastEventAt = now();
      trailLen = d.trail_len;
      robots.clear();
      tbody.textContent = "";
      document.getElementById("ip-robot").textContent = "";
      for (const row of d.robots) {
        const r = onPose(row, row.trail, row.truth_trail);
        if (row.particles) r.particles = row.particles;
      }
      stats = d.stats;
      showStats();
      if (!userMoved) fit();
      request();
    });
    es.addEventListener("pose", (e) => {
      lastEventAt = now();
      const first = !robots.has(JSON.parse(e.data).id);
      onPose(JSON.parse(e.data));
      if (first && !layer.bounds && !userMoved) fit();
      request();
    });
    es.addEventListener("particles", (e) => {
      lastEventAt = now();
      const d = JSON.parse(e.data);
      const r = robots.get(d.robot);
      if (r) { r.particles = d; request(); }
    });
    es.addEventListener("stats", (e) => {
      lastEventAt = now();
      stats = JSON.parse(e.data);
      showStats();
    });
  }
  // once a second: staleness only (no drawing unless something turned stale)
  setInterval(() => {
    const age = now() - lastEventAt;
    if (lastEventAt && age > STALE_S && conn.dataset.state === "live") {
      setConn("stale", "stale: nothing for " + age.toFixed(0) + " s");
    }
    for (const r of robots.values()) {
      const stale = now() - r.seenAt > ROBOT_STALE_S;
      const tr = document.getElementById("row-" + r.row.id);
      if (tr && tr.classList.contains("stale") !== stale) { legendRow(r); request(); }
    }
  }, 1000);
  document.addEventListener("visibilitychange", () => { if (!document.hidden) request(); });
  window.addEventListener("resize", resize);
  window.rfkonView = {
    toCanvas, toMetres, robots, fit,
    get stats() { return stats; },
    get draws() { return draws; },
  };

  // -- pan, zoom, initial pose -------------------------------------------------------------------
  let drag = null;
  canvas.addEventListener("mousedown", (e) => {
    if (placing) {
      placing = { u: e.offsetX, v: e.offsetY, du: e.offsetX, dv: e.offsetY };
      request();
      return;
    }
    drag = { u: e.offsetX, v: e.offsetY, cx: view.cx, cy: view.cy };
  });
  canvas.addEventListener("mousemove", (e) => {
    if (placing && placing.u !== undefined) {
      placing.du = e.offsetX; placing.dv = e.offsetY; request();
    } else if (drag) {
      view.cx = drag.cx - (e.offsetX - drag.u) / view.scale;
      view.cy = drag.cy + (e.offsetY - drag.v) / view.scale;
      userMoved = true; publishTransform(); request();
    }
  });
  window.addEventListener("mouseup", () => {
    drag = null;
    if (placing && placing.u !== undefined) finishPlacing();
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    const [x, y] = toMetres(e.offsetX, e.offsetY);
    view.scale *= Math.exp(-e.deltaY * 0.0015);
    const [x2, y2] = toMetres(e.offsetX, e.offsetY);
    view.cx += x - x2; view.cy += y - y2;
    userMoved = true; publishTransform(); request();
  }, { passive: false });
  document.getElementById("fit").addEventListener("click", () => { fit(); request(); });
  document.getElementById("ip-tool").addEventListener("click", () => {
    placing = { stage: "armed" };
    canvas.classList.add("placing");
    document.getElementById("hint").hidden = false;
  });
  window.addEventListener("keydown", (e) => { if (e.key === "Escape") endPlacing(); });
  function endPlacing() {
    placing = null;
    canvas.classList.remove("placing");
    document.getElementById("hint").hidden = true;
    request();
  }
  function finishPlacing() {
    const p = placing;
    const robot = document.getElementById("ip-robot").value;
    const [x, y] = toMetres(p.u, p.v);
    const theta = Math.hypot(p.du - p.u, p.dv - p.v) > 5 ? Math.atan2(-(p.dv - p.v), p.du - p.u) : 0;
    const text = "Publish an initial pose for " + robot + ": x = " + x.toFixed(2) + " m, y = " +
      y.toFixed(2) + " m, theta = " + (theta * 180 / Math.PI).toFixed(0) +
      " deg?\nThe robot's filter re-draws its particles around it.";
    endPlacing();
    if (!robot || !window.confirm(text)) return;
    fetch("initialpose", {
      method: "POST",
      headers: { "Content-Type": "application/json", "X-Rfkon-View": "1" },
      body: JSON.stringify({ robot, x, y, theta }),
    }).then((r) => r.text().then((t) => { if (!r.ok) window.alert("not published: " + t); }));
  }

  // -- start -----------------------------------------------------------------------------------
  fetch("map.json").then((r) => r.json()).then((m) => {
    layer = m;
    document.getElementById("title").textContent = m.title || "haskond view";
    if (m.floorplan) {
      const img = new Image();
      img.onload = () => { plan = img; request(); };
      img.src = m.floorplan.url.replace(/^\//, "");
    }
  }).catch(() => {}).finally(() => {
    resize();
    connect();
  });
})();
