// Rating trials: name the property in the question, read the -3..+3 scale (see trial.js).
"use strict";
(function () {
  const types = (window.propcommTrialTypes = window.propcommTrialTypes || {});
  types.rating = {
    fieldsets: ["rating-set"],
    show(data, $, text) {
      // The API names the property; the page shows its label in the page's language.
      const label = (text && text.labels[data.property]) || String(data.property);
      $("property-name").textContent = label.toUpperCase();
    },
    picked(form) {
      return form.querySelector("input[name=rating]:checked") !== null;
    },
    answer(form) {
      return { rating: Number(form.querySelector("input[name=rating]:checked").value) };
    },
  };
})();
