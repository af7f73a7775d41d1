// Layout of the trial step: the player takes the clip's own shape (no black bars), and is
// as tall as leaves room for the question and Next in the same window (1280x720 and up,
// a phone too); when that would make it too small, it keeps a floor and, when a clip ends,
// Next is scrolled into view beside it (on a phone the clip stays pinned at the top, see
// style.css). Playback and answers are trial.js's.
"use strict";
(function () {
  const root = document.getElementById("session");
  const video = document.getElementById("clip");
  const step = document.getElementById("step-trial");
  if (!root || !video || !step) return;
  // The smallest clip height worth keeping (px); below it the page scrolls instead.
  const FLOOR = 150;
  // The tallest a clip is shown (px), as style.css's budget.
  const CEILING = 420;
  const shape = (aspect) => { if (aspect) root.style.setProperty("--clip-aspect", aspect); };
  // The manifest's size first, so the box does not jump; the file's own once it is known.
  shape(root.dataset.clipAspect);
  for (const v of document.querySelectorAll("video.familiarisation, #clip")) {
    v.addEventListener("loadedmetadata", () => {
      if (v.videoWidth && v.videoHeight) {
        (v.id === "clip" ? root : v).style.setProperty("--clip-aspect", v.videoWidth + " / " + v.videoHeight);
      }
    });
  }

  // The height the clip may have: the window less everything else of the page above the
  // bottom of the trial card (its margin included), the page scrolled to the top.
  function fit() {
    if (step.hidden) return;
    const card = step.getBoundingClientRect();
    const clip = video.getBoundingClientRect();
    const style = window.getComputedStyle(step);
    const below = parseFloat(style.marginBottom) + parseFloat(window.getComputedStyle(document.querySelector("main")).paddingBottom);
    const rest = card.bottom + window.scrollY - clip.height + below;
    const room = Math.floor(window.innerHeight - rest);
    const height = Math.max(FLOOR, Math.min(CEILING, room));
    const current = root.style.getPropertyValue("--clip-h");
    if (current !== height + "px") root.style.setProperty("--clip-h", height + "px");
  }
  // The answers' height changes with the trial (its choices, an attention check's note),
  // the window's with the device: fit again on either.
  const watch = new ResizeObserver(() => { fit(); });
  watch.observe(document.getElementById("answer-form"));
  watch.observe(document.getElementById("catch-instruction"));
  window.addEventListener("resize", fit);

  function inView(element) {
    const box = element.getBoundingClientRect();
    return box.top >= 0 && box.bottom <= window.innerHeight;
  }
  video.addEventListener("ended", () => {
    const next = document.getElementById("submit-answer");
    // After trial.js has unlocked the answer (it listens too): scroll only if needed.
    window.requestAnimationFrame(() => {
      if (next && !inView(next)) next.scrollIntoView({ block: "end" });
    });
  });
})();
