"""Measured execution times: deterministic, positive, growing with repetitions; the CLI."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from planner.catalogue import load_catalogue
from planner.timings import load_timings
from sim.execute import Executor
from sim.measure import jobs, model_hash, timings

CATALOGUE = load_catalogue()


def test_two_runs_give_the_same_duration(executor: Executor) -> None:
    """A fresh Executor (no IK cache) measures the default motions to the same sample."""
    fresh = Executor(executor.kin, executor.data, CATALOGUE)
    for name in ("grasp from middle", "move"):
        assert fresh.run_motion(name).duration_s == executor.run_motion(name).duration_s


@pytest.mark.slow
@pytest.mark.parametrize("motion", ["shake", "open and close", "tap"])
def test_durations_are_positive_and_grow_with_repetitions(executor: Executor,
                                                          motion: str) -> None:
    """Repeating a motion 1..4 times takes strictly longer each time."""
    durations = [executor.run_motion(motion, r).duration_s for r in range(1, 5)]
    assert durations[0] > 0
    assert all(b > a for a, b in zip(durations, durations[1:], strict=False))


def test_jobs_cover_every_repetition_and_transition() -> None:
    """The measure run executes each motion at each repetition count and each transition."""
    expected = sum(m.max_repetitions for m in CATALOGUE.motions) + len(CATALOGUE.transitions)
    todo = jobs(CATALOGUE)
    assert len(todo) == expected == len(set(todo))


def test_model_hash_is_stable_and_hex() -> None:
    """The model hash is a sha256 that does not change between calls."""
    h = model_hash()
    assert h == model_hash() and len(h) == 64 and int(h, 16) >= 0


def test_show_prints_the_packaged_timings() -> None:
    """`propcomm timings show` prints status, hash and the default sequence duration."""
    out = CliRunner().invoke(timings, ["show"])
    assert out.exit_code == 0, out.output
    t = load_timings()
    assert f"status: {t.status}" in out.output
    assert f"default sequence: {t.default_duration():.2f} s" in out.output
    assert "grasp from middle" in out.output


def test_measure_refuses_a_bad_worker_count(tmp_path: Path) -> None:
    """A worker count below 1 is refused before anything runs or is written."""
    out = CliRunner().invoke(timings, ["measure", "--workers", "0",
                                       "--out", str(tmp_path / "t.json")])
    assert out.exit_code != 0 and "--workers" in out.output
    assert not (tmp_path / "t.json").exists()


def test_committed_timings_are_measured_for_this_model() -> None:
    """The packaged timings are measured and stamped with the current model's hash."""
    t = load_timings()
    assert t.status == "measured" and t.measured_at
    assert t.model_hash == model_hash(), "robot, scene or motion data changed: re-run " \
        "`propcomm timings measure`"
    t.check(CATALOGUE)
    assert all(v > 0 for values in t.motions.values() for v in values)
