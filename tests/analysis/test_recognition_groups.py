"""Group-level recognition when the study shows no member of any catalogue group."""

from __future__ import annotations

import pandas as pd
from click.testing import CliRunner

from analysis.inputs import METHOD_PROPERTIES, validate_recognition
from analysis.recognition import analyse_recognition
from analysis.report import ReportInputs, render_report
from planner.common.cli import main


def no_temperature(tmp_path) -> tuple[pd.DataFrame, object]:
    """Write and return answers that show heavy and light only (no hot or cold clip)."""
    # Varied answers, so the default policy keeps everyone (no identical answering).
    rows = [{"participant": f"p{p}", "time_ratio": 1.0, "shown_property": shown,
             "chosen_property": chosen}
            for p in range(4)
            for shown, chosen in (("heavy", "heavy"), ("light", ("light", "fragile")[p % 2]))]
    frame = pd.DataFrame(rows)
    path = tmp_path / "recognition.csv"
    frame.to_csv(path, index=False)
    return frame, path


def test_the_command_says_no_group_instead_of_an_empty_heading(tmp_path) -> None:
    _, path = no_temperature(tmp_path)
    out = tmp_path / "out"
    result = CliRunner().invoke(main, ["analyze", "recognition", "--responses", str(path),
                                       "--out", str(out), "--n-boot", "200",
                                       "--no-exclusions"])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    group = [line for line in lines if line.startswith("group level")]
    assert group == ["group level: no group in this study: none of the members of the "
                     "catalogue's groups (temperature = hot or cold) was shown"]
    # No group table or merged matrix that would only repeat the property-level ones.
    assert not (out / "group_rates.csv").exists()
    assert not list(out.glob("group_confusion_*.csv"))


def test_the_report_says_no_group_instead_of_repeating_the_property_table(tmp_path) -> None:
    frame, _ = no_temperature(tmp_path)
    page = render_report(ReportInputs(responses=validate_recognition(frame, source="test")))
    section = page[page.index("Recognition at the group level"):]
    assert "No group in this study" in section[:300]
    assert "Group-level confusion matrix" not in page


def test_a_group_with_one_member_shown_is_still_merged() -> None:
    rows = [{"participant": f"p{p}", "time_ratio": 1.0, "shown_property": "hot",
             "chosen_property": "cold"} for p in range(3)]
    results = analyse_recognition(validate_recognition(pd.DataFrame(rows), source="test"),
                                  METHOD_PROPERTIES, n_boot=100,
                                  groups={"temperature": ("hot", "cold")})
    assert results.groups == {"temperature": ("hot", "cold")}
    assert results.no_group_note() is None
    temperature = results.group_rates[results.group_rates["group"] == "temperature"]
    assert temperature["correct"].iloc[0] == 3
