// The session core both participant pages share (the online session page and the lab
// tablet): consent, demographics, instructions, trials, post-study questions, done, over
// the participant API. What unlocks a trial and what its answer carries besides the
// answer itself comes from an adapter (trial.js: the clip and the viewing rule;
// lab/tablet.js: the experimenter's release); what a trial asks and how its answer is
// read comes from the trial type's renderer (static/types/<kind>.js).
"use strict";
(function () {
  const propcomm = (window.propcomm = window.propcomm || {});
  const $ = (id) => document.getElementById(id);

  // Fill %(name)s placeholders as the catalogue writes them.
  propcomm.format = (template, values) =>
    template.replace(/%\((\w+)\)s/g, (whole, name) => (name in values ? String(values[name]) : whole));
  // Every text a script shows comes from the page, in the page's language (study.i18n).
  propcomm.text = () => JSON.parse($("page-text").textContent);
  // The length the server counts: code points, so an emoji (two UTF-16 units) is one.
  propcomm.characters = (value) => [...value].length;
  // The API's refusal of an answer sent before its trial could have been watched: a
  // conflict (409) naming "timing", with how long to wait before sending it again.
  propcomm.tooEarly = (reply) => reply.status === 409 && reply.data.field === "timing";
  // A signed scale value as the page writes it: one minus sign (U+2212), a plus sign.
  propcomm.signed = (value) => (value > 0 ? "+" + value : value < 0 ? "\u2212" + -value : "0");

  // Focus without scrolling: the layout keeps the question in view (see style.css).
  function focus(element) {
    if (!element) return;
    if (element.tabIndex < 0 && !element.hasAttribute("tabindex")) element.tabIndex = -1;
    element.focus({ preventScroll: true });
  }

  propcomm.runSession = function (adapter) {
    const root = $("session");
    const api = root.dataset.api;
    const text = propcomm.text();
    const kindUi = (window.propcommTrialTypes || {})[root.dataset.kind];
    const steps = ["consent", "demographics", "instructions", "trial", "post", "done", "ended"];
    // The API's own messages are in one language; a page in another shows its own sentence
    // (the offline message is the page's own).
    const said = (data, own) =>
      ((text.api_language === text.language || data.offline) && data.error) || own;
    let trial = null;
    let ended = false;

    function show(step) {
      const changed = $("step-" + step).hidden;
      for (const s of steps) if ($("step-" + s)) $("step-" + s).hidden = s !== step;
      $("status").hidden = true;
      $("error").hidden = true;
      // Keyboard and screen-reader users go on from the new step's heading, not <body>.
      if (changed && step !== "trial") focus($("step-" + step).querySelector("h1"));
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
        // Offline or the reply was lost: status 0, so the step can be retried; the server
        // treats the same answer sent again as a replay, never as a second answer.
        return { status: 0, data: { error: text.no_connection, offline: true } };
      }
      const data = await response.json().catch(() => ({}));
      return { status: response.status, data };
    }

    async function route() {
      if (ended) return;
      const { status, data } = await call("GET", "");
      if (status !== 200) return fail(said(data, text.invalid_link));
      // The server keeps every step, the instructions included, so a reload resumes there.
      if (data.state === "trials") return nextTrial();
      if (data.state === "done") return adapter.done(data, core);
      show(data.state);
    }

    function catchInstruction(data) {
      // Worded here from the expected answer, so it is in the page's language; the API's
      // catch_instruction is the same sentence in English.
      if (data.catch_expected === undefined || data.catch_expected === null) return "";
      const expected = String(data.catch_expected);
      if (/^[+-]?\d+$/.test(expected)) {
        return propcomm.format(text.catch_rating, { answer: propcomm.signed(Number(expected)) });
      }
      return propcomm.format(text.catch_choice, { answer: text.labels[expected] || expected });
    }

    function updateSubmit() {
      const picked = kindUi.picked($("answer-form"));
      $("submit-answer").disabled = !(picked && trial && adapter.answerable());
    }
    function setAnswerEnabled(enabled) {
      const sets = kindUi.fieldsets.map($).filter(Boolean);
      const unlocking = enabled && sets.length > 0 && sets[0].disabled;
      for (const set of sets) set.disabled = !enabled;
      if (adapter.locked) adapter.locked(!enabled);
      updateSubmit();
      // Locked, the question has the focus; once unlocked (not again after a replay), the
      // first answer: keyboard and screen-reader users go on from there.
      if (unlocking) focus(sets[0].querySelector("input"));
      else if (!enabled && sets.length) focus(sets[0].querySelector("legend"));
    }

    async function nextTrial() {
      const { status, data } = await call("GET", "/trials/next");
      if (status !== 200) return fail(said(data, text[adapter.nextFailed]));
      return showTrial(data);
    }
    function showTrial(data) {
      if (data.done) return route();
      trial = data;
      $("answer-form").reset();
      $("trial-number").textContent = propcomm.format(text[adapter.number], { number: data.index + 1 });
      // An attention check says in plain words which answer to give for this trial.
      const instruction = catchInstruction(data);
      $("catch-instruction").textContent = instruction;
      $("catch-instruction").hidden = !instruction;
      $("trial-progress").value = data.index;
      kindUi.show(data, $, text);
      show("trial");
      setAnswerEnabled(false);
      adapter.present(data, core);
    }

    async function submit(event) {
      event.preventDefault();
      if (!trial || !adapter.answerable()) return;
      $("submit-answer").disabled = true;
      $("error").hidden = true;  // a retry clears the last failure until it fails again
      const body = Object.assign(adapter.timing(), kindUi.answer($("answer-form"), $));
      const send = () => call("POST", "/trials/" + trial.index, body);
      const reply = await adapter.sent(await send(), send, core);
      if (!reply) return;  // the adapter took the reply over (the trial waits again)
      const { status, data } = reply;
      // Any other 409 means the server expects another trial (e.g. answered in another
      // tab): resync. Still too early after the adapter's waits: keep the answer, say so.
      if (status === 201 || status === 200 || (status === 409 && !propcomm.tooEarly(reply))) {
        if (data.state && data.state !== "trials") return route();
        // The reply carries the next trial (already served), so no second request; the
        // adapter still decides when that trial may be answered.
        if (data.next_trial) return showTrial(data.next_trial);
        return nextTrial();
      }
      $("submit-answer").disabled = false;
      fail(said(data, text.answer_failed));
    }

    // Sends one step's answer; the next step is the server's to say.
    function step(form, path, body, failed) {
      $(form).addEventListener("submit", async (event) => {
        event.preventDefault();
        const { status, data } = await call("POST", path, body());
        if (status === 200) return path === "/post" ? adapter.finished(data, core) : route();
        if (status === 413) return fail(said(data, text.too_large));
        fail(said(data, text[failed]));
      });
    }

    const core = {
      text, show, fail, route, said, focus, setAnswerEnabled, updateSubmit,
      trial: () => trial,
      // The session has ended for this page (a closed lab session): nothing more is sent.
      end() {
        ended = true;
        trial = null;
        show("ended");
      },
    };

    $("answer-form").addEventListener("change", updateSubmit);
    $("answer-form").addEventListener("submit", submit);
    step("consent-form", "/consent", () => ({ agree: $("agree").checked }), "consent_failed");
    step("demographics-form", "/demographics",
      () => ({ age: Number($("age").value), gender: $("gender").value }), "demographics_failed");
    step("post-form", "/post", () => ({
      comments: $("comments").value,
      answers: [...document.querySelectorAll("textarea.prompt")].map((t) => t.value),
    }), "post_failed");
    $("begin").addEventListener("click", async () => {
      if (adapter.beforeBegin) adapter.beforeBegin();
      const { status, data } = await call("POST", "/instructions", {});
      if (status === 200) return route();
      fail(said(data, text[adapter.beginFailed]));
    });

    if (!kindUi) return fail(text.no_questions);
    if (adapter.start) adapter.start(core);
    route().catch((e) => fail(String(e)));
    return core;
  };
})();
