// The participant's tablet in a lab session: the same steps and API as the online session
// page (consent, demographics, instructions, trials, post-study questions), but no video:
// each trial's question stays locked ("Please watch the robot") until the experimenter
// releases it, which this page learns by polling the lab session's state. The reaction
// time is measured from the release itself (the server says how long ago it was).
"use strict";
(function () {
  const root = document.getElementById("session");
  if (!root) return;
  const api = root.dataset.api;
  // Every text this script shows comes from the page, in the page's language (study.i18n).
  const text = JSON.parse(document.getElementById("page-text").textContent);
  const format = (template, values) =>
    template.replace(/%\((\w+)\)s/g, (whole, name) => (name in values ? String(values[name]) : whole));
  // The API's own messages are in one language; a page in another shows its own sentence.
  const said = (data, own) => ((text.api_language === text.language || data.offline) && data.error) || own;
  const kindUi = (window.propcommTrialTypes || {})[root.dataset.kind];
  const poll = Number(root.dataset.poll) || 500;
  const $ = (id) => document.getElementById(id);
  const steps = ["consent", "demographics", "instructions", "trial", "post", "done"];
  let trial = null;
  let releasedAt = null;  // performance.now() of the release, on this page's clock
  let waiting = null;

  function show(step) {
    for (const s of steps) $("step-" + s).hidden = s !== step;
    $("status").hidden = true;
    $("error").hidden = true;
  }
  function fail(message) {
    $("error").textContent = message;
    $("error").hidden = false;
  }
  async function call(method, url, body) {
    const init = { method, headers: {} };
    if (body !== undefined) {
      init.headers["Content-Type"] = "application/json";
      init.body = JSON.stringify(body);
    }
    let response;
    try {
      response = await fetch(url, init);
    } catch (error) {
      return { status: 0, data: { error: text.no_connection, offline: true } };
    }
    const data = await response.json().catch(() => ({}));
    return { status: response.status, data };
  }

  async function route() {
    const { status, data } = await call("GET", api);
    if (status !== 200) return fail(said(data, text.invalid_link));
    // The server keeps every step, so a reload resumes where the session is.
    if (data.state === "trials") return nextTrial();
    show(data.state);
  }

  function setLocked(locked) {
    for (const id of kindUi.fieldsets) if ($(id)) $(id).disabled = locked;
    $("lab-wait").classList.toggle("released", !locked);
    $("lab-wait-title").textContent = locked ? text.watch : text.answer_now;
    $("lab-wait-note").hidden = !locked;
    updateSubmit();
  }
  function updateSubmit() {
    const picked = kindUi.picked($("answer-form"));
    $("submit-answer").disabled = !(picked && releasedAt !== null);
  }

  async function nextTrial() {
    const { status, data } = await call("GET", api + "/trials/next");
    if (status !== 200) return fail(said(data, text.invalid_link));
    return showTrial(data);
  }

  function showTrial(data) {
    if (data.done) return route();
    trial = data;
    releasedAt = null;
    $("answer-form").reset();
    $("trial-number").textContent = format(text.demonstration_number, { number: data.index + 1 });
    const instruction = catchInstruction(data);
    $("catch-instruction").textContent = instruction;
    $("catch-instruction").hidden = !instruction;
    $("trial-progress").value = data.index;
    kindUi.show(data, $, text);
    setLocked(true);
    show("trial");
    waitForRelease(data.index);
  }

  function catchInstruction(data) {
    // Worded from the expected answer in the page's language, as on the session page.
    if (data.catch_expected === undefined || data.catch_expected === null) return "";
    const expected = String(data.catch_expected);
    if (/^[+-]?\d+$/.test(expected)) {
      const value = Number(expected);
      return format(text.catch_rating, { answer: value > 0 ? "+" + value : String(value) });
    }
    return format(text.catch_choice, { answer: text.labels[expected] || expected });
  }

  function waitForRelease(index) {
    clearTimeout(waiting);
    const check = async () => {
      if (!trial || trial.index !== index) return;
      let state = null;
      try {
        const response = await fetch(root.dataset.stateUrl, { headers: { Accept: "application/json" } });
        if (response.ok) state = await response.json();
      } catch (e) { /* offline for a moment: ask again */ }
      if (state && state.state !== "trials") return route();
      if (state && state.trial_index !== index) return nextTrial();  // answered elsewhere
      if (state && state.released) {
        releasedAt = performance.now() - (state.released_ago_ms || 0);
        setLocked(false);
        return;
      }
      waiting = setTimeout(check, poll);
    };
    check();
  }

  $("answer-form").addEventListener("change", updateSubmit);
  $("answer-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    if (!trial || releasedAt === null) return;
    $("submit-answer").disabled = true;
    $("error").hidden = true;
    const body = {
      rt_ms: Math.max(0, Math.round(performance.now() - releasedAt)),
      replays: 0,
      playback_errors: 0,
    };
    Object.assign(body, kindUi.answer($("answer-form"), $));
    const { status, data } = await call("POST", api + "/trials/" + trial.index, body);
    if (status === 422 && data.field === "timing") {
      // Not released after all (e.g. another tab): lock again and wait for the release.
      setLocked(true);
      releasedAt = null;
      return waitForRelease(trial.index);
    }
    if (status === 201 || status === 200 || status === 409) {
      if (data.state && data.state !== "trials") return route();
      // The reply carries the next trial, not yet released: show it locked.
      if (data.next_trial) return showTrial(data.next_trial);
      return nextTrial();
    }
    $("submit-answer").disabled = false;
    fail(said(data, text.answer_failed));
  });

  $("consent-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    const { status, data } = await call("POST", api + "/consent", { agree: $("agree").checked });
    if (status === 200) return route();
    fail(said(data, text.consent_failed));
  });
  $("demographics-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    const { status, data } = await call("POST", api + "/demographics", {
      age: Number($("age").value), gender: $("gender").value,
    });
    if (status === 200) return route();
    fail(said(data, text.demographics_failed));
  });
  $("begin").addEventListener("click", async () => {
    const { status, data } = await call("POST", api + "/instructions", {});
    if (status === 200) return route();
    fail(said(data, text.lab_begin_failed));
  });
  $("post-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    const answers = [...document.querySelectorAll("textarea.prompt")].map((t) => t.value);
    const { status, data } = await call("POST", api + "/post", { comments: $("comments").value, answers });
    if (status === 200) return show("done");
    fail(said(data, text.post_failed));
  });

  if (!kindUi) return fail(text.no_questions);
  route().catch((e) => fail(String(e)));
})();
