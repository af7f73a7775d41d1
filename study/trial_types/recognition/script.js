// Recognition trials: offer the eight properties alike, read the best (and plausible) ones.
"use strict";
(function () {
  const types = (window.propcommTrialTypes = window.propcommTrialTypes || {});
  function choiceList(container, name, type, choices, labels, shown) {
    container.replaceChildren();
    for (const value of choices) {
      const label = document.createElement("label");
      const input = document.createElement("input");
      input.type = type; input.name = name; input.value = value;
      if (type === "radio") input.required = true;
      // A group answer ("temperature") is shown by its label ("hot or cold"); every
      // answer by its label in the page's language, while the value sent stays the name.
      const text = shown[value] || labels[value] || value;
      if (labels[value]) label.className = "phrase";
      label.append(input, document.createTextNode(" " + text));
      container.append(label);
    }
  }
  types.recognition = {
    fieldsets: ["chosen-set", "plausible-set"],
    show(data, $, text) {
      const labels = data.choice_labels || {};
      const shown = (text && text.labels) || {};
      choiceList($("choices"), "chosen", "radio", data.choices, labels, shown);
      // Plausible properties are single properties; groups are offered only as the answer.
      const single = data.choices.filter((c) => !(c in labels));
      if ($("plausible-choices")) choiceList($("plausible-choices"), "plausible", "checkbox", single, labels, shown);
    },
    picked(form) {
      return form.querySelector("input[name=chosen]:checked") !== null;
    },
    answer(form, $) {
      const body = { chosen: form.querySelector("input[name=chosen]:checked").value };
      if ($("plausible-choices")) {
        body.plausible = [...form.querySelectorAll("input[name=plausible]:checked")].map((i) => i.value);
      }
      return body;
    },
  };
})();
