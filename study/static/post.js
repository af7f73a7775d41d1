// The post-study form says in words when an answer is over its length, before anything is
// sent and without cutting the text (a maxlength attribute would silently drop a long paste).
// An answer over the limit marks its box invalid, so the browser does not submit the form
// and the session script never sends it; the text stays where the participant typed it.
"use strict";
(function () {
  const form = document.getElementById("post-form");
  if (!form || !window.propcomm) return;
  const boxes = [...form.querySelectorAll("textarea[data-max-chars]")];
  // The texts and the number format are the page's language (study.i18n.page_text).
  const { format, characters } = window.propcomm;
  const text = window.propcomm.text();
  const number = (n) => n.toLocaleString(text.language);
  const rules = new Intl.PluralRules(text.language);
  // A count with its noun in the right plural form (the forms come from the catalogue).
  const counted = (forms, n) => format(forms[rules.select(n)] || forms.other, { num: number(n) });

  function noteFor(box) {
    return document.getElementById(box.id + "-limit");
  }
  function check(box) {
    const max = Number(box.dataset.maxChars);
    const length = characters(box.value);  // code points, as the server counts
    const note = noteFor(box);
    let message = "";
    if (length > max) {
      message = format(text.answer_too_long, {
        length: counted(text.characters, length), max: number(max),
        over: counted(text.characters, length - max),
      });
    }
    box.setCustomValidity(message);
    note.classList.toggle("error", message !== "");
    // Count down near the limit, so nobody meets it by surprise.
    note.textContent = message || (length >= max * 0.9 ? counted(text.characters_left, max - length) : "");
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
    last.setCustomValidity(format(text.answers_too_long, {
      size: counted(text.bytes, size), max: counted(text.bytes, maxBytes),
    }));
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
