"""`propcomm analyze utilities` on files: CSV, fit report and the planner-format table."""

from __future__ import annotations

import json
import os
import stat
from collections.abc import Callable
from pathlib import Path

import pandas as pd
from click.testing import CliRunner

from analysis.simulate import Clip, simulate_ratings
from planner.common.cli import main
from planner.utilities import TABLE2_PATH, load_utilities


def _analyze(source: Path, out: Path, *options: str) -> str:
    """Run `analyze utilities` on a ratings file; return its output after checking it passed."""
    result = CliRunner().invoke(main, ["analyze", "utilities", "--ratings", str(source),
                                       "--out", str(out), *options])
    assert result.exit_code == 0, result.output
    return result.output


def _table(out: Path) -> dict:
    """Return the utility table JSON the command wrote."""
    return json.loads((out / "utility_table.json").read_text())


def _ratings_file(tmp_path: Path, truth: dict[Clip, float]) -> Path:
    path = tmp_path / "ratings.csv"
    simulate_ratings(truth, participants=20, seed=8).to_csv(path, index=False)
    return path


def test_cli_writes_utilities_fit_and_table(
    tmp_path: Path, true_utilities: dict[Clip, float]
) -> None:
    source = _ratings_file(tmp_path, true_utilities)
    out = tmp_path / "utilities"
    output = _analyze(source, out, "--n-boot", "500")
    assert "MixedLM: fitted with" in output
    table = pd.read_csv(out / "utilities.csv")
    assert list(table.columns) == ["property", "element", "repetitions", "n", "mean",
                                   "ci_low", "ci_high", "mixed_estimate"]
    assert len(table) == len(true_utilities) and (table["n"] == 20).all()
    ratings = pd.read_csv(source)
    expected = ratings.groupby(["property", "element", "repetitions"])["rating"].mean()
    rows = [(str(p), str(e), int(r), float(m)) for p, e, r, m in
            zip(table["property"], table["element"], table["repetitions"], table["mean"],
                strict=True)]
    for prop, element, reps, mean in rows:
        assert mean == expected[(prop, element, reps)]
    fit = json.loads((out / "fit.json").read_text())
    assert fit["ok"] and fit["optimiser"] in {"lbfgs", "powell", "nm", "bfgs"}

    planner_table = load_utilities(out / "utility_table.json")
    assert planner_table.provenance.n == 20
    assert planner_table.provenance.method == "mean rating"
    for prop, element, reps, mean in rows:
        assert planner_table.utility(prop, element, reps) == round(mean, 4)
    # Unrated entries come from the base (here Table II, the default active table).
    table2 = load_utilities(TABLE2_PATH)
    assert planner_table.utility("hot", "switch while move") == table2.utility(
        "hot", "switch while move")
    assert planner_table.provenance.extra["measured_entries"] == len(true_utilities)


def test_cli_no_base_writes_only_rated_entries(
    tmp_path: Path, true_utilities: dict[Clip, float]
) -> None:
    source = _ratings_file(tmp_path, true_utilities)
    out = tmp_path / "utilities"
    _analyze(source, out, "--no-base", "--n-boot", "200")
    data = _table(out)
    assert data["kind"] == "propcomm.utilities" and data["schema_version"] == 1
    assert len(data["utilities"]) == len(true_utilities)


def test_cli_needs_exactly_one_source(
    tmp_path: Path, refused: Callable[[list[str]], str],
) -> None:
    output = refused(["analyze", "utilities", "--out", str(tmp_path / "o")])
    assert "exactly one of --ratings FILE or --study SLUG" in output


def test_table_provenance_counts_simulated_participants_and_entries_say_their_source(
    tmp_path: Path, true_utilities: dict[Clip, float]
) -> None:
    ratings = simulate_ratings(true_utilities, participants=20, seed=8)
    bots = sorted(ratings["participant"].unique())[:3]
    ratings["simulated"] = ratings["participant"].isin(bots).astype(int)
    source = tmp_path / "ratings.csv"
    ratings.to_csv(source, index=False)
    out = tmp_path / "utilities"
    output = _analyze(source, out, "--n-boot", "200")
    assert "SIMULATED: 3 of 20 participants were simulated" in output
    data = _table(out)
    assert data["provenance"]["simulated"] is True
    assert data["provenance"]["simulated_participants"] == 3
    sources = {(e["property"], e["element"], e["repetitions"]): e["source"]
               for e in data["utilities"]}
    assert {k for k, v in sources.items() if v == "measured"} == set(true_utilities)
    carried = [k for k, v in sources.items() if v == "carried_over"]
    assert len(carried) == data["provenance"]["carried_over_entries"] > 0
    # The planner still reads the table (extra fields are ignored).
    assert load_utilities(out / "utility_table.json").provenance.n == 20


def test_real_participants_give_a_table_that_is_not_simulated(
    tmp_path: Path, true_utilities: dict[Clip, float]
) -> None:
    source = _ratings_file(tmp_path, true_utilities)
    out = tmp_path / "utilities"
    output = _analyze(source, out, "--n-boot", "200", "--no-base")
    assert "SIMULATED" not in output
    data = _table(out)
    assert data["provenance"]["simulated"] is False
    assert data["provenance"]["simulated_participants"] == 0
    assert {e["source"] for e in data["utilities"]} == {"measured"}


def test_excluded_simulated_participants_do_not_count(
    tmp_path: Path, true_utilities: dict[Clip, float]
) -> None:
    ratings = simulate_ratings(true_utilities, participants=6, seed=8)
    bot = sorted(ratings["participant"].unique())[0]
    ratings["simulated"] = (ratings["participant"] == bot).astype(int)
    ratings["rt_ms"] = 900
    ratings.loc[ratings["participant"] == bot, "rt_ms"] = 10
    source = tmp_path / "ratings.csv"
    ratings.to_csv(source, index=False)
    out = tmp_path / "utilities"
    _analyze(source, out, "--n-boot", "200")
    provenance = _table(out)["provenance"]
    assert provenance["n"] == 5
    assert provenance["simulated"] is False and provenance["simulated_participants"] == 0


def test_output_folder_and_files_follow_the_umask(
    tmp_path: Path, true_utilities: dict[Clip, float]
) -> None:
    source = _ratings_file(tmp_path, true_utilities)
    out = tmp_path / "utilities"
    old = os.umask(0o022)
    try:
        _analyze(source, out, "--n-boot", "100")
    finally:
        os.umask(old)
    assert stat.S_IMODE(out.stat().st_mode) == 0o755
    for name in ("utilities.csv", "utility_table.json", "fit.json", "exclusions.json"):
        assert stat.S_IMODE((out / name).stat().st_mode) == 0o644, name
