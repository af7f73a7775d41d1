"""Shared fixtures for the analysis tests: known (not published) utilities and answers."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from analysis.simulate import Clip
from planner.common.cli import main

#: Rated clips spanning repeatable and unrepeatable elements of several properties.
CLIPS: tuple[Clip, ...] = (
    *(("light", "rotate", r) for r in range(1, 5)),
    *(("heavy", "fail", r) for r in range(1, 5)),
    *(("hot", "fan", r) for r in range(1, 5)),
    ("smelly", "cover while grasp", 1),
    ("fragile", "tap", 1),
    ("sticky", "open and close", 2),
    ("cold", "rub", 3),
)


def known_utilities(seed: int) -> dict[Clip, float]:
    """Return made-up true utilities, away from the -3/+3 clipping."""
    rng = np.random.default_rng(1000 + seed)
    return {clip: float(rng.uniform(-1.5, 2.0)) for clip in CLIPS}


@pytest.fixture
def cli() -> Callable[[list[str]], str]:
    """Return a runner of `propcomm` commands that checks each passed and returns its output."""
    def run(args: list[str]) -> str:
        result = CliRunner().invoke(main, args)
        assert result.exit_code == 0, result.output
        return result.output

    return run


@pytest.fixture
def refused() -> Callable[[list[str]], str]:
    """Return a runner of `propcomm` commands that checks each failed and returns its output."""
    def run(args: list[str]) -> str:
        result = CliRunner().invoke(main, args)
        assert result.exit_code != 0, result.output
        return result.output

    return run


@pytest.fixture
def true_utilities() -> dict[Clip, float]:
    """Return one seeded set of known utilities."""
    return known_utilities(0)


@pytest.fixture
def make_utilities() -> Callable[[int], dict[Clip, float]]:
    """Return the factory of seeded known utilities."""
    return known_utilities


def _write_rating_manifest(folder: Path, clips: tuple[Clip, ...]) -> Path:
    """Write a rating clip manifest with one-byte placeholder clip files."""
    from planner.common.files import sha256_file
    from sim.manifest import ClipRecord, write_manifest

    folder.mkdir(parents=True)
    records = []
    for prop, element, reps in clips:
        clip_id = f"rating-{prop}-{element.replace(' ', '-')}-r{reps}"
        (folder / f"{clip_id}.mp4").write_bytes(b"\x00")
        records.append(ClipRecord(
            id=clip_id, kind="rating", property=prop, element=element, repetitions=reps,
            time_ratio=None, plan=None, duration_s=1.0, width=16, height=16, fps=4,
            sha256=sha256_file(folder / f"{clip_id}.mp4"), path=f"{clip_id}.mp4",
            poster=None))
    return write_manifest(folder / "manifest.json", "rating", records)


@pytest.fixture
def rating_manifest() -> Callable[[Path, tuple[Clip, ...]], Path]:
    """Return the writer of small rating manifests (placeholder clips, real format)."""
    return _write_rating_manifest


def create_rating_study(database: str, slug: str, manifest: Path) -> None:
    """Upgrade a database and create a rating study over a manifest, through the CLI."""
    from click.testing import CliRunner

    from planner.common.cli import main

    for args in (["db", "upgrade", "--database-url", database],
                 ["study", "create", "--kind", "rating", "--slug", slug, "--clips",
                  str(manifest), "--draft-consent", "--database-url", database]):
        result = CliRunner().invoke(main, args)
        assert result.exit_code == 0, result.output


@pytest.fixture
def rating_study() -> Callable[[str, str, Path], None]:
    """Return the maker of a migrated database holding one rating study."""
    return create_rating_study


@pytest.fixture(scope="session")
def postgres_database(
    fresh_postgres: Callable[[str], AbstractContextManager[str]],
) -> Iterator[str | None]:
    """Create one throwaway PostgreSQL database for the session (None without a server)."""
    if not os.environ.get("PROPCOMM_TEST_DATABASE_URL"):
        yield None
        return
    with fresh_postgres("propcomm_analysis") as url:
        yield url
