// The participant's tablet in a lab session: the session core (session.js) with the
// experimenter's release as what unlocks a trial. There is no video: each trial's question
// stays locked ("Please watch the robot") until the console releases it, which this page
// learns by polling the lab session's state; the reaction time is measured from the
// release itself (the server says how long ago it was). When the experimenter closes the
// session, the page says so and sends nothing more.
"use strict";
(function () {
  const root = document.getElementById("session");
  if (!root || !window.propcomm) return;
  const $ = (id) => document.getElementById(id);
  const poll = Number(root.dataset.poll) || 500;
  let releasedAt = null;  // performance.now() of the release, on this page's clock
  let core = null;
  let closed = false;

  async function check() {
    let state = null;
    try {
      const response = await fetch(root.dataset.stateUrl, { headers: { Accept: "application/json" } });
      if (response.ok) state = await response.json();
    } catch (e) { /* offline for a moment: ask again */ }
    if (state && core) react(state);
  }
  function react(state) {
    if (state.closed) {
      if (!closed) core.end();
      closed = true;
      return;
    }
    // Reopened by the experimenter: the page itself is served afresh, with the session.
    if (closed) return window.location.reload();
    const trial = core.trial();
    if (!trial || $("step-trial").hidden) return;
    if (state.state !== "trials" || state.trial_index !== trial.index) return core.route();  // answered elsewhere
    if (state.released && releasedAt === null) {
      releasedAt = performance.now() - (state.released_ago_ms || 0);
      core.setAnswerEnabled(true);
    }
  }

  const adapter = {
    number: "demonstration_number",
    nextFailed: "invalid_link",
    beginFailed: "lab_begin_failed",
    start() { setInterval(check, poll); },
    present() {
      releasedAt = null;
      check();
    },
    locked(locked) {
      $("lab-wait").classList.toggle("released", !locked);
      $("lab-wait-title").textContent = locked ? core.text.watch : core.text.answer_now;
      $("lab-wait-note").hidden = !locked;
    },
    answerable: () => releasedAt !== null,
    timing: () => ({
      rt_ms: Math.max(0, Math.round(performance.now() - releasedAt)),
      replays: 0,
      playback_errors: 0,
    }),
    sent(reply) {
      if (window.propcomm.tooEarly(reply)) {
        // Not released after all (e.g. another tab): lock again and wait for the release.
        releasedAt = null;
        core.setAnswerEnabled(false);
        return null;
      }
      return reply;
    },
    done() { core.show("done"); },
    finished() { core.show("done"); },
  };

  core = window.propcomm.runSession(adapter);
})();
