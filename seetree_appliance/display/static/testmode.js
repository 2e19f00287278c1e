// The filter test mode page: start a test of the evaluation trials, follow it, show its figures.
"use strict";
(() => {
  const $ = (id) => document.getElementById(id);
  const ACTIVE = ["preparing", "running"];
  const POLL_MS = 700;
  let options = null;
  let polling = null;
  let drawnKey = "";

  function fmt(v, digits, unit) {
    if (v === null || v === undefined || Number.isNaN(v)) return "–";
    return v.toFixed(digits) + (unit ? " " + unit : "");
  }
  function pct(v) { return v === null || v === undefined ? "–" : (100 * v).toFixed(1) + "%"; }

  // -- the form --------------------------------------------------------------------------------
  function fillSelect(el, values, labels) {
    el.innerHTML = "";
    for (const v of values) {
      const o = document.createElement("option");
      o.value = v;
      o.textContent = labels && labels[v] ? `${v}: ${labels[v]}` : v;
      el.appendChild(o);
    }
  }
  function showSource() {
    const rec = $("source").value === "recording";
    for (const el of document.querySelectorAll(".rec-only")) el.hidden = !rec;
    for (const el of document.querySelectorAll(".sim-only")) el.hidden = rec;
    if (rec && !$("path").value && options && options.recordings_dir) $("path").value = options.recordings_dir;
  }
  function showScenario() {
    const turns = $("scenario").value === "turns";
    $("starts-label").textContent = turns ? "Turns" : "Start locations";
    if (options) $("starts").max = turns ? options.limits.turns[1] : options.limits.starts[1];
    showTotal();
  }
  function showTotal() {
    const n = (parseInt($("starts").value, 10) || 0) * (parseInt($("trials").value, 10) || 0);
    const most = options ? options.limits.total_trials : 400;
    $("total").textContent = `${n} trials` + (n > most ? ` — at most ${most} in one test` : "");
    $("total").className = "hint " + (n > most ? "bad" : "muted");
  }
  function body() {
    const b = {
      source: $("source").value, odometry: $("odometry").value, scenario: $("scenario").value,
      starts: Number($("starts").value), trials: Number($("trials").value), seed: Number($("seed").value),
    };
    if (b.source === "recording") {
      b.path = $("path").value.trim();
      b.session = $("session").value.trim();
      b.truth = $("truth").value;
    } else {
      b.traversals = Number($("traversals").value);
    }
    return b;
  }

  // -- status ------------------------------------------------------------------------------------
  function render(st) {
    const active = ACTIVE.includes(st.state);
    $("start").disabled = active;
    $("cancel").disabled = !active;
    const p = st.progress;
    $("progress").max = Math.max(p.total, 1);
    $("progress").value = p.done;
    $("state").textContent = st.state;
    $("state").className = "big " + (st.state === "finished" ? "ok" : st.state === "failed" ? "bad" : "");
    $("progress-text").textContent = p.total ? `${p.done} / ${p.total} trials` + (st.elapsed_s !== undefined
      ? `, ${st.elapsed_s.toFixed(0)} s` : "") : "";
    const prm = st.params;
    const what = prm ? `test ${st.id}: ${prm.source}` + (prm.source === "recording" ? ` ${prm.path}` : "") +
      `, ${prm.odometry}, ${prm.scenario}, ${prm.starts} × ${prm.trials}, seed ${prm.seed}` : "";
    $("detail").textContent = [what, st.message].filter(Boolean).join(" — ");
    const s = st.summary;
    const turns = prm && prm.scenario === "turns";
    $("radius").textContent = s.success_radius_m;
    $("rate").textContent = pct(s.convergence_rate);
    $("converged").textContent = s.trials ? `${s.converged} / ${s.trials}` : "–";
    $("time-mean").textContent = fmt(s.time_mean_s, 1, "s");
    $("time-median").textContent = fmt(s.time_median_s, 1, "s");
    $("dist-mean").textContent = fmt(s.distance_mean_m, 2, "m");
    $("dist-median").textContent = fmt(s.distance_median_m, 2, "m");
    $("err-mean").textContent = fmt(s.error_mean_m, 3, "m");
    $("err-median").textContent = fmt(s.error_median_m, 3, "m");
    $("compute").textContent = fmt(s.compute_mean_s, 2, "s");
    const notes = [st.truth_note, st.filter].concat(st.notes || []).filter(Boolean);
    if (st.runs && st.runs.length) {
      notes.push("drives: " + st.runs.map((r) => `${r.name} (${r.kind}, ${r.length_m} m)`).join("; "));
    }
    $("truth-note").textContent = notes.join(". ");
    renderTable(st.trials);
    $("plot-title").textContent = turns ? "Error at the end of the turn" : "Distance to convergence (correct trials)";
    const key = `${st.id}:${st.trials.length}:${turns}`;
    if (key !== drawnKey) {
      drawnKey = key;
      drawHistogram(turns ? st.trials.map((t) => t.error_m) : st.trials.filter((t) => t.success)
        .map((t) => t.distance_m), turns ? "error at the end (m)" : "distance to convergence (m)",
      turns ? null : s.distance_mean_m, turns ? null : s.distance_median_m);
    }
    return active;
  }

  function renderTable(trials) {
    const tbody = $("trials-table").querySelector("tbody");
    while (tbody.rows.length > trials.length) tbody.deleteRow(-1);
    for (let i = tbody.rows.length; i < trials.length; i++) {
      const t = trials[i];
      const tr = tbody.insertRow();
      tr.className = t.success ? "" : "fail";
      const result = t.success ? "correct" : t.converged ? "wrong place" : "not converged";
      for (const v of [i + 1, t.start_id + 1, t.trial + 1, result, fmt(t.time_s, 1), fmt(t.distance_m, 2),
        fmt(t.error_m, 3), t.n_particles_start, fmt(t.compute_s, 2)]) {
        tr.insertCell().textContent = v;
      }
    }
  }

  // -- the plot: a histogram on the canvas, mean and median marked --------------------------------
  function drawHistogram(values, xlabel, mean, median) {
    const c = $("plot");
    const css = getComputedStyle(document.documentElement);
    const col = (name, dflt) => (css.getPropertyValue(name) || dflt).trim();
    const ratio = window.devicePixelRatio || 1;
    const w = Math.max(300, c.clientWidth || 800);
    const h = Math.round(w < 500 ? w * 0.6 : Math.min(300, w * 0.33));
    c.width = Math.round(w * ratio);
    c.height = Math.round(h * ratio);
    c.style.height = h + "px";
    const g = c.getContext("2d");
    g.setTransform(ratio, 0, 0, ratio, 0, 0);
    g.fillStyle = "#050505";
    g.fillRect(0, 0, w, h);
    const fg = col("--fg", "#fff");
    const accent = col("--accent", "#ffd400");
    const pad = { l: 44, r: 12, t: 40, b: 40 };
    const pw = w - pad.l - pad.r;
    const ph = h - pad.t - pad.b;
    g.font = "14px system-ui, sans-serif";
    g.fillStyle = fg;
    const vals = values.filter((v) => v !== null && v !== undefined && Number.isFinite(v));
    if (!vals.length) {
      g.fillText("no converged trials yet", pad.l, pad.t + ph / 2);
      return;
    }
    let lo = Math.min(...vals);
    let hi = Math.max(...vals);
    if (hi - lo < 1e-9) { lo -= 0.5; hi += 0.5; }
    const nBins = Math.max(4, Math.min(24, Math.ceil(Math.sqrt(vals.length) * 2)));
    const raw = (hi - lo) / nBins;
    const mag = Math.pow(10, Math.floor(Math.log10(raw)));
    const step = [1, 2, 2.5, 5, 10].map((m) => m * mag).find((s) => s >= raw);
    const start = Math.floor(lo / step) * step;
    const bins = Math.max(1, Math.ceil((hi - start) / step + 1e-9));
    const counts = new Array(bins).fill(0);
    for (const v of vals) counts[Math.min(bins - 1, Math.floor((v - start) / step))]++;
    const top = Math.max(...counts);
    const x = (v) => pad.l + ((v - start) / (bins * step)) * pw;
    const y = (n) => pad.t + ph - (n / top) * ph;
    g.fillStyle = accent;
    for (let i = 0; i < bins; i++) {
      if (!counts[i]) continue;
      const x0 = x(start + i * step);
      const x1 = x(start + (i + 1) * step);
      g.fillRect(x0 + 1, y(counts[i]), Math.max(1, x1 - x0 - 2), pad.t + ph - y(counts[i]));
    }
    // axes, ticks, labels
    g.strokeStyle = fg;
    g.lineWidth = 1.5;
    g.beginPath();
    g.moveTo(pad.l, pad.t);
    g.lineTo(pad.l, pad.t + ph);
    g.lineTo(pad.l + pw, pad.t + ph);
    g.stroke();
    g.fillStyle = fg;
    g.textAlign = "center";
    const every = Math.ceil(bins / 8);
    for (let i = 0; i <= bins; i += every) {
      const v = start + i * step;
      g.fillText(+v.toFixed(6) + "", x(v), pad.t + ph + 16);
    }
    g.fillText(xlabel, pad.l + pw / 2, pad.t + ph + 34);
    g.textAlign = "right";
    const yStep = Math.max(1, Math.ceil(top / 4));
    for (let n = 0; n <= top; n += yStep) g.fillText(String(n), pad.l - 6, y(n) + 5);
    g.save();
    g.translate(12, pad.t + ph / 2);
    g.rotate(-Math.PI / 2);
    g.textAlign = "center";
    g.fillText("trials", 0, 0);
    g.restore();
    const mark = (v, colour, label, dash) => {
      if (v === null || v === undefined) return;
      g.strokeStyle = colour;
      g.setLineDash(dash);
      g.lineWidth = 2;
      g.beginPath();
      g.moveTo(x(v), pad.t);
      g.lineTo(x(v), pad.t + ph);
      g.stroke();
      g.setLineDash([]);
      g.fillStyle = colour;
      g.textAlign = x(v) > pad.l + pw / 2 ? "right" : "left";
      g.fillText(label, x(v) + (g.textAlign === "left" ? 4 : -4), dash.length ? 32 : 16);
    };
    mark(mean, col("--ok", "#3cff6e"), `mean ${fmt(mean, 2)}`, []);
    mark(median, "#6cf", `median ${fmt(median, 2)}`, [6, 4]);
  }

  // -- actions -------------------------------------------------------------------------------------
  async function refresh() {
    try {
      const st = await seetree.api("/api/test/status");
      const active = render(st);
      if (active && !polling) polling = setInterval(refresh, POLL_MS);
      if (!active && polling) { clearInterval(polling); polling = null; }
    } catch (e) {
      seetree.say($("msg"), "status: " + e.message, "error");
    }
  }

  async function start() {
    seetree.say($("msg"), "starting…");
    try {
      const st = await seetree.api("/api/test/start", body());
      seetree.say($("msg"), `test ${st.id} started`, "done");
      drawnKey = "";
      render(st);
      if (!polling) polling = setInterval(refresh, POLL_MS);
    } catch (e) {
      seetree.say($("msg"), e.message, "error");
    }
  }

  async function cancel() {
    try {
      const st = await seetree.api("/api/test/cancel", {});
      seetree.say($("msg"), `test ${st.id}: ${st.state === "cancelled" ? "cancelled" : "cancelling…"}`, "done");
      render(st);
      refresh();
    } catch (e) {
      seetree.say($("msg"), e.message, "error");
    }
  }

  async function init() {
    seetree.tokenField($("token"), $("pair"), $("pair-msg"));
    try {
      options = await seetree.api("/api/test/options");
      fillSelect($("odometry"), options.odometry);
      fillSelect($("scenario"), options.scenarios, options.scenario_labels);
      const d = options.defaults;
      $("odometry").value = d.odometry;
      $("scenario").value = d.scenario;
      for (const k of ["starts", "trials", "seed", "traversals"]) {
        $(k).value = d[k];
        $(k).min = options.limits[k][0];
        $(k).max = options.limits[k][1];
      }
      $("truth").value = d.truth;
    } catch (e) {
      seetree.say($("msg"), "options: " + e.message, "error");
    }
    $("source").addEventListener("change", showSource);
    $("scenario").addEventListener("change", showScenario);
    for (const k of ["starts", "trials"]) $(k).addEventListener("input", showTotal);
    $("start").addEventListener("click", start);
    $("cancel").addEventListener("click", cancel);
    window.addEventListener("resize", () => { drawnKey = ""; refresh(); });
    try {  // the form shows the last test's parameters (one started from another tablet, too)
      const st = await seetree.api("/api/test/status");
      if (st.params) setForm(st.params);
    } catch (e) { /* refresh() says so */ }
    showSource();
    showScenario();
    await refresh();
  }

  function setForm(p) {
    for (const k of ["source", "odometry", "scenario", "starts", "trials", "seed", "truth"]) $(k).value = p[k];
    if (p.source === "recording") {
      $("path").value = p.path;
      $("session").value = p.session;
    } else {
      $("traversals").value = p.traversals;
    }
  }

  init();
})();
