"""`--study SLUG`: both analyses read a served study's answers from SQLite and PostgreSQL."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
from click.testing import CliRunner
from sqlalchemy import text

from analysis.orchestrate.loop import serve_study
from analysis.simulate import Clip
from planner.common.cli import main
from study.db import dispose_engine, session_factory

CLIPS: tuple[Clip, ...] = (("light", "rotate", 1), ("light", "rotate", 2),
                           ("heavy", "fail", 1))
BOTS = 5


@pytest.fixture(
    params=["sqlite", pytest.param("postgres", marks=[pytest.mark.slow, pytest.mark.postgres])]
)
def database(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """Return an empty study database on each backend."""
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'source.db'}"
        yield url
        dispose_engine(url)
        return
    url = request.getfixturevalue("postgres_database")
    if url is None:
        pytest.skip("PROPCOMM_TEST_DATABASE_URL is not set")
    _invoke(["db", "upgrade", "--database-url", url])
    with session_factory(url)() as session, session.begin():
        session.execute(text("TRUNCATE responses, participants, studies, users "
                             "RESTART IDENTITY CASCADE"))
    yield url


def _invoke(args: list[str]) -> str:
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    return result.output


def _recognition_manifest(folder: Path) -> Path:
    """Write a recognition manifest: light and heavy plans at ratios 1 and 3."""
    from planner.common.files import sha256_file
    from sim.manifest import ClipRecord, write_manifest

    folder.mkdir(parents=True)
    plans = {1.0: [("grasp from middle", 1), ("move", 1)],
             3.0: [("grasp with one hand", 1), ("raise and lower", 2), ("move", 1)]}
    clips: list[dict[str, Any]] = []
    for prop in ("light", "heavy"):
        for ratio, steps in plans.items():
            clip_id = f"recognition-{prop}-t{ratio:g}"
            (folder / f"{clip_id}.mp4").write_bytes(b"\x00")
            plan = {"schema_version": 1, "kind": "propcomm.plan", "property": prop,
                    "time_ratio": ratio,
                    "elements": [{"element": e, "stage": "handle", "repetitions": r}
                                 for e, r in steps]}
            clips.append({"id": clip_id, "kind": "recognition", "property": prop,
                          "element": None, "repetitions": None, "time_ratio": ratio,
                          "plan": plan, "duration_s": 1.0, "width": 16, "height": 16,
                          "fps": 4, "sha256": sha256_file(folder / f"{clip_id}.mp4"),
                          "path": f"{clip_id}.mp4",
                          "poster": None})
    return write_manifest(folder / "manifest.json", "recognition",
                          [ClipRecord(**c) for c in clips])


@pytest.mark.slow
def test_both_analyses_read_a_study_from_its_database(
    tmp_path: Path, database: str, rating_manifest: Callable[[Path, tuple[Clip, ...]], Path]
) -> None:
    manifests = {"rating": rating_manifest(tmp_path / "rating", CLIPS),
                 "recognition": _recognition_manifest(tmp_path / "recognition")}
    _invoke(["db", "upgrade", "--database-url", database])
    for kind, manifest in manifests.items():
        _invoke(["study", "create", "--kind", kind, "--slug", f"src-{kind}", "--clips",
                 str(manifest), "--draft-consent", "--database-url", database])
    with serve_study(database, "127.0.0.1", 0, bots_only=True) as url:
        for kind, manifest in manifests.items():
            _invoke(["bots", "--study", f"src-{kind}", "--n", str(BOTS), "--url", url,
                     "--manifest", str(manifest), "--database-url", database])

    out = tmp_path / "utilities"
    printed = _invoke(["analyze", "utilities", "--study", "src-rating", "--database-url",
                       database, "--out", str(out), "--n-boot", "200"])
    assert f"{len(CLIPS)} clips from {BOTS} participants" in printed
    utilities = pd.read_csv(out / "utilities.csv")
    assert sorted(zip(utilities["property"], utilities["element"], utilities["repetitions"],
                      strict=True)) == sorted(CLIPS)
    assert (utilities["n"] == BOTS).all()
    # The exported answers and the analysed means agree exactly.
    export = tmp_path / "export"
    _invoke(["study", "export", "--slug", "src-rating", "--out", str(export),
             "--database-url", database])
    ratings = pd.read_csv(export / "ratings.csv")
    means = ratings.groupby(["property", "element", "repetitions"])["rating"].mean()
    for prop, element, reps, mean in zip(utilities["property"], utilities["element"],
                                         utilities["repetitions"], utilities["mean"],
                                         strict=True):
        assert mean == means[(prop, element, reps)]

    results = tmp_path / "recognition"
    _invoke(["analyze", "recognition", "--study", "src-recognition", "--database-url",
             database, "--out", str(results)])
    rates = pd.read_csv(results / "recognition_rates.csv")
    assert rates["time_ratio"].tolist() == [1.0, 3.0]
    assert (rates["n"] == 2 * BOTS).all()
    for ratio in ("1", "3"):
        confusion = pd.read_csv(results / f"confusion_{ratio}.csv", index_col=0)
        # Columns are the property shown: each sums to the answers it got.
        assert confusion["light"].sum() == confusion["heavy"].sum() == BOTS
