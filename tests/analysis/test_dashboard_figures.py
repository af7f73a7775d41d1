"""The figures the experimenter dashboard shows for a study, from its database."""

from __future__ import annotations

import json
from pathlib import Path

from click.testing import CliRunner

from analysis.figures import dashboard_figures
from analysis.loop import serve_study
from planner.cli import main

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _manifest(folder: Path) -> Path:
    """Write a rating manifest of four light/rotate clips with placeholder files."""
    folder.mkdir(parents=True)
    clips = []
    for reps in range(1, 5):
        clip_id = f"rating-light-rotate-r{reps}"
        (folder / f"{clip_id}.mp4").write_bytes(b"\x00")
        clips.append({"id": clip_id, "kind": "rating", "property": "light",
                      "element": "rotate", "repetitions": reps, "time_ratio": None,
                      "plan": None, "duration_s": 1.0, "width": 16, "height": 16, "fps": 4,
                      "sha256": "0" * 64, "path": f"{clip_id}.mp4", "poster": None})
    path = folder / "manifest.json"
    path.write_text(json.dumps({"schema_version": 1, "kind": "propcomm.clip-manifest",
                                "set": "rating", "created": "2026-12-13T00:00:00Z",
                                "clips": clips}))
    return path


def test_dashboard_shows_utility_bars_once_answers_arrive(tmp_path: Path) -> None:
    database = f"sqlite:///{tmp_path / 'dash.db'}"
    manifest = _manifest(tmp_path / "clips")
    runner = CliRunner()
    for args in (["db", "upgrade", "--database-url", database],
                 ["study", "create", "--kind", "rating", "--slug", "dash", "--clips",
                  str(manifest), "--database-url", database]):
        result = runner.invoke(main, args)
        assert result.exit_code == 0, result.output
    assert dashboard_figures(database, "dash") == []
    with serve_study(database, "127.0.0.1", 0, bots_only=True) as url:
        result = runner.invoke(main, ["bots", "--study", "dash", "--n", "4", "--url", url,
                                      "--manifest", str(manifest), "--database-url", database])
        assert result.exit_code == 0, result.output
    figures = dashboard_figures(database, "dash")
    assert [title for title, _ in figures] == ["Utilities per key element (mean rating, 95% CI)"]
    assert figures[0][1].startswith(PNG_MAGIC) and len(figures[0][1]) > 1000
