// Join a study: reuse a stored token if this browser already joined, else ask the API.
"use strict";
(function () {
  const box = document.getElementById("join");
  const start = document.getElementById("start");
  if (!box || !start) return;
  const slug = box.dataset.slug;
  const key = "propcomm:" + slug;
  const errorBox = document.getElementById("join-error");
  const query = new URLSearchParams(window.location.search);
  const text = JSON.parse(document.getElementById("page-text").textContent);
  // The session page keeps an explicit ?lang= (it also knows the language recorded here).
  const lang = query.get("lang") ? "?lang=" + encodeURIComponent(query.get("lang")) : "";
  const go = (token) => {
    window.location.assign(box.dataset.session.replace("TOKEN", encodeURIComponent(token)) + lang);
  };

  async function join() {
    start.disabled = true;
    // The language this page is shown in is the one the participant's pages keep.
    const body = { language: text.language };
    // Prolific (and similar recruiters) pass their ids in the link.
    const pid = query.get("PROLIFIC_PID") || query.get("external_id");
    if (pid) body.external_id = pid;
    if (query.get("STUDY_ID")) body.study_id = query.get("STUDY_ID");
    if (query.get("SESSION_ID")) body.session_id = query.get("SESSION_ID");
    const stored = window.localStorage.getItem(key);
    // A known external id resumes only with proof that this browser joined as it.
    if (stored) body.token = stored;
    if (stored && !pid) {
      const check = await fetch("/api/v1/participants/" + encodeURIComponent(stored));
      if (check.ok) return go(stored);
    }
    const response = await fetch(box.dataset.api, {
      method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body),
    });
    const data = await response.json().catch(() => ({}));
    if (response.ok) {
      window.localStorage.setItem(key, data.token);
      return go(data.token);
    }
    errorBox.textContent = (text.api_language === text.language && data.error) || text.join_failed;
    errorBox.hidden = false;
    start.disabled = false;
  }
  start.addEventListener("click", () => {
    // A thrown error is the browser's own English (offline: "Failed to fetch"); say the
    // page's sentence instead.
    join().catch(() => { errorBox.textContent = text.no_connection; errorBox.hidden = false; start.disabled = false; });
  });
})();
