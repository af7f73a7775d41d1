// Recognition trials: offer the eight properties alike, read the best (and plausible) ones.
"use strict";
(function () {
  const types = (window.propcommTrialTypes = window.propcommTrialTypes || {});
  function choiceList(container, name, type, choices) {
    container.replaceChildren();
    for (const value of choices) {
      const label = document.createElement("label");
      const input = document.createElement("input");
      input.type = type; input.name = name; input.value = value;
      if (type === "radio") input.required = true;
      label.append(input, document.createTextNode(" " + value));
      container.append(label);
    }
  }
  types.recognition = {
    fieldsets: ["chosen-set", "plausible-set"],
    show(data, $) {
      choiceList($("choices"), "chosen", "radio", data.choices);
      if ($("plausible-choices")) choiceList($("plausible-choices"), "plausible", "checkbox", data.choices);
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
