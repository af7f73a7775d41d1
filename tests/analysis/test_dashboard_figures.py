"""The figures the experimenter dashboard shows for a study, from its database."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from click.testing import CliRunner

from analysis.figures import dashboard_figures
from analysis.orchestrate.loop import serve_study
from analysis.simulate import Clip
from planner.common.cli import main

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_dashboard_shows_utility_bars_once_answers_arrive(
    tmp_path: Path, rating_manifest: Callable[[Path, tuple[Clip, ...]], Path],
    rating_study: Callable[[str, str, Path], None],
) -> None:
    database = f"sqlite:///{tmp_path / 'dash.db'}"
    manifest = rating_manifest(tmp_path / "clips", tuple(("light", "rotate", r)
                                                         for r in range(1, 5)))
    rating_study(database, "dash", manifest)
    runner = CliRunner()
    assert dashboard_figures(database, "dash") == []
    with serve_study(database, "127.0.0.1", 0, bots_only=True) as url:
        result = runner.invoke(main, ["bots", "--study", "dash", "--n", "4", "--url", url,
                                      "--manifest", str(manifest), "--database-url", database])
        assert result.exit_code == 0, result.output
    figures = dashboard_figures(database, "dash")
    assert [title for title, _ in figures] == ["Utilities per key element (mean rating, 95% CI)"]
    assert figures[0][1].startswith(PNG_MAGIC) and len(figures[0][1]) > 1000
