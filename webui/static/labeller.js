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
      parts.push("The first " + win.context_frames + " faded frames show the steps just before it.");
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
      : s.waiting_for_labels ? "waiting for your labels" : "training";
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
  }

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
