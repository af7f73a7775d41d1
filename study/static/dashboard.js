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
