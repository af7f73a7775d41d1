// Keep the study page's progress table live by polling the progress endpoint.
"use strict";
(function () {
  const table = document.getElementById("progress");
  if (!table) return;
  const body = document.getElementById("progress-rows");
  const total = document.getElementById("progress-total");
  const stamp = document.getElementById("progress-updated");
  const keys = ["started", "completed", "active", "abandoned"];

  function cells(first, values, tag) {
    const tr = document.createElement("tr");
    for (const value of [first, ...values]) {
      const cell = document.createElement(tag);
      cell.textContent = String(value);
      tr.append(cell);
    }
    return tr;
  }
  async function refresh() {
    const response = await fetch(table.dataset.url, { headers: { Accept: "application/json" } });
    if (!response.ok) return;  // logged out or gone: keep what is shown
    const data = await response.json();
    body.replaceChildren(...data.rows.map((r) => cells(r.row, keys.map((k) => r[k]), "td")));
    const sums = keys.map((k) => data.rows.reduce((n, r) => n + r[k], 0));
    total.replaceChildren(cells("All", sums, "th"));
    stamp.textContent = "· updated " + new Date().toLocaleTimeString();
  }
  setInterval(() => { refresh().catch(() => {}); }, Number(table.dataset.interval) || 10000);
})();

// Figures are computed in the background after new answers: poll until they fit the
// answers, then show them without a reload.
(function () {
  const section = document.getElementById("figures");
  if (!section || section.dataset.fresh === "1") return;
  const list = document.getElementById("figure-list");
  const status = document.getElementById("figures-status");

  function figure(item) {
    const box = document.createElement("figure");
    const caption = document.createElement("figcaption");
    caption.textContent = item.title;
    box.append(caption);
    if (item.png) {
      const img = document.createElement("img");
      img.src = "data:image/png;base64," + item.png;
      img.alt = item.title;
      box.append(img);
    } else {
      const error = document.createElement("p");
      error.className = "error";
      error.textContent = item.error || "";
      box.append(error);
    }
    return box;
  }
  async function poll() {
    const response = await fetch(section.dataset.url, { headers: { Accept: "application/json" } });
    if (!response.ok) return false;  // logged out or gone: keep what is shown
    const data = await response.json();
    if (!data.fresh) return false;
    if (data.figures.length) {
      list.replaceChildren(...data.figures.map(figure));
    } else {
      const none = document.createElement("p");
      none.textContent = "No figures yet.";
      list.replaceChildren(none);
    }
    status.textContent = "From " + data.answers + " answers";
    section.dataset.fresh = "1";
    return true;
  }
  const timer = setInterval(() => {
    poll().then((done) => { if (done) clearInterval(timer); }).catch(() => {});
  }, 1500);
})();
