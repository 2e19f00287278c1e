// The live view: the map with particles, estimate and GNSS fixes; the status; the camera; the controls.
"use strict";
(() => {
  const $ = (id) => document.getElementById(id);
  const canvas = $("map"), ctx = canvas.getContext("2d");
  const msg = $("control-message");
  let map = null, status = null, gnss = [], view = null, follow = false, drag = null;

  // -- map frame <-> canvas pixels (north up, equal scale) ---------------------------------------
  function fitView(x0, y0, x1, y1) {
    const pad = 2, w = canvas.width, h = canvas.height;
    const s = Math.min(w / (x1 - x0 + 2 * pad), h / (y1 - y0 + 2 * pad));
    view = { s, cx: (x0 + x1) / 2, cy: (y0 + y1) / 2 };
  }
  function toPx(x, y) { return [canvas.width / 2 + (x - view.cx) * view.s, canvas.height / 2 - (y - view.cy) * view.s]; }
  function toMap(px, py) { return [view.cx + (px - canvas.width / 2) / view.s, view.cy - (py - canvas.height / 2) / view.s]; }
  function eventPx(ev) {
    const r = canvas.getBoundingClientRect();
    return [(ev.clientX - r.left) * canvas.width / r.width, (ev.clientY - r.top) * canvas.height / r.height];
  }

  function draw() {
    if (!map || !view) return;
    if (follow && status && status.x_m !== null) { view.cx = status.x_m; view.cy = status.y_m; }
    ctx.fillStyle = "#050505"; ctx.fillRect(0, 0, canvas.width, canvas.height);
    const r = Math.max(1.5, Math.min(5, view.s * 0.12));
    for (const t of map.trees) {
      const [px, py] = toPx(t[0], t[1]);
      ctx.fillStyle = "#2bd94f"; ctx.beginPath(); ctx.arc(px, py, r, 0, 2 * Math.PI); ctx.fill();
      if (t[5]) { ctx.strokeStyle = "#ffd400"; ctx.lineWidth = 2; ctx.beginPath(); ctx.arc(px, py, r + 3, 0, 2 * Math.PI); ctx.stroke(); }
    }
    ctx.fillStyle = "#b0b0b0";
    for (const p of map.posts) { const [px, py] = toPx(p[0], p[1]); ctx.fillRect(px - r, py - r, 2 * r, 2 * r); }
    ctx.fillStyle = "#ffffff"; ctx.font = `${Math.max(11, Math.min(16, view.s * 0.6))}px system-ui`;
    for (const row of map.rows) { const [px, py] = toPx(row.label_xy_m[0] - 1.5, row.label_xy_m[1]); ctx.fillText(String(row.row), px - 10, py + 4); }
    if ($("show-gnss").checked) {
      ctx.fillStyle = "#4aa3ff";
      for (const g of gnss) { const [px, py] = toPx(g[0], g[1]); ctx.fillRect(px - 2, py - 2, 4, 4); }
    }
    if (status && $("show-particles").checked && status.particles_xyh) {
      ctx.fillStyle = "rgba(255, 60, 60, 0.8)";
      for (const p of status.particles_xyh) { const [px, py] = toPx(p[0], p[1]); ctx.fillRect(px - 1, py - 1, 2.5, 2.5); }
    }
    if (status && status.x_m !== null) {
      const [px, py] = toPx(status.x_m, status.y_m);
      const sx = Math.max(4, 2 * status.sd_x_m * view.s), sy = Math.max(4, 2 * status.sd_y_m * view.s);
      ctx.strokeStyle = status.converged ? "#3cff6e" : "#ffd400"; ctx.lineWidth = 3;
      ctx.beginPath(); ctx.ellipse(px, py, sx, sy, 0, 0, 2 * Math.PI); ctx.stroke();
      const h = status.heading_rad, L = 22;
      ctx.beginPath(); ctx.moveTo(px, py); ctx.lineTo(px + L * Math.cos(h), py - L * Math.sin(h)); ctx.stroke();
      canvas.dataset.estimateX = status.x_m.toFixed(3); canvas.dataset.estimateY = status.y_m.toFixed(3);
    }
    if (drag) {
      ctx.strokeStyle = "#ffd400"; ctx.setLineDash([8, 5]); ctx.lineWidth = 2;
      ctx.strokeRect(Math.min(drag.a[0], drag.b[0]), Math.min(drag.a[1], drag.b[1]), Math.abs(drag.b[0] - drag.a[0]), Math.abs(drag.b[1] - drag.a[1]));
      ctx.setLineDash([]);
    }
  }

  // -- status -------------------------------------------------------------------------------------
  const fmt = (v, d) => (v === null || v === undefined) ? "–" : Number(v).toFixed(d);
  function showStatus(s) {
    status = s;
    $("where").textContent = s.converged && s.row !== null ? `row ${s.row}, tree ${s.tree_id}` : s.state.replace(/_/g, " ");
    $("where").className = "big " + (s.converged ? "ok" : "");
    $("state").textContent = s.status_line || s.state;
    $("row-tree").textContent = s.row !== null ? `${s.row}, ${s.tree_id}${s.converged ? "" : " (not converged)"}` : "–";
    $("x").textContent = fmt(s.x_m, 2); $("y").textContent = fmt(s.y_m, 2);
    $("sd").textContent = s.sd_x_m === null ? "–" : `${fmt(Math.max(s.sd_x_m, s.sd_y_m), 2)} m, ${fmt(s.sd_heading_rad * 180 / Math.PI, 1)}°`;
    $("heading").textContent = s.heading_true_deg === null ? "–" : `${fmt(s.heading_true_deg, 0)}° true`;
    $("odometry").textContent = s.odometry_source;
    $("particles").textContent = s.n_particles;
    $("frame").textContent = s.frame_number === null ? "–" : s.frame_number;
    canvas.dataset.seq = s.seq; canvas.dataset.state = s.state;
    $("message").textContent = s.message || "";
    const rows = (s.sensors || []).map((h) =>
      `<tr><td>${h.name}</td><td class="${h.fresh ? "ok" : "bad"}">${h.state}</td><td>${fmt(h.rate_hz, 1)} Hz</td>` +
      `<td>${h.errors ? h.errors + " errors" : ""}</td></tr>`);
    $("sensors").innerHTML = rows.join("") || '<tr><td class="muted">no sensors</td></tr>';
    draw();
  }
  function connect() {
    const es = new EventSource("/api/stream?particles=1");
    es.addEventListener("status", (ev) => showStatus(JSON.parse(ev.data)));
    es.onerror = () => { $("state").textContent = "connection lost: reconnecting…"; };
  }
  async function pollGnss() {
    try { gnss = (await seetree.api("/api/gnss")).fixes_xy_m; } catch (e) { /* shown by the status */ }
    setTimeout(pollGnss, 1000);
  }
  function pollCamera() {
    const img = $("camera");
    const next = new Image();
    next.onload = () => { img.src = next.src; setTimeout(pollCamera, 300); };
    next.onerror = () => setTimeout(pollCamera, 1000);
    next.src = "/api/camera.jpg?t=" + Date.now();
  }

  // -- controls -----------------------------------------------------------------------------------
  async function control(name, body) {
    try {
      await seetree.api("/api/control/" + name, body || {});
      seetree.say(msg, `${name.replace("_", " ")}: done`, "done");
    } catch (e) { seetree.say(msg, e.message, "error"); }
  }
  async function loadParams() {
    const form = $("params");
    try {
      const data = await seetree.api("/api/params");
      form.innerHTML = data.params.map((p) =>
        `<div class="row"><label title="${p.doc}">${p.name}${p.unit ? " (" + p.unit + ")" : ""}</label>` +
        `<input type="number" step="any" name="${p.name}" min="${p.min}" max="${p.max}" value="${p.value}"></div>`).join("");
      if (data.odometry) $("odometry-source").value = data.odometry;
    } catch (e) { seetree.say(msg, e.message, "error"); }
  }
  $("start").onclick = () => control("start");
  $("stop").onclick = () => control("stop");
  $("reset").onclick = () => control("reset");
  $("set-odometry").onclick = () => control("odometry", { source: $("odometry-source").value });
  $("set-params").onclick = async () => {
    const body = {};
    for (const input of $("params").querySelectorAll("input")) body[input.name] = Number(input.value);
    await control("params", body);
    loadParams();
  };
  seetree.tokenField($("token"), $("pair"), msg);

  canvas.addEventListener("pointerdown", (ev) => { const p = eventPx(ev); drag = { a: p, b: p }; canvas.setPointerCapture(ev.pointerId); });
  canvas.addEventListener("pointermove", (ev) => {
    const p = eventPx(ev);
    if (view) { const m = toMap(p[0], p[1]); $("cursor").textContent = `${m[0].toFixed(1)}, ${m[1].toFixed(1)} m`; }
    if (drag) { drag.b = p; draw(); }
  });
  canvas.addEventListener("pointerup", async () => {
    if (!drag) return;
    const a = toMap(...drag.a), b = toMap(...drag.b);
    drag = null; draw();
    const w = Math.abs(b[0] - a[0]), h = Math.abs(b[1] - a[1]);
    if (w < 0.5 || h < 0.5) return;  // a tap, not a drag
    await control("start_area", { centre_x_m: (a[0] + b[0]) / 2, centre_y_m: (a[1] + b[1]) / 2, width_m: w, height_m: h });
  });
  $("fit").onclick = () => { follow = false; fitView(...map.bounds_m); draw(); };
  $("follow").onclick = () => { follow = true; view.s = Math.min(canvas.width, canvas.height) / 24; draw(); };
  for (const id of ["show-particles", "show-gnss"]) $(id).onchange = draw;

  window.seetreeLive = { toPx, toMap, get view() { return view; } };  // for the browser tests
  seetree.api("/api/map").then((m) => {
    map = m; fitView(...m.bounds_m); draw();
    canvas.dataset.ready = "1";
  }).catch((e) => seetree.say(msg, "map: " + e.message, "error"));
  connect(); pollGnss(); pollCamera(); loadParams();
})();
