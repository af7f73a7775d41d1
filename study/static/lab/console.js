// The experimenter's console of a lab session: polls the session's state, shows the next
// demonstration, releases trials ("Performed on the robot", or "Play clip on the display",
// which releases once the display reports the clip's end), saves the interview notes, and
// closes the session (after asking) or reopens it.
"use strict";
(function () {
  const root = document.getElementById("console");
  if (!root) return;
  const $ = (id) => document.getElementById(id);
  const base = root.dataset.root;
  const csrf = root.dataset.csrf;
  const count = Number(root.dataset.trialCount);
  const poll = Number(root.dataset.poll) || 1000;
  let state = null;
  let busy = false;
  // 24-hour clock time, as the server's own messages ("closed at 23:05") write it.
  const clock = (date) => date.toLocaleTimeString([], {
    hour: "2-digit", minute: "2-digit", second: "2-digit", hour12: false,
  });

  async function post(path, body) {
    let response;
    try {
      response = await fetch(base + path, {
        method: "POST",
        headers: { "Content-Type": "application/json", "X-CSRFToken": csrf },
        body: JSON.stringify(body || {}),
      });
    } catch (error) {
      return { status: 0, data: { error: "No connection to the server; try again." } };
    }
    // A reply that is not the lab's JSON (say, a proxy's error page) never counts as done.
    const data = await response.json().catch(() => null);
    if (data === null || response.redirected) {
      return { status: -1, data: { error: "The server's reply was not understood (HTTP " +
        response.status + "); nothing was saved. Reload the page." } };
    }
    return { status: response.status, data };
  }
  function fail(message) {
    $("lab-error").textContent = message || "";
    $("lab-error").hidden = !message;
  }

  function shownDemo(s) {
    if (s.trial_index !== null) return s.trial_index;
    // Before the trials, the first demonstration is the one to get ready.
    if (["consent", "demographics", "instructions"].includes(s.state)) return 0;
    return null;
  }

  function render(s) {
    state = s;
    $("lab-step").textContent = s.state;
    $("lab-trial").textContent = s.trial_index !== null ? String(s.trial_index + 1) : "–";
    $("lab-answered").textContent = String(s.answered);
    $("lab-closed-badge").hidden = !s.closed;
    showClosed(Boolean(s.closed));
    const index = shownDemo(s);
    for (const demo of document.querySelectorAll(".demo")) {
      demo.hidden = Number(demo.dataset.index) !== index;
    }
    $("next-none").hidden = index !== null;
    $("next-title").textContent = s.trial_index === null && index === 0
      ? "First demonstration (the participant is at the " + s.state + " step)"
      : "Next demonstration";
    const live = s.state === "trials" && !s.closed && !busy;
    $("performed").disabled = !live || s.released;
    // While the display plays a clip, a second press would only start it again.
    $("play-display").disabled = !live || Boolean(s.play);
    $("play-display").textContent = s.released ? "Play again on the display" : "Play clip on the display";
    let note = "";
    if (s.closed) note = "The lab session is closed.";
    else if (s.state === "trials") {
      if (s.released) {
        note = "Trial " + (s.trial_index + 1) + " of " + count + " released (" +
          (s.released_how === "display" ? "clip ended on the display" : "performed on the robot") +
          "); waiting for the participant's answer.";
      } else if (s.play) note = "The display is playing the clip; the question opens when it ends.";
      else note = "Give the demonstration, then press one of the buttons.";
    } else if (s.state === "post" || s.state === "done") {
      note = s.state === "done" ? "The participant has finished." : "The participant is answering the closing questions.";
    } else note = "The participant is at the " + s.state + " step on the tablet.";
    $("lab-release").textContent = note;
    adoptNotes(s.notes);
    if (s.answers) {
      $("answers-hidden").hidden = true;
      $("answers").hidden = false;
      $("answer-rows").replaceChildren(...s.answers.map((a) => {
        const tr = document.createElement("tr");
        const how = a.how === "display" ? "display" : a.how === "performed" ? "robot" : "";
        for (const value of [a.trial_index + 1, a.clip_id, a.property, a.time_ratio ?? "",
          a.element ?? "", a.answer, a.rt_ms ?? "", how]) {
          const td = document.createElement("td");
          td.textContent = String(value);
          tr.append(td);
        }
        return tr;
      }));
    }
  }

  async function refresh() {
    const response = await fetch(root.dataset.stateUrl, { headers: { Accept: "application/json" } });
    if (!response.ok || response.redirected) return;  // logged out or gone: keep what is shown
    render(await response.json());
  }

  async function act(path, body) {
    if (!state || state.trial_index === null) return;
    busy = true;
    render(state);
    const { status, data } = await post("/trials/" + state.trial_index + path, body);
    busy = false;
    if (status === 200) {
      fail("");
      await refresh();
    } else {
      fail(data.error || "The server refused (HTTP " + status + ").");
      await refresh().catch(() => {});
    }
  }
  $("performed").addEventListener("click", () => { act("/performed"); });
  $("play-display").addEventListener("click", () => { act("/play"); });

  // Closing asks first (the tablet stops at once); reopening lets the session go on.
  function showClosed(closed) {
    $("close-lab").hidden = closed;
    $("reopen-lab").hidden = !closed;
  }
  $("close-lab").addEventListener("click", () => {
    const unfinished = state && state.state !== "done";
    $("close-confirm-text").textContent = (unfinished
      ? "The participant has not finished (they are at the " + state.state + " step). " : "") +
      "The tablet and the display will say that the session has ended, and no further " +
      "demonstration can be released. You can reopen it afterwards.";
    $("close-confirm").showModal();
  });
  $("close-confirm").addEventListener("close", async () => {
    if ($("close-confirm").returnValue !== "close") return;
    const { status, data } = await post("/close");
    if (status !== 200) return fail(data.error || "Could not close the session.");
    showClosed(true);
    $("close-status").textContent = "closed " + clock(new Date(data.closed_at));
    render(Object.assign({}, state, data));
  });
  $("reopen-lab").addEventListener("click", async () => {
    const { status, data } = await post("/reopen");
    if (status !== 200) return fail(data.error || "Could not reopen the session.");
    showClosed(false);
    $("close-status").textContent = "reopened " + clock(new Date());
    render(Object.assign({}, state, data));
  });

  // Interview notes: saved after a pause in typing, on leaving the box, and with Save.
  // One save of a note at a time, each naming the version it replaces (base), so that an
  // older text never lands over a newer one, from this console or another.
  const timers = {};
  const saving = {};
  const conflict = {};  // the other version's saved_at, while this box's text was refused
  const max = Number(root.dataset.maxNote);
  async function save(question, pressed) {
    const box = $("note-" + question);
    const status = $("note-" + question + "-status");
    clearTimeout(timers[question]);
    if (question in conflict) {
      // Only Save replaces a version saved elsewhere, never a pause in typing.
      if (!pressed) return;
      box.dataset.base = conflict[question] || "";
      delete conflict[question];
    }
    if (saving[question]) {
      saving[question] = "again";  // saved once the one under way has its answer
      return;
    }
    const length = [...box.value].length;  // code points, as the server counts
    if (length > max) {
      status.textContent = "Too long: " + length + " characters, the limit is " + max + "; not saved.";
      status.classList.add("error");
      return;
    }
    status.textContent = "saving…";
    const sent = box.value;
    saving[question] = true;
    const { status: code, data } = await post("/notes/" + question, { text: sent, base: box.dataset.base || null });
    const again = saving[question] === "again";
    saving[question] = false;
    status.classList.toggle("error", code !== 200);
    if (code === 200) {
      box.dataset.saved = sent;
      box.dataset.base = data.saved_at;
      status.textContent = "saved " + clock(new Date(data.saved_at));
      if (again && box.value !== sent) save(question);
    } else if (code === 409 && data.field === "base") {
      conflict[question] = data.saved_at;
      status.textContent = "Not saved: another console saved this note at " +
        clock(new Date(data.saved_at)) + ". Save replaces it with the text here; " +
        "reload the page to see theirs.";
    } else status.textContent = data.error || "Not saved (HTTP " + code + ").";
  }
  function adoptNotes(notes) {
    // Another console's save shows here too, unless this box holds text of its own.
    for (const [question, note] of Object.entries(notes || {})) {
      const box = $("note-" + question);
      if (!box || saving[question] || question in conflict || box.value !== box.dataset.saved) continue;
      if (note.updated_at === box.dataset.base) continue;
      box.value = box.dataset.saved = note.text;
      box.dataset.base = note.updated_at;
      $("note-" + question + "-status").textContent = "saved " + clock(new Date(note.updated_at));
    }
  }
  for (const box of document.querySelectorAll("textarea.note-text")) {
    const question = box.dataset.question;
    box.dataset.saved = box.value;
    box.addEventListener("input", () => {
      if (question in conflict) return;  // its message stays until Save or a reload
      $("note-" + question + "-status").textContent = "not saved yet";
      clearTimeout(timers[question]);
      timers[question] = setTimeout(() => { save(question); }, 1200);
    });
    box.addEventListener("blur", () => { if (box.value !== box.dataset.saved) save(question); });
  }
  for (const button of document.querySelectorAll("button.save-note")) {
    button.addEventListener("click", () => { save(button.dataset.question, true); });
  }
  window.addEventListener("beforeunload", (event) => {
    const unsaved = [...document.querySelectorAll("textarea.note-text")].some((b) => b.value !== b.dataset.saved);
    if (unsaved) event.preventDefault();
  });

  refresh().catch(() => {});
  setInterval(() => { if (!busy) refresh().catch(() => {}); }, poll);
})();
