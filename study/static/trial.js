// The online session page: the session core (session.js) with the clip as what unlocks a
// trial. The answer unlocks when the clip has played to its end (or has failed twice);
// the answer carries the reaction time from that end, how much was watched, the replays
// and the playback errors, and an answer the server finds early is sent again after its wait.
"use strict";
(function () {
  const root = document.getElementById("session");
  if (!root || !window.propcomm) return;
  const $ = (id) => document.getElementById(id);
  const video = $("clip");
  const MAX_PLAYBACK_ERRORS = 2;
  let metrics = null;
  let core = null;

  const play = () => { video.play().catch(() => { video.controls = true; }); };  // autoplay refused: let them press play
  function unlock() {
    if (metrics.endedAt === null) metrics.endedAt = performance.now();
    core.setAnswerEnabled(true);
  }

  const adapter = {
    number: "video_number",
    nextFailed: "next_failed",
    beginFailed: "begin_failed",
    present(data) {
      metrics = { endedAt: null, maxTime: 0, replays: 0, errors: 0 };
      $("playback-note").hidden = true;
      $("playback-error").hidden = true;
      if (data.poster_url) video.poster = data.poster_url; else video.removeAttribute("poster");
      video.src = data.clip_url;
      play();
      // Fetch the next clip while this one plays, so it starts without a wait.
      if (data.next_clip_url) { $("preload").src = data.next_clip_url; $("preload").load(); }
    },
    locked(locked) { $("replay").disabled = locked; },
    answerable: () => metrics !== null && metrics.endedAt !== null,
    timing: () => ({
      rt_ms: Math.round(performance.now() - metrics.endedAt),
      watched_fraction: Math.min(1, Math.round(metrics.maxTime * 1000) / 1000),
      replays: metrics.replays,
      playback_errors: metrics.errors,
    }),
    async sent(reply, send) {
      // 409 "timing": the server counts the clip from when it served the trial, so an
      // answer can arrive a moment early (a clip that started late is still fine here).
      // Wait retry_after_ms and send the same answer again; it is never dropped.
      for (let tries = 0; window.propcomm.tooEarly(reply) && tries < 5; tries++) {
        await new Promise((resolve) => setTimeout(resolve, Math.max(50, reply.data.retry_after_ms || 0)));
        reply = await send();
      }
      return reply;
    },
    beforeBegin() {
      for (const v of document.querySelectorAll("video.familiarisation")) v.pause();
    },
    done(data) { done(data.completion_code, data.completion_url); },
    finished(data) { done(data.completion_code, data.completion_url); },
  };

  function done(code, url) {
    $("completion-code").textContent = code;
    core.show("done");
    if (url) {
      $("redirect-link").href = url;
      $("redirect-note").hidden = false;
      $("close-note").hidden = true;  // the recruiter's page comes next, not a closed tab
      setTimeout(() => { window.location.assign(url); }, 4000);
    }
  }

  video.addEventListener("timeupdate", () => {
    if (metrics && video.duration) metrics.maxTime = Math.max(metrics.maxTime, video.currentTime / video.duration);
  });
  video.addEventListener("ended", () => {
    if (!metrics) return;
    metrics.maxTime = 1;
    video.controls = false;
    unlock();
  });
  video.addEventListener("error", () => {
    if (!metrics || !video.getAttribute("src")) return;
    metrics.errors += 1;
    $("playback-error").hidden = false;
    // After a failed retry, do not trap the participant: unlock the answer, and the
    // stored playback_errors and watched_fraction let the analysis exclude the trial.
    if (metrics.errors >= MAX_PLAYBACK_ERRORS && metrics.endedAt === null) {
      $("playback-note").hidden = false;
      unlock();
    }
  });
  $("retry").addEventListener("click", () => {
    $("playback-error").hidden = true;
    video.load();
    play();
  });
  $("replay").addEventListener("click", () => {
    metrics.replays += 1;
    video.currentTime = 0;
    play();
  });

  core = window.propcomm.runSession(adapter);
})();
