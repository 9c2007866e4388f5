// The labelling page: lease the next window, show its GIF, send a score (keys 1-9, 0 = 10, s, r), repeat.
// User data (the labeller's name, server messages) only ever goes into textContent, never innerHTML.
"use strict";

(function () {
  const body = document.body;
  const tokenRequired = body.dataset.tokenRequired === "true";
  const pollMs = Number(body.dataset.pollMs) || 2000;
  const $ = (id) => document.getElementById(id);
  const img = $("replay");
  const state = { name: localStorage.getItem("labeller") || "", token: localStorage.getItem("labellerToken") || "",
                  window: null, shownAt: 0, busy: false, replays: 0, pollTimer: 0, runs: {}, intro: null, serverGone: false };

  function say(text) { $("message").textContent = text; }
  const GONE = "The labelling server does not answer: it may have stopped. Trying again every few seconds.";
  function serverGone() { state.serverGone = true; say(GONE); }

  async function api(method, path, payload) {
    const headers = { "Content-Type": "application/json" };
    if (state.token) headers["X-Labeller-Token"] = state.token;
    const res = await fetch(path, { method, headers, body: payload === undefined ? undefined : JSON.stringify(payload) });
    let data = null;
    try { data = await res.json(); } catch (e) { data = null; }
    if (res.status === 401) askName("The labeller token is missing or wrong.");
    return { status: res.status, ok: res.ok, data };
  }

  function setButtons(enabled) {
    document.querySelectorAll("#scores button, #skip, #replay-button").forEach((b) => { b.disabled = !enabled; });
  }

  function position(win) {
    const parts = [];
    if (win.episode_step !== null && win.episode_step !== undefined) {
      parts.push("Steps " + (win.episode_step + 1) + "-" + (win.episode_step + win.length) + " of its episode" +
                 (win.episode_end ? ", which ended here." : "."));
    }
    if (win.context_frames) {
      parts.push(win.context_frames === 1 ? "The first frame, faded, is from before the window's first step."
                 : "The first " + win.context_frames + " frames, faded, are from before the window's first step.");
    }
    return parts.join(" ");
  }

  function unshownNote(list) {
    if (!list || !list.length) return "";
    return list.map((u) => String(u.detail)).join(" ") + " ";
  }

  function formatScore(v) { return Number.isInteger(v) ? String(v) : v.toFixed(1); }
  function seenKey(run) { return "examplesSeen:" + run; }

  async function runInfo(runId) {
    if (!state.runs[runId]) {
      const res = await api("GET", "/api/runs/" + runId);
      if (res.ok) state.runs[runId] = res.data;
    }
    return state.runs[runId];
  }

  // The run's example windows, each with the score it deserves, in place of the window to score.
  async function showIntro(win) {
    const info = await runInfo(win.run_id);
    if (!info || !info.examples.length) return;
    state.intro = info;
    $("intro-task").textContent = info.task ? "Task: " + info.task : "";
    $("intro-rubric").textContent = info.rubric ? "How to score: " + info.rubric : "";
    $("intro-legend").textContent = "How to read the pictures: " + win.legend;
    const box = $("examples");
    box.replaceChildren();
    for (const ex of info.examples) {
      const fig = document.createElement("figure");
      fig.className = "example";
      const pic = document.createElement("img");
      pic.src = ex.gif_url;
      pic.alt = "an example window that deserves " + formatScore(ex.score);
      const cap = document.createElement("figcaption");
      const score = document.createElement("strong");
      score.textContent = "Score " + formatScore(ex.score);
      cap.append(score, String(ex.why));
      fig.append(pic, cap);
      box.append(fig);
    }
    $("clip").hidden = true;
    $("intro").hidden = false;
    $("intro-done").focus();
  }

  function closeIntro() {
    if (!state.intro) return;
    localStorage.setItem(seenKey(state.intro.name), "1");
    state.intro = null;
    $("intro").hidden = true;
    $("clip").hidden = false;
    state.shownAt = performance.now();  // the window's clock starts when it is seen
  }

  async function show(win, unshown) {
    state.window = win;
    state.replays = 0;
    img.dataset.windowId = String(win.id);
    img.dataset.length = String(win.length);
    img.dataset.loaded = "false";
    img.hidden = false;
    img.src = win.gif_url;
    $("legend").textContent = win.legend;
    $("position").textContent = position(win);
    $("task").hidden = !win.task;
    $("task").textContent = win.task ? "Task: " + win.task : "";
    $("rubric").hidden = !win.rubric;
    $("rubric").textContent = win.rubric ? "How to score: " + win.rubric : "";
    $("show-examples").hidden = !win.examples;
    say(unshownNote(unshown) + "Window " + win.id + " (run " + win.run + "): " + win.length + " steps.");
    setButtons(true);
    if (win.examples && !localStorage.getItem(seenKey(win.run))) await showIntro(win);
  }

  async function next() {
    clearTimeout(state.pollTimer);
    let res;
    try {
      res = await api("POST", "/api/next", { labeller: state.name });
    } catch (e) {  // no connection: keep asking, slowly, and say so
      serverGone();
      state.pollTimer = setTimeout(next, Math.max(pollMs, 3000));
      return;
    }
    if (res.status === 401) return;
    if (!res.ok) { say(res.data && res.data.detail ? String(res.data.detail) : "The server did not answer; retrying."); }
    if (res.ok && res.data.window) { await show(res.data.window, res.data.unshown); return; }
    state.window = null;
    img.removeAttribute("src");
    img.hidden = true;  // no broken-image icon while nothing is waiting
    delete img.dataset.windowId;
    $("position").textContent = "";
    $("task").hidden = true;
    $("rubric").hidden = true;
    setButtons(false);
    await refreshStats();  // so a run that has just finished says so now
    const s = state.stats;
    const idle = s && s.finished
      ? "This run has finished: " + (s.labels_used === null ? 0 : s.labels_used) + " of the labels were used by its reward model. Thank you."
      : "No windows waiting: the trainer queues them as it trains. Checking again shortly.";
    if (res.ok) say(unshownNote(res.data.unshown) + idle);
    state.pollTimer = setTimeout(next, res.ok ? res.data.retry_after_s * 1000 || pollMs : pollMs);
  }

  async function send(kind, score) {
    const win = state.window;
    if (!win || state.busy || state.intro) return;
    state.busy = true;
    setButtons(false);
    const seconds = state.shownAt ? (performance.now() - state.shownAt) / 1000 : null;
    const path = "/api/windows/" + win.id + "/" + kind;
    const payload = kind === "label" ? { score, labeller: state.name, seconds } : { labeller: state.name };
    try {
      const res = await api("POST", path, payload);
      if (res.ok || res.status === 404 || res.status === 409) {
        if (!res.ok) say(String(res.data.detail));
        await next();
        refreshStats();
      } else {
        say(res.data && res.data.detail ? String(res.data.detail) : "Not saved; try again.");
        setButtons(true);
      }
    } catch (e) {
      say("Not saved (no connection); try again.");
      setButtons(true);
    } finally {
      state.busy = false;
    }
  }

  function replay() {
    if (!state.window || state.intro) return;
    state.replays += 1;
    img.src = state.window.gif_url + "?replay=" + state.replays;  // a new URL restarts the GIF at frame 0
  }

  img.addEventListener("load", () => {
    if (img.dataset.loaded !== "true" && state.replays === 0) state.shownAt = performance.now();
    img.dataset.loaded = "true";
  });
  img.addEventListener("error", () => {
    if (state.window) say("This window cannot be replayed; press s to skip it.");
  });

  function timeLeft(s) {  // ", 40% done, about 3 min left" from the trainer's own figures
    if (s.progress !== null && s.progress >= 1) return ", all its steps done";
    let out = s.progress === null ? "" : ", " + Math.round(100 * s.progress) + "% done";
    if (s.seconds_left !== null) {
      out += s.seconds_left < 90 ? ", under 2 min left" : ", about " + Math.round(s.seconds_left / 60) + " min left";
    }
    return out;
  }

  function formatValue(v) { return Math.abs(v) >= 100 || Number.isInteger(v) ? String(Math.round(v)) : v.toFixed(3); }

  async function refreshStats() {
    let res;
    try {
      res = await api("GET", "/api/stats");
    } catch (e) {  // the next refresh tries again
      serverGone();
      return;
    }
    if (!res.ok) return;
    if (state.serverGone) { state.serverGone = false; if ($("message").textContent === GONE) say(""); }
    const s = res.data;
    $("stat-labelled").textContent = String(s.labelled);
    $("stat-budget").textContent = s.label_budget === null ? "none" : String(s.label_budget);
    $("stat-pending").textContent = String(s.pending);
    $("stat-leased").textContent = String(s.leased);
    $("stat-skipped").textContent = String(s.skipped);
    $("stat-rate").textContent = s.labels_per_minute.toFixed(1);
    state.stats = s;
    $("stat-used").textContent = s.labels_used === null ? "none yet" : String(s.labels_used);
    $("stat-trainer").textContent = s.finished ? "finished"
      : s.trainer_seen_s === null ? "not started"
      : s.trainer_seen_s > 120 ? "not heard from for " + Math.round(s.trainer_seen_s / 60) + " min"
      : (s.waiting_for_labels ? "waiting for your labels" : "training") + timeLeft(s);
    $("stat-useful").textContent = s.labels_still_useful === null ? "no limit" : String(s.labels_still_useful);
    const dl = $("metrics");
    dl.replaceChildren();
    for (const m of s.metrics) {
      const dt = document.createElement("dt");
      dt.textContent = m.label;
      const dd = document.createElement("dd");
      dd.textContent = formatValue(m.value);
      dl.append(dt, dd);
    }
    if (!s.metrics.length) { const dd = document.createElement("dd"); dd.textContent = "none yet"; dl.append(dd); }
    if (s.run_id !== null && s.run_id !== undefined) {
      refreshLabellers(s.run_id);
      if ($("diagnostics").open) refreshDiagnostics(s.run_id);
    }
  }

  // --- labeller QC: a table of each labeller's figures, and plots drawn as inline SVG ---------------------
  const COLOURS = ["#3b5bdb", "#e8590c", "#2f9e44", "#c2255c", "#7048e8", "#0c8599", "#a07a00", "#495057"];
  function colour(i) { return COLOURS[i % COLOURS.length]; }
  function cell(row, text, cls) {
    const td = document.createElement("td");
    td.textContent = text;
    if (cls) td.className = cls;
    row.append(td);
    return td;
  }
  function points(v, digits) { return v === null || v === undefined ? "-" : v.toFixed(digits === undefined ? 1 : digits); }
  function signed(v) { return v === null || v === undefined ? "-" : (v > 0 ? "+" : "") + v.toFixed(1); }

  async function refreshLabellers(runId) {
    let res;
    try { res = await api("GET", "/api/runs/" + runId + "/labellers"); } catch (e) { return; }
    if (!res.ok) return;
    const out = res.data;
    document.querySelectorAll("#labellers .calibrated").forEach((th) => { th.hidden = !out.calibrated; });
    const tbody = $("labellers").tBodies[0];
    tbody.replaceChildren();
    const notes = $("labeller-flags");
    notes.replaceChildren();
    for (const l of out.labellers) {
      const row = document.createElement("tr");
      const name = cell(row, l.name, "name");
      name.title = l.name;
      cell(row, l.labels_used === null ? String(l.labels) : l.labels + " (" + l.labels_used + ")");
      cell(row, points(l.median_seconds));
      cell(row, points(l.rms_calibrated === null ? l.rms : l.rms_calibrated));
      cell(row, signed(l.bias));
      if (out.calibrated) cell(row, l.scale === null ? "-" : "\u00d7" + l.scale.toFixed(2) + " " + signed(l.offset));
      agreementCell(row, l.test_retest);
      agreementCell(row, l.with_others);
      if (l.flags.length) {
        row.className = "flagged";
        name.textContent = "\u26a0 " + l.name;
        for (const f of l.flags) {
          const li = document.createElement("li");
          const who = document.createElement("strong");
          who.textContent = l.name;
          li.append(who, ": " + f);
          notes.append(li);
        }
      }
      tbody.append(row);
    }
    if (!out.labellers.length) { const row = document.createElement("tr"); cell(row, "none yet").colSpan = 8; tbody.append(row); }
    showAgreement(out);
  }

  // Repeats: windows already labelled shown again, so the scores of one window can be compared. The page
  // never says which window is a repeat, so it is scored blind.
  function agreementText(a) {
    let text = points(a.mean_abs_diff) + " points apart on average (" + a.pairs + (a.pairs === 1 ? " pair" : " pairs");
    if (a.correlation !== null && a.correlation !== undefined) text += ", r " + a.correlation.toFixed(2);
    return text + ")";
  }
  function agreementCell(row, a) {
    const td = cell(row, a.pairs ? points(a.mean_abs_diff) + " (" + a.pairs + ")" : "-");
    if (a.pairs) td.title = agreementText(a);
  }
  function showAgreement(out) {
    const repeats = $("repeats-note");
    repeats.hidden = !out.repeats;
    repeats.textContent = out.repeats + " of the " + out.labels + " labels were repeats of a window already " +
      "scored, to measure agreement; they count against the label budget.";
    const parts = [];
    if (out.test_retest.pairs) parts.push("by the same person, " + agreementText(out.test_retest));
    if (out.inter_labeller.pairs) parts.push("by different people, " + agreementText(out.inter_labeller));
    const note = $("agreement-note");
    note.hidden = !parts.length;
    note.textContent = "Windows scored more than once: " + parts.join("; ") + ".";
  }

  const SVG = "http://www.w3.org/2000/svg";
  function svgEl(tag, attrs, parent, text) {
    const e = document.createElementNS(SVG, tag);
    for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, String(v));
    if (text !== undefined) e.textContent = text;
    if (parent) parent.append(e);
    return e;
  }
  // A plot area with its axes and labels; returns x and y maps from data to the SVG's coordinates.
  function frame(svg, xmin, xmax, ymin, ymax, xlabel, ylabel, xticks) {
    svg.replaceChildren();
    const box = svg.viewBox.baseVal, L = 34, R = 8, T = 8, B = 28;
    const w = box.width - L - R, h = box.height - T - B;
    const x = (v) => L + (xmax > xmin ? (v - xmin) / (xmax - xmin) : 0.5) * w;
    const y = (v) => T + h - (ymax > ymin ? (v - ymin) / (ymax - ymin) : 0.5) * h;
    svgEl("rect", { x: L, y: T, width: w, height: h, class: "plot-area" }, svg);
    for (const t of xticks) svgEl("text", { x: x(t), y: T + h + 12, "text-anchor": "middle", class: "tick" }, svg, String(t));
    for (const t of [ymin, (ymin + ymax) / 2, ymax]) {
      svgEl("text", { x: L - 4, y: y(t) + 3, "text-anchor": "end", class: "tick" }, svg, formatTick(t));
    }
    svgEl("text", { x: L + w / 2, y: box.height - 2, "text-anchor": "middle", class: "axis" }, svg, xlabel);
    svgEl("text", { x: 10, y: T + h / 2, "text-anchor": "middle", class: "axis", transform: "rotate(-90 10 " + (T + h / 2) + ")" }, svg, ylabel);
    return { x, y };
  }
  function formatTick(v) { return Number.isInteger(v) ? String(v) : v.toFixed(1); }
  function niceTicks(max, n) {
    const step = Math.max(1, Math.ceil(max / n));
    const out = [];
    for (let t = 0; t <= max; t += step) out.push(t);
    return out;
  }

  function drawTimes(d) {
    const last = Math.max(0, ...d.label_times.map((ts) => (ts.length ? ts[ts.length - 1] : 0)));
    const [unit, per] = last < 120 ? ["seconds", 1] : last < 7200 ? ["minutes", 60] : ["hours", 3600];
    const mins = d.label_times.map((ts) => ts.map((t) => t / per));
    const tmax = Math.max(1, last / per);
    const nmax = Math.max(1, ...mins.map((ts) => ts.length));
    const svg = $("plot-time");
    const { x, y } = frame(svg, 0, tmax, 0, nmax, unit + " since the first label", "labels", niceTicks(tmax, 6));
    mins.forEach((ts, i) => {
      if (!ts.length) return;
      const pts = [[0, 0]].concat(ts.map((t, k) => [t, k + 1]));
      const line = svgEl("polyline", { points: pts.map(([a, b]) => x(Math.max(a, 0)) + "," + y(b)).join(" "), fill: "none", stroke: colour(i), "stroke-width": 1.5 }, svg);
      svgEl("title", {}, line, d.labellers[i] + ": " + ts.length + " labels");
    });
  }

  function drawHistograms(d) {
    const n = Math.max(1, d.histograms.length);
    const top = Math.max(1, ...d.histograms.flat());
    const svg = $("plot-hist");
    const { x, y } = frame(svg, 0.5, 10.5, 0, top, "score", "labels", [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]);
    const slot = (x(1.5) - x(0.5)) * 0.8 / n;
    d.histograms.forEach((counts, i) => {
      counts.forEach((c, k) => {
        if (!c) return;
        const left = x(k + 1) - slot * n / 2 + i * slot;
        const bar = svgEl("rect", { x: left, y: y(c), width: Math.max(1, slot - 0.5), height: y(0) - y(c), fill: colour(i) }, svg);
        svgEl("title", {}, bar, d.labellers[i] + ": " + c + " \u00d7 score " + (k + 1));
      });
    });
  }

  function drawScatter(d) {
    const svg = $("plot-scatter");
    const lo = 0, hi = 11;
    const { x, y } = frame(svg, 0.5, 10.5, lo, hi, "score given", "model's score", [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]);
    svgEl("line", { x1: x(0.5), y1: y(0.5), x2: x(10.5), y2: y(10.5), class: "diagonal" }, svg);
    d.given.forEach((g, k) => {
      const jitter = ((k * 0.618034) % 1 - 0.5) * 0.5;  // the given scores are whole: spread the points a little
      const p = Math.min(hi, Math.max(lo, d.predicted[k]));
      const i = d.labeller[k];
      const dot = svgEl("circle", { cx: x(g + jitter), cy: y(p), r: 2.2, fill: colour(i), "fill-opacity": 0.7 }, svg);
      svgEl("title", {}, dot, d.labellers[i] + ": given " + formatScore(g) + ", model " + d.predicted[k].toFixed(1));
    });
    $("scatter-caption").textContent = d.fit_step === null
      ? "The model's predicted score against the score given: after the first fit"
      : "The model's predicted score against the score given (fit at step " + d.fit_step + "; on the line: they agree)";
  }

  // Low to high: dark blue, teal, yellow.
  function heat(t) {
    const stops = [[48, 18, 120], [33, 145, 140], [253, 231, 37]];
    const u = Math.min(1, Math.max(0, t)) * (stops.length - 1), i = Math.min(stops.length - 2, Math.floor(u)), f = u - i;
    const c = stops[i].map((a, k) => Math.round(a + f * (stops[i + 1][k] - a)));
    return "rgb(" + c.join(",") + ")";
  }

  function drawPotential(pot) {
    $("potential").hidden = !pot;
    if (!pot) return;
    const svg = $("plot-potential");
    const cell = Math.max(1, Math.floor(400 / Math.max(pot.rows, pot.cols)));
    svg.setAttribute("viewBox", "0 0 " + pot.cols * cell + " " + pot.rows * cell);
    svg.replaceChildren();
    const seen = pot.phi.flat().filter((v) => v !== null);
    const lo = Math.min(...seen), hi = Math.max(...seen);
    svgEl("rect", { x: 0, y: 0, width: pot.cols * cell, height: pot.rows * cell, class: "plot-area" }, svg);
    pot.phi.forEach((row, r) => row.forEach((v, c) => {
      if (v === null) return;
      const sq = svgEl("rect", { x: c * cell, y: r * cell, width: cell, height: cell, fill: heat(hi > lo ? (v - lo) / (hi - lo) : 0.5) }, svg);
      svgEl("title", {}, sq, "cell (" + r + ", " + c + "): " + v.toFixed(3));
    }));
    $("potential-caption").textContent = "The learned potential over the cells the fitted windows visited: dark low ("
      + lo.toFixed(2) + "), yellow high (" + hi.toFixed(2) + "); the agent is paid for moving toward yellow";
  }

  async function refreshDiagnostics(runId) {
    let res;
    try { res = await api("GET", "/api/runs/" + runId + "/diagnostics"); } catch (e) { return; }
    if (!res.ok) return;
    const d = res.data;
    $("diagnostics-note").textContent = d.labellers.length ? "" : "No labels yet.";
    drawTimes(d);
    drawHistograms(d);
    drawScatter(d);
    drawPotential(d.potential);
    const legend = $("plot-legend");
    legend.replaceChildren();
    d.labellers.forEach((name, i) => {
      const item = document.createElement("span");
      item.className = "item";
      const swatch = document.createElement("span");
      swatch.className = "swatch";
      swatch.style.background = colour(i);
      item.append(swatch, name);
      legend.append(item);
    });
  }
  $("diagnostics").addEventListener("toggle", () => {
    if ($("diagnostics").open && state.stats && state.stats.run_id !== null) refreshDiagnostics(state.stats.run_id);
  });

  function askName(reason) {
    $("labelling").hidden = true;
    $("who").hidden = true;
    $("name-form").hidden = false;
    $("name").value = state.name;
    if (reason) say(reason);
    $("name").focus();
  }

  function start() {
    $("name-form").hidden = true;
    $("labelling").hidden = false;
    $("who").hidden = false;
    $("labeller-name").textContent = state.name;
    refreshStats();
    next();
  }

  $("name-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const name = $("name").value.trim();
    if (!name) return;
    state.name = name;
    localStorage.setItem("labeller", name);
    if (tokenRequired) { state.token = $("token").value; localStorage.setItem("labellerToken", state.token); }
    start();
  });
  $("change-name").addEventListener("click", () => askName(""));
  document.querySelectorAll("#scores button").forEach((b) => {
    b.addEventListener("click", () => send("label", Number(b.dataset.score)));
  });
  $("skip").addEventListener("click", () => send("skip"));
  $("replay-button").addEventListener("click", replay);
  $("intro-done").addEventListener("click", closeIntro);
  $("show-examples").addEventListener("click", () => { if (state.window) showIntro(state.window); });

  document.addEventListener("keydown", (ev) => {
    if (ev.target instanceof HTMLInputElement || ev.ctrlKey || ev.metaKey || ev.altKey) return;
    if (state.intro) {  // no score reaches the window behind the examples
      if (ev.key === "Enter" || ev.key === "Escape") { closeIntro(); ev.preventDefault(); }
      return;
    }
    if (ev.key >= "1" && ev.key <= "9") send("label", Number(ev.key));
    else if (ev.key === "0") send("label", 10);
    else if (ev.key === "s" || ev.key === "S") send("skip");
    else if (ev.key === "r" || ev.key === "R") replay();
    else return;
    ev.preventDefault();
  });

  setInterval(refreshStats, Math.max(1000, 2.5 * pollMs));
  if (state.name && (!tokenRequired || state.token)) start(); else askName("");
})();
