// Drive one participant's session through the JSON API: consent, demographics,
// instructions, trials (answers unlock when the clip has ended), post questions, done.
// What a trial asks and how its answer is read comes from the trial type's renderer
// (static/types/<kind>.js), which registers itself in window.propcommTrialTypes.
"use strict";
(function () {
  const root = document.getElementById("session");
  if (!root) return;
  const api = root.dataset.api;
  const kindUi = (window.propcommTrialTypes || {})[root.dataset.kind];
  const $ = (id) => document.getElementById(id);
  // Every text this script shows comes from the page, in the page's language (study.i18n).
  const text = JSON.parse($("page-text").textContent);
  const format = (template, values) =>
    template.replace(/%\((\w+)\)s/g, (whole, name) => (name in values ? String(values[name]) : whole));
  // The API's own messages are in one language; a page in another shows its own sentence.
  const apiSpeaksPage = text.api_language === text.language;
  // (The offline message is the page's own.)
  const said = (data, own) => ((apiSpeaksPage || data.offline) && data.error) || own;
  const steps = ["consent", "demographics", "instructions", "trial", "post", "done"];
  let trial = null;
  let metrics = null;
  const MAX_PLAYBACK_ERRORS = 2;

  function show(step) {
    for (const s of steps) $("step-" + s).hidden = s !== step;
    $("status").hidden = true;
    $("error").hidden = true;
  }
  function fail(message) {
    $("error").textContent = message;
    $("error").hidden = false;
  }
  async function call(method, path, body) {
    const init = { method, headers: {} };
    if (body !== undefined) {
      init.headers["Content-Type"] = "application/json";
      init.body = JSON.stringify(body);
    }
    let response;
    try {
      response = await fetch(api + path, init);
    } catch (error) {
      // Offline or the reply was lost: report status 0 so the step can be retried; the
      // server treats the same answer sent again as a replay, never as a second answer.
      return { status: 0, data: { error: text.no_connection, offline: true } };
    }
    const data = await response.json().catch(() => ({}));
    return { status: response.status, data };
  }

  async function route() {
    const { status, data } = await call("GET", "");
    if (status !== 200) return fail(said(data, text.invalid_link));
    // The server keeps every step, the instructions included, so a reload resumes there.
    if (data.state === "trials") return nextTrial();
    if (data.state === "done") return done(data.completion_code, data.completion_url);
    show(data.state);
  }

  function setAnswerEnabled(enabled) {
    for (const id of kindUi.fieldsets) {
      if ($(id)) $(id).disabled = !enabled;
    }
    $("replay").disabled = !enabled;
    updateSubmit();
  }
  function updateSubmit() {
    const picked = kindUi.picked($("answer-form"));
    $("submit-answer").disabled = !(picked && metrics && metrics.endedAt !== null);
  }

  async function nextTrial() {
    const { status, data } = await call("GET", "/trials/next");
    if (status !== 200) return fail(said(data, text.next_failed));
    return showTrial(data);
  }

  function showTrial(data) {
    if (data.done) return route();
    trial = data;
    metrics = { endedAt: null, maxTime: 0, replays: 0, errors: 0 };
    $("playback-note").hidden = true;
    $("answer-form").reset();
    $("trial-number").textContent = format(text.video_number, { number: data.index + 1 });
    // An attention check says in plain words which answer to give for this clip.
    const instruction = catchInstruction(data);
    $("catch-instruction").textContent = instruction;
    $("catch-instruction").hidden = !instruction;
    $("trial-progress").value = data.index;
    kindUi.show(data, $, text);
    setAnswerEnabled(false);
    $("playback-error").hidden = true;
    show("trial");
    const video = $("clip");
    if (data.poster_url) video.poster = data.poster_url; else video.removeAttribute("poster");
    video.src = data.clip_url;
    video.play().catch(() => { video.controls = true; });  // autoplay refused: let them press play
    // Fetch the next clip while this one plays, so it starts without a wait.
    if (data.next_clip_url) { $("preload").src = data.next_clip_url; $("preload").load(); }
  }

  function catchInstruction(data) {
    // Worded here from the expected answer, so it is in the page's language; the API's
    // catch_instruction is the same sentence in English.
    if (data.catch_expected === undefined || data.catch_expected === null) return "";
    const expected = String(data.catch_expected);
    if (/^[+-]?\d+$/.test(expected)) {
      const value = Number(expected);
      return format(text.catch_rating, { answer: value > 0 ? "+" + value : String(value) });
    }
    return format(text.catch_choice, { answer: text.labels[expected] || expected });
  }

  const video = $("clip");
  video.addEventListener("timeupdate", () => {
    if (metrics && video.duration) metrics.maxTime = Math.max(metrics.maxTime, video.currentTime / video.duration);
  });
  video.addEventListener("ended", () => {
    if (!metrics) return;
    metrics.maxTime = 1;
    if (metrics.endedAt === null) metrics.endedAt = performance.now();
    video.controls = false;
    setAnswerEnabled(true);
  });
  video.addEventListener("error", () => {
    if (!metrics || !video.getAttribute("src")) return;
    metrics.errors += 1;
    $("playback-error").hidden = false;
    // After a failed retry, do not trap the participant: unlock the answer, and the
    // stored playback_errors and watched_fraction let the analysis exclude the trial.
    if (metrics.errors >= MAX_PLAYBACK_ERRORS && metrics.endedAt === null) {
      metrics.endedAt = performance.now();
      $("playback-note").hidden = false;
      setAnswerEnabled(true);
    }
  });
  $("retry").addEventListener("click", () => {
    $("playback-error").hidden = true;
    video.load();
    video.play().catch(() => { video.controls = true; });
  });
  $("replay").addEventListener("click", () => {
    metrics.replays += 1;
    video.currentTime = 0;
    video.play().catch(() => { video.controls = true; });
  });
  $("answer-form").addEventListener("change", updateSubmit);

  $("answer-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    if (!trial || metrics.endedAt === null) return;
    $("submit-answer").disabled = true;
    $("error").hidden = true;  // a retry clears the last failure until it fails again
    const form = $("answer-form");
    const body = {
      rt_ms: Math.round(performance.now() - metrics.endedAt),
      watched_fraction: Math.min(1, Math.round(metrics.maxTime * 1000) / 1000),
      replays: metrics.replays,
      playback_errors: metrics.errors,
    };
    Object.assign(body, kindUi.answer(form, $));
    let reply = await call("POST", "/trials/" + trial.index, body);
    // 422 "timing": the server counts the clip from when it served the trial, so an answer
    // can arrive a moment early (a clip that started late is still fine here). Wait as
    // told and send the same answer again; it is never dropped.
    for (let tries = 0; reply.status === 422 && reply.data.field === "timing" && tries < 5; tries++) {
      await new Promise((resolve) => setTimeout(resolve, Math.max(50, reply.data.retry_after_ms || 0)));
      reply = await call("POST", "/trials/" + trial.index, body);
    }
    const { status, data } = reply;
    // 409 means the server expects another trial (e.g. answered in another tab): resync.
    if (status === 201 || status === 200 || status === 409) {
      $("error").hidden = true;
      if (data.state && data.state !== "trials") return route();
      // The answer's reply carries the next trial (already served), so no second request;
      // the page still waits for that clip's end before it lets the participant answer.
      if (data.next_trial) return showTrial(data.next_trial);
      return nextTrial();
    }
    $("submit-answer").disabled = false;
    fail(said(data, text.answer_failed));
  });

  $("consent-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    const { status, data } = await call("POST", "/consent", { agree: $("agree").checked });
    if (status === 200) return route();
    fail(said(data, text.consent_failed));
  });
  $("demographics-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    const { status, data } = await call("POST", "/demographics", {
      age: Number($("age").value), gender: $("gender").value,
    });
    if (status === 200) return route();
    fail(said(data, text.demographics_failed));
  });
  $("begin").addEventListener("click", async () => {
    for (const v of document.querySelectorAll("video.familiarisation")) v.pause();
    const { status, data } = await call("POST", "/instructions", {});
    if (status === 200) return route();
    fail(said(data, text.begin_failed));
  });
  $("post-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    const answers = [...document.querySelectorAll("textarea.prompt")].map((t) => t.value);
    const { status, data } = await call("POST", "/post", { comments: $("comments").value, answers });
    if (status === 200) return done(data.completion_code, data.completion_url);
    if (status === 413) return fail(said(data, text.too_large));
    fail(said(data, text.post_failed));
  });

  function done(code, url) {
    $("completion-code").textContent = code;
    show("done");
    if (url) {
      $("redirect-link").href = url;
      $("redirect-note").hidden = false;
      setTimeout(() => { window.location.assign(url); }, 4000);
    }
  }

  if (!kindUi) return fail(text.no_questions);
  route().catch((e) => fail(String(e)));
})();
