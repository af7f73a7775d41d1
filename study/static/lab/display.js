// The lab's second screen: polls the session's state, plays the clip the console asked
// for and reports its end, which releases the trial on the tablet. No controls, and
// between clips a blank screen: nothing here names the condition. A closed session's
// screen says that it has ended.
"use strict";
(function () {
  const root = document.getElementById("display");
  if (!root) return;
  const text = JSON.parse(document.getElementById("page-text").textContent);
  const video = document.getElementById("display-clip");
  const error = document.getElementById("display-error");
  const poll = Number(root.dataset.poll) || 500;
  let playing = null;  // {id, index} of the play request on screen
  let reported = new Set();
  let pending = null;  // the id of the play request the last poll still showed open

  async function report(play) {
    // Sent until the server has it, however long the network is down, while the play
    // request is still open: a lost report would leave the trial locked.
    for (;;) {
      try {
        const response = await fetch(root.dataset.root + "/trials/" + play.index + "/ended", {
          method: "POST",
          headers: { "Content-Type": "application/json", "X-CSRFToken": root.dataset.csrf },
          body: JSON.stringify({ play: play.id }),
        });
        if (response.ok || response.status === 409) return;
      } catch (e) { /* offline for a moment: try again */ }
      await new Promise((resolve) => setTimeout(resolve, 500));
      if (pending !== play.id) return;  // released, answered or asked again meanwhile
    }
  }
  function blank() {
    video.pause();
    video.removeAttribute("src");
    video.load();
    video.hidden = true;
  }
  video.addEventListener("ended", () => {
    if (!playing) return;
    const done = playing;
    reported.add(done.id);
    playing = null;
    blank();
    report(done);
  });
  video.addEventListener("error", () => {
    if (!playing || !video.getAttribute("src")) return;
    error.textContent = text.error;
    error.hidden = false;
  });

  async function refresh() {
    const response = await fetch(root.dataset.stateUrl, { headers: { Accept: "application/json" } });
    if (!response.ok) return;
    const state = await response.json();
    // A closed session: the screen says it has ended (and nothing plays) until reopened.
    document.getElementById("display-ended").hidden = !state.closed;
    if (state.closed && playing) {
      playing = null;
      blank();
    }
    const play = state.play;
    pending = play ? play.id : null;
    if (play && !reported.has(play.id) && (!playing || playing.id !== play.id)) {
      // A new request, or one a reload of this page left unplayed: play it from the start.
      playing = { id: play.id, index: state.trial_index };
      error.hidden = true;
      video.hidden = false;
      video.src = play.clip_url;
      video.play().catch(() => {});
    } else if (!play && playing) {
      playing = null;  // the trial moved on meanwhile
      blank();
    }
  }
  refresh().catch(() => {});
  setInterval(() => { refresh().catch(() => {}); }, poll);
})();
