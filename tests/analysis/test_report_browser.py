"""The report opens in Chromium with every figure decoded and every table present."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analysis.inputs import METHOD_PROPERTIES
from analysis.simulate import Clip, simulate_ratings
from planner.utilities import TABLE2_PATH

CHROMIUM = os.environ.get("PROPCOMM_CHROMIUM", "/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
RATIOS = (1.0, 2.0, 3.0)


def _responses(tmp_path: Path) -> Path:
    rng = np.random.default_rng(0)
    rows = [
        {"participant": f"p{p}", "time_ratio": ratio, "shown_property": shown,
         "chosen_property": shown if rng.random() < 0.25 * ratio else "heavy"}
        for p in range(10) for ratio in RATIOS for shown in METHOD_PROPERTIES
    ]
    path = tmp_path / "recognition.csv"
    pd.DataFrame(rows).to_csv(path, index=False)
    return path


@pytest.mark.slow
@pytest.mark.browser
def test_report_opens_in_chromium_with_its_figures(
    tmp_path: Path, true_utilities: dict[Clip, float],
    cli: Callable[[list[str]], str],
) -> None:
    if not (Path(CHROMIUM).is_file() or shutil.which(CHROMIUM)):
        pytest.skip(f"no Chromium at {CHROMIUM}")
    sync_api = pytest.importorskip("playwright.sync_api")
    ratings = tmp_path / "ratings.csv"
    simulate_ratings(true_utilities, participants=12, seed=2).to_csv(ratings, index=False)
    cli(["analyze", "utilities", "--ratings", str(ratings),
         "--out", str(tmp_path / "u"), "--n-boot", "200"])
    out = tmp_path / "report.html"
    cli([
        "report", "--ratings", str(ratings), "--responses", str(_responses(tmp_path)),
        "--previous", str(TABLE2_PATH), "--updated", str(tmp_path / "u" / "utility_table.json"),
        "--title", "Browser check", "--out", str(out)])

    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            page = browser.new_page()
            failed: list[str] = []
            page.on("requestfailed", lambda request: failed.append(request.url))
            page.goto(out.as_uri(), wait_until="load")
            images = page.eval_on_selector_all(
                "img", "imgs => imgs.map(i => ({alt: i.alt, complete: i.complete, "
                       "width: i.naturalWidth, height: i.naturalHeight}))")
            headings = page.eval_on_selector_all("h2, h3", "hs => hs.map(h => h.innerText)")
            tables = page.eval_on_selector_all(
                "table", "ts => ts.map(t => ({rows: t.rows.length, "
                         "head: Array.from(t.rows[0].cells).map(c => c.innerText)}))")
            title = page.title()
        finally:
            browser.close()

    assert title == "Browser check"
    assert not failed
    # Utility bars, the recognition curve and one heatmap figure, each really decoded.
    assert [i["alt"].split(" ")[0] for i in images] == ["Utilities", "Recognition",
                                                        "Confusion"]
    assert all(i["complete"] and i["width"] > 0 and i["height"] > 0 for i in images), images
    for heading in ("Utilities", "Recognition", "Planner utility table changes",
                    "Recognition rate per time ratio", "Per-property recognition",
                    "Unbiased hit rate (Hu) per property and time ratio",
                    *(f"Confusion matrix, time ratio {r:g}" for r in RATIOS)):
        assert heading in headings
    heads = [t["head"] for t in tables]
    # The utilities the analysis wrote, each entry marked measured in this study.
    assert ["property", "element", "repetitions", "n", "mean", "ci_low", "ci_high",
            "mixed_estimate", "source"] in heads
    assert ["time_ratio", "n", "correct", "rate", "ci_low", "ci_high", "p_vs_chance",
            "participants", "cluster_low", "cluster_high"] in heads
    assert ["time_ratio", "property", "participants", "hit_rate", "hu", "pc", "hu_chance",
            "p_value", "p_vs_pc"] in heads
    # One 8x8 confusion matrix per ratio (header rows included in the row count).
    confusions = [t for t in tables if t["head"][-len(METHOD_PROPERTIES):] ==
                  list(METHOD_PROPERTIES)]
    assert len(confusions) == len(RATIOS)
    assert all(t["rows"] >= len(METHOD_PROPERTIES) + 1 for t in confusions)
