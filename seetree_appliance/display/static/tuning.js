// The trunk-width tuning page (docs/display-tuning.md). Viewing needs no token; load, parameters,
// run and save send the pairing token (common.js). Controls go out one after another.
"use strict";
(() => {
  const $ = (id) => document.getElementById(id);
  const HIDDEN_KEY = "seetree-tuning-hidden";
  const FILTERS = ["contains_post", "contains_trunk", "no_estimate", "removed_by",
                   "width_mm_min", "width_mm_max", "depth_m_min", "depth_m_max",
                   "x_px_min", "x_px_max", "error_mm_min", "error_mm_max"];
  let state = null;       // GET /api/tuning/state
  let images = [];        // the image numbers browsed (all, or those passing the filters)
  let pos = 0;            // position in `images`
  let version = 0;        // the parameters' version; pictures are fetched with it
  let frameSeq = 0;       // newer frame requests win
  let polling = false;
  let chain = Promise.resolve();
  const hidden = new Set(JSON.parse(localStorage.getItem(HIDDEN_KEY) || "[]"));

  function control(path, body) {  // one control at a time, in the order given
    const p = chain.then(() => seetree.api(path, body));
    chain = p.catch(() => {});
    return p;
  }
  function el(tag, attrs, text) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (text !== undefined) e.textContent = text;
    return e;
  }
  const fmt = (v, d) => (v === null || v === undefined || !isFinite(v)) ? "-" : Number(v).toFixed(d);
  const opOf = (name) => state.operations.find((o) => o.name === name);

  // -- operations: pictures, table, parameter form ------------------------------------------
  function buildOps() {
    const grid = $("ops"), body = document.querySelector("#op-table tbody"), sel = $("op-select");
    const removedBy = $("f-removed_by");
    grid.textContent = ""; body.textContent = ""; sel.textContent = "";
    removedBy.querySelectorAll("option[value]:not([value=''])").forEach((o) => o.remove());
    for (const op of state.operations) {
      const fig = el("figure", { class: "op", id: "fig-" + op.name, "data-op": op.name });
      fig.append(el("h3", {}, op.title));
      const img = el("img", { class: "frame", "data-op": op.name, "data-version": "", alt: op.title + " picture" });
      img.addEventListener("load", () => { img.dataset.loaded = img.dataset.version; });
      img.addEventListener("error", () => { img.dataset.loaded = "error"; });
      const cap = el("figcaption");
      cap.append(el("p", { class: "explain muted" }, op.explanation), el("p", { class: "stats" }),
                 el("ul", { class: "removed" }));
      fig.append(img, cap);
      fig.hidden = hidden.has(op.name);
      grid.append(fig);

      const tr = el("tr");
      const run = el("input", { type: "checkbox", id: "include-" + op.name, "aria-label": "run " + op.name });
      run.checked = op.include;
      run.disabled = !op.optional;
      run.addEventListener("change", () => apply(op.name, { include: run.checked }));
      const show = el("input", { type: "checkbox", id: "show-" + op.name, "aria-label": "show " + op.name });
      show.checked = !hidden.has(op.name);
      show.addEventListener("change", () => {
        if (show.checked) hidden.delete(op.name); else hidden.add(op.name);
        localStorage.setItem(HIDDEN_KEY, JSON.stringify([...hidden]));
        fig.hidden = !show.checked;
        if (show.checked) loadPicture(op.name);
      });
      const c1 = el("td"), c2 = el("td");
      c1.append(run); c2.append(show);
      tr.append(el("td", {}, op.title + (op.optional ? "" : " (required)")), c1, c2);
      body.append(tr);
      sel.append(el("option", { value: op.name }, op.title));
      removedBy.append(el("option", { value: op.name }, op.title));
    }
    buildForm();
  }

  function buildForm() {
    const op = opOf($("op-select").value) || state.operations[0];
    $("op-explain").textContent = op.explanation;
    const box = $("param-fields");
    box.textContent = "";
    const rows = op.params.slice();
    if (op.optional) rows.unshift({ name: "include", type: "bool", value: op.include, doc: "run this operation" });
    for (const p of rows) {
      const id = "param-" + p.name;
      const div = el("div", { class: "field" });
      const label = el("label", { for: id }, p.name + (p.unit ? " [" + p.unit + "]" : ""));
      let input;
      if (p.type === "bool") {
        input = el("input", { type: "checkbox", id });
        input.checked = p.value;
        input.addEventListener("change", () => apply(op.name, { [p.name]: input.checked }));
      } else if (p.choices) {
        input = el("select", { id });
        for (const c of p.choices) input.append(el("option", { value: String(c) }, String(c)));
        input.value = String(p.value);
        input.addEventListener("change", () => {
          apply(op.name, { [p.name]: p.type === "str" ? input.value : Number(input.value) });
        });
      } else {
        input = el("input", { type: "number", id, step: String(p.step || "any"), inputmode: "decimal" });
        if (p.lo !== null) input.min = String(p.lo);
        if (p.hi !== null) input.max = String(p.hi);
        input.value = String(p.value);
        let timer = null;
        const send = () => {
          clearTimeout(timer);
          if (input.value.trim() === "" || !isFinite(Number(input.value))) return;
          const v = p.type === "int" ? Math.round(Number(input.value)) : Number(input.value);
          if (v === input._sent) return;
          input._sent = v;
          apply(op.name, { [p.name]: v });
        };
        input._sent = p.value;
        input.addEventListener("input", () => { clearTimeout(timer); timer = setTimeout(send, 350); });
        input.addEventListener("change", send);
      }
      input.dataset.param = p.name;
      const range = p.lo !== null && p.lo !== undefined ? ` ${p.lo_open ? "(" : "["}${p.lo}, ${p.hi}]` : "";
      const def = p.default !== undefined ? `, default ${p.default}` : "";
      div.append(label, input, el("span", { class: "muted" }, p.doc + range + def));
      box.append(div);
    }
  }

  function updateOps(ops) {  // the parameters as the server now has them
    state.operations = ops;
    for (const op of ops) {
      const run = $("include-" + op.name);
      if (run) run.checked = op.include;
    }
    const active = document.activeElement;
    if (!active || !active.dataset || !active.dataset.param) buildForm();  // never under the user's finger
  }

  async function apply(opName, values) {
    try {
      const res = await control("/api/tuning/params", { op: opName, values });
      version = res.version;
      updateOps(res.state);
      seetree.say($("params-msg"), `${opName}: applied (version ${version})`, "done");
      showFrame();
      if (!polling) seetree.api("/api/tuning/run").then(showRun).catch(() => {});  // a run's figures are now stale
    } catch (e) {
      seetree.say($("params-msg"), e.message, "error");
    }
  }

  // -- the current image ----------------------------------------------------------------------
  function current() { return images.length ? images[Math.min(pos, images.length - 1)] : null; }

  function loadPicture(name) {
    const i = current();
    if (i === null || hidden.has(name)) return;
    const img = document.querySelector(`img.frame[data-op="${name}"]`);
    const src = `/api/tuning/vis?image=${i}&op=${name}&v=${version}`;
    if (img.getAttribute("src") === src) return;
    img.dataset.version = String(version);
    img.dataset.image = String(i);
    img.src = src;
  }

  async function showFrame() {
    const i = current();
    $("image-count").textContent = `of ${images.length}`;
    $("image-number").max = String(Math.max(images.length, 1));
    if (i === null) {
      $("image-name").textContent = "-";
      seetree.say($("frame-msg"), state && state.dataset ? "no image passes the filters" :
        "no dataset loaded: enter its folder under Dataset and press Load", "error");
      return;
    }
    $("image-number").value = String(pos + 1);
    const seq = ++frameSeq;
    for (const op of state.operations) loadPicture(op.name);
    let f;
    try {
      f = await seetree.api(`/api/tuning/frame?image=${i}`);
    } catch (e) {
      if (seq === frameSeq) seetree.say($("frame-msg"), e.message, "error");
      return;
    }
    if (seq !== frameSeq) return;
    seetree.say($("frame-msg"), "");
    $("image-name").textContent = `${f.name} (${pos + 1} of ${images.length})`;
    const est = f.trunks.map((t) => `${t.class} ${fmt(t.width_mm, 1)} mm at x ${fmt(t.x_px, 0)}`).join(", ") || "none";
    const gt = f.ground_truth.filter((g) => g.near).map((g) => `${g.class} ${fmt(g.width_mm, 1)} mm at x ` +
      `${fmt(g.x_px, 0)}` + (g.matched_width_mm === null ? " (missed)" : "")).join(", ") || "none";
    $("widths").textContent = `Width estimation: ${est}. Ground truth nearer than 2 m: ${gt}.`;
    for (const s of f.operations) {
      const fig = $("fig-" + s.name);
      fig.classList.toggle("off", !s.called);
      fig.querySelector(".stats").textContent = !s.included ? "switched off" :
        !s.called ? "not called: no instances left" : `${s.in} -> ${s.out} instances, ${fmt(s.ms, 2)} ms`;
      const ul = fig.querySelector(".removed");
      ul.textContent = "";
      for (const r of s.removed) ul.append(el("li", {}, `${r.index} ${r.class}: ${r.reason}`));
    }
  }

  function go(newPos) {
    if (!images.length) return;
    pos = Math.max(0, Math.min(images.length - 1, newPos));
    showFrame();
  }

  // -- dataset run ----------------------------------------------------------------------------
  function showRun(r) {
    const status = $("run-status");
    status.dataset.state = r.state;
    $("run-progress").max = Math.max(r.total, 1);
    $("run-progress").value = r.done;
    const stale = r.stale ? " (parameters changed since: run again)" : "";
    if (r.state === "running") seetree.say(status, `running: ${r.done} of ${r.total} images`);
    else if (r.state === "done") {
      seetree.say(status, `done: ${r.total} images in ${fmt(r.elapsed_s, 1)} s, recall ` +
        `${fmt(r.summary.recall, 3)}${stale}`, "done");
      status.dataset.state = "done";
    } else if (r.state === "failed") seetree.say(status, "failed: " + r.error, "error");
    else if (r.state === "cancelled") seetree.say(status, "cancelled", "error");
    else seetree.say(status, "not run yet");
    const me = $("mean-error");
    if (r.state === "done") {
      me.dataset.value = r.mean_width_error_mm === null ? "" : String(r.mean_width_error_mm);
      me.dataset.version = String(r.params_version);
      me.textContent = r.mean_width_error_mm === null ? "no match" : `${fmt(r.mean_width_error_mm, 2)} mm`;
    }
  }

  async function poll() {
    if (polling) return;
    polling = true;
    try {
      for (;;) {
        const r = await seetree.api("/api/tuning/run");
        showRun(r);
        if (r.state !== "running") {
          if (r.state === "done") applyFilters();
          break;
        }
        await new Promise((ok) => setTimeout(ok, 300));
      }
    } catch (e) {
      seetree.say($("run-status"), e.message, "error");
    } finally {
      polling = false;
    }
  }

  // -- filters and histograms -----------------------------------------------------------------
  function filterQuery() {
    const q = new URLSearchParams();
    for (const name of FILTERS) {
      const input = $("f-" + name);
      if (input.type === "checkbox") { if (input.checked) q.set(name, "1"); }
      else if (input.value !== "") q.set(name, input.value);
    }
    return q.toString();
  }

  async function applyFilters() {
    let res;
    try {
      res = await seetree.api("/api/tuning/results?" + filterQuery());
    } catch (e) {
      seetree.say($("filter-result"), e.message, "error");
      return;
    }
    const keep = current();
    images = res.images;
    const at = images.indexOf(keep);
    pos = at >= 0 ? at : 0;
    if (!res.ran) seetree.say($("filter-result"), res.note);
    else seetree.say($("filter-result"), `Images remaining ${res.count}/${res.images_total}. Mean width error: ` +
      `${fmt(res.mean_width_error_mm, 2)} mm${res.stale ? " (older parameters)" : ""}`, "done");
    drawHistograms(res.histograms || {});
    showFrame();
  }

  function drawHistograms(hists) {
    const box = $("hists");
    box.textContent = "";
    for (const [name, label] of Object.entries(state.histograms)) {
      const h = hists[name];
      box.append(el("p", { class: "hist-label" }, label + (h ? ` (n = ${h.n}, mean ${fmt(h.mean, 2)})` : "")));
      const canvas = el("canvas", { class: "hist", id: "hist-" + name, "data-n": h ? String(h.n) : "0" });
      box.append(canvas);
      drawHistogram(canvas, h);
    }
  }

  function drawHistogram(canvas, h) {
    const ratio = window.devicePixelRatio || 1;
    const w = Math.max(canvas.clientWidth, 200), hgt = Math.max(canvas.clientHeight, 100);
    canvas.width = w * ratio; canvas.height = hgt * ratio;
    const g = canvas.getContext("2d");
    g.scale(ratio, ratio);
    g.fillStyle = "#050505"; g.fillRect(0, 0, w, hgt);
    g.font = "13px system-ui, sans-serif";
    g.fillStyle = "#fff";
    if (!h || !h.counts.length) { g.fillText("no values (run the dataset)", 8, hgt / 2); return; }
    const top = 16, bottom = hgt - 18, most = Math.max(...h.counts, 1);
    const bw = w / h.counts.length;
    g.fillStyle = "#ffd400";
    h.counts.forEach((c, k) => {
      const bh = (bottom - top) * c / most;
      g.fillRect(k * bw + 1, bottom - bh, Math.max(bw - 2, 1), bh);
    });
    g.fillStyle = "#fff";
    g.fillText(`max ${most}`, 4, 12);
    const lo = h.edges[0], hi = h.edges[h.edges.length - 1];
    const digits = Math.abs(hi - lo) < 5 ? 2 : 0;
    g.fillText(fmt(lo, digits), 2, hgt - 4);
    const t = fmt(hi, digits);
    g.fillText(t, w - g.measureText(t).width - 2, hgt - 4);
  }

  // -- start ----------------------------------------------------------------------------------
  async function loadState() {
    state = await seetree.api("/api/tuning/state");
    version = state.version;
    buildOps();
    if (state.dataset) {
      images = [...Array(state.dataset.images).keys()];
      if (!$("dataset-path").value) $("dataset-path").value = state.dataset.path;
      seetree.say($("dataset-msg"), `${state.dataset.images} images in ${state.dataset.path}`, "done");
    } else {
      images = [];
      seetree.say($("dataset-msg"), state.dataset_error || "no dataset loaded", state.dataset_error ? "error" : "");
    }
    pos = 0;
    $("save").disabled = !state.savable;
    if (!state.savable) seetree.say($("params-msg"), "no config file to save into (the appliance runs without one)");
    showRun(state.run);
    if (state.run.state === "running") poll();
    if (state.run.state === "done") applyFilters(); else { drawHistograms({}); showFrame(); }
  }

  function wire() {
    seetree.tokenField($("token"), $("pair"), $("pair-msg"));
    $("explain").addEventListener("change", () => document.body.classList.toggle("no-explain", !$("explain").checked));
    $("op-select").addEventListener("change", buildForm);
    $("prev").addEventListener("click", () => go(pos - 1));
    $("next").addEventListener("click", () => go(pos + 1));
    $("image-number").addEventListener("change", () => go(Number($("image-number").value) - 1));
    document.addEventListener("keydown", (ev) => {
      if (ev.target.closest && ev.target.closest("input, select, textarea")) return;
      if (ev.key === "ArrowLeft") go(pos - 1);
      if (ev.key === "ArrowRight") go(pos + 1);
    });
    $("load").addEventListener("click", async () => {
      try {
        const res = await control("/api/tuning/load", { path: $("dataset-path").value });
        seetree.say($("dataset-msg"), `loaded ${res.images} images from ${res.path}`, "done");
        resetFilterInputs();
        await loadState();
      } catch (e) { seetree.say($("dataset-msg"), e.message, "error"); }
    });
    for (const [id, to] of [["reset-defaults", "defaults"], ["reset-saved", "saved"]]) {
      $(id).addEventListener("click", async () => {
        try {
          const res = await control("/api/tuning/reset", { to });
          version = res.version;
          const st = await seetree.api("/api/tuning/state");
          state.operations = st.operations;
          for (const op of st.operations) $("include-" + op.name).checked = op.include;
          buildForm();
          seetree.say($("params-msg"), `parameters: ${to}`, "done");
          showFrame();
        } catch (e) { seetree.say($("params-msg"), e.message, "error"); }
      });
    }
    $("save").addEventListener("click", async () => {
      try {
        const res = await control("/api/tuning/save", {});
        seetree.say($("params-msg"), `saved [${res.section}] into ${res.path}; ${res.note}`, "done");
      } catch (e) { seetree.say($("params-msg"), e.message, "error"); }
    });
    $("run").addEventListener("click", async () => {
      try {
        const r = await control("/api/tuning/run", {});
        showRun(r);
        poll();
      } catch (e) { seetree.say($("run-status"), e.message, "error"); }
    });
    $("cancel").addEventListener("click", async () => {
      try { showRun(await control("/api/tuning/run", { cancel: true })); } catch (e) {
        seetree.say($("run-status"), e.message, "error");
      }
    });
    $("apply-filters").addEventListener("click", applyFilters);
    $("reset-filters").addEventListener("click", () => { resetFilterInputs(); applyFilters(); });
  }

  function resetFilterInputs() {
    for (const name of FILTERS) {
      const input = $("f-" + name);
      if (input.type === "checkbox") input.checked = false; else input.value = "";
    }
  }

  wire();
  loadState().catch((e) => seetree.say($("frame-msg"), e.message, "error"));
})();
