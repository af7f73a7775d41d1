// Element-recognition trials: the eight properties and "none of these", one to pick (see trial.js).
"use strict";
(function () {
  const types = (window.propcommTrialTypes = window.propcommTrialTypes || {});
  types["element-recognition"] = {
    fieldsets: ["chosen-set"],
    show(data, $, text) {
      const container = $("choices");
      const labels = data.choice_labels || {};
      // Shown by their labels in the page's language; the values sent stay the names.
      const shown = (text && text.labels) || {};
      container.replaceChildren();
      for (const value of data.choices) {
        const label = document.createElement("label");
        const input = document.createElement("input");
        input.type = "radio"; input.name = "chosen"; input.value = value; input.required = true;
        // A worded answer ("none of these") is a phrase, not a property name to capitalise.
        if (labels[value]) label.classList.add("phrase");
        label.append(input, document.createTextNode(" " + (shown[value] || labels[value] || value)));
        container.append(label);
      }
    },
    picked(form) {
      return form.querySelector("input[name=chosen]:checked") !== null;
    },
    answer(form) {
      return { chosen: form.querySelector("input[name=chosen]:checked").value };
    },
  };
})();
