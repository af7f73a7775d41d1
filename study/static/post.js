// The post-study form says in words when an answer is over its length, before anything is
// sent and without cutting the text (a maxlength attribute would silently drop a long paste).
// An answer over the limit marks its box invalid, so the browser does not submit the form
// and trial.js never sends it; the text stays where the participant typed it.
"use strict";
(function () {
  const form = document.getElementById("post-form");
  if (!form) return;
  const boxes = [...form.querySelectorAll("textarea[data-max-chars]")];
  const number = (n) => n.toLocaleString("en");

  function noteFor(box) {
    return document.getElementById(box.id + "-limit");
  }
  function check(box) {
    const max = Number(box.dataset.maxChars);
    const length = box.value.length;  // UTF-16 units: never fewer than the server counts
    const note = noteFor(box);
    let message = "";
    if (length > max) {
      message = "This answer has " + number(length) + " characters; the limit is " + number(max) +
        ". Please shorten it by " + number(length - max) + " characters; nothing has been sent yet.";
    }
    box.setCustomValidity(message);
    note.classList.toggle("error", message !== "");
    // Count down near the limit, so nobody meets it by surprise.
    note.textContent = message || (length >= max * 0.9 ? number(max - length) + " characters left." : "");
    note.hidden = note.textContent === "";
    return message === "";
  }
  function checkTotal() {
    // The whole request must fit the server's limit too (its bound fits any valid form;
    // this guards a deployment that lowered it).
    const body = JSON.stringify({ comments: boxes.map((b) => b.value) });
    const size = new TextEncoder().encode(body).length;
    const last = boxes[boxes.length - 1];
    const maxBytes = Number(form.dataset.maxBytes);  // read now: a page may be told less
    if (!maxBytes || size <= maxBytes) return true;
    last.setCustomValidity("Your answers are too long to send together (" + number(size) +
      " bytes, the limit is " + number(maxBytes) + "). Please shorten them; nothing has been sent yet.");
    noteFor(last).textContent = last.validationMessage;
    noteFor(last).classList.add("error");
    noteFor(last).hidden = false;
    return false;
  }
  for (const box of boxes) box.addEventListener("input", () => { check(box); });
  // Runs before the browser validates the form: the messages are current when it does.
  form.querySelector("button[type=submit]").addEventListener("click", () => {
    const each = boxes.map(check).every(Boolean);
    if (each) checkTotal();
  });
})();
