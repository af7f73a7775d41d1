// A closed lab session's tablet or display: it asks now and then whether the experimenter
// has reopened the session, and if so loads the page afresh (with the session again).
"use strict";
(function () {
  const root = document.getElementById("ended");
  if (!root) return;
  const poll = Number(root.dataset.poll) || 2000;
  setInterval(async () => {
    try {
      const response = await fetch(root.dataset.stateUrl, { headers: { Accept: "application/json" } });
      if (response.ok && !(await response.json()).closed) window.location.reload();
    } catch (e) { /* offline for a moment: ask again */ }
  }, poll);
})();
