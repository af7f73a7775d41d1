// Layout of the trial step: the player takes the clip's own shape (no black bars), and
// when a clip ends the answer and Next are brought into view beside it (on a phone the
// clip stays pinned at the top, see style.css). Playback and answers are trial.js's.
"use strict";
(function () {
  const root = document.getElementById("session");
  const video = document.getElementById("clip");
  if (!root || !video) return;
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
