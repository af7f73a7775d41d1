"""Time utilities (bootstrap + MixedLM) on 20 participants x all rating clips, and on 10x;
and the recognition statistics (cluster bootstrap, Hu, GEE) on 20 and 200 participants."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext

import numpy as np
import pandas as pd

from analysis import utilities as utilities_module
from analysis.blas import blas_threads
from analysis.recognition import analyse_recognition
from analysis.simulate import simulate_ratings
from analysis.utilities import bootstrap_ci, fit_mixed
from planner.catalogue import load_catalogue
from planner.common.method import DEFAULT_RATIOS, PROPERTIES
from planner.utilities import TABLE2_PATH, load_utilities

TARGET_S = 5.0


def rating_clips() -> dict[tuple[str, str, int], float]:
    """Return every Table II clip (key element x repetitions) except the defaults."""
    defaults = set(load_catalogue().default_sequence)
    table = load_utilities(TABLE2_PATH)
    return {
        (prop, element, k + 1): value
        for prop, row in table.rows.items() for element, values in row.items()
        if element not in defaults
        for k, value in enumerate(values) if value is not None
    }


def timed(participants: int, clips: dict[tuple[str, str, int], float]) -> dict[str, object]:
    """Return seconds for the bootstrap, the mixed model and their total."""
    ratings = simulate_ratings(clips, participants=participants, seed=participants)
    start = time.perf_counter()
    bootstrap_ci(ratings, n_boot=2000, seed=0)
    boot = time.perf_counter() - start
    start = time.perf_counter()
    fit = fit_mixed(ratings)
    mixed = time.perf_counter() - start
    return {"rows": len(ratings), "bootstrap_s": boot, "mixedlm_s": mixed,
            "total_s": boot + mixed, "optimiser": fit.optimiser or "none"}


def recognition_answers(participants: int, seed: int = 0) -> pd.DataFrame:
    """Return one answer per participant x ratio x property, rising with the ratio."""
    rng = np.random.default_rng(seed)
    rows = []
    for p in range(participants):
        ability = rng.normal(0.0, 1.0)
        for ratio in DEFAULT_RATIOS:
            rate = 1 / (1 + np.exp(-(-1.5 + 0.8 * (ratio - 1) + ability)))
            for shown in PROPERTIES:
                chosen = shown if rng.random() < rate else str(rng.choice(PROPERTIES))
                rows.append({"participant": f"p{p}", "time_ratio": ratio,
                             "shown_property": shown, "chosen_property": chosen,
                             "correct": int(chosen == shown)})
    return pd.DataFrame(rows)


def recognition_timed(participants: int) -> tuple[int, float]:
    """Return the answers and seconds of one full recognition analysis (2000 resamples)."""
    answers = recognition_answers(participants)
    start = time.perf_counter()
    analyse_recognition(answers, PROPERTIES, n_boot=2000, seed=0)
    return len(answers), time.perf_counter() - start


@contextmanager
def default_blas_threads() -> Iterator[None]:
    """Fit with BLAS's own thread count, the baseline before one_blas_thread."""
    original = utilities_module.one_blas_thread
    utilities_module.one_blas_thread = nullcontext  # type: ignore[assignment]
    try:
        yield
    finally:
        utilities_module.one_blas_thread = original


def main() -> None:
    """Print the timings, the ratio to the 5 s target and against the baselines."""
    clips = rating_clips()
    # The first fit pays for imports and formula set-up; report it apart.
    cold = timed(20, clips)
    print(f"{len(clips)} rating clips")
    print(f"cold   20 participants: {cold['rows']} ratings, total {cold['total_s']:.2f} s")
    totals = {}
    for participants in (20, 200):
        t = timed(participants, clips)
        totals[participants] = float(t["total_s"])  # type: ignore[arg-type]
        print(f"warm {participants:4d} participants: {t['rows']} ratings, "
              f"bootstrap {t['bootstrap_s']:.2f} s, MixedLM {t['mixedlm_s']:.2f} s "
              f"({t['optimiser']}), total {t['total_s']:.2f} s")
    print(f"  20 participants: ratio to the {TARGET_S:.0f} s target "
          f"{totals[20] / TARGET_S:.2f}")
    print(f"  200 / 20 participants: time ratio {totals[200] / totals[20]:.1f}")
    with default_blas_threads():
        base = timed(20, clips)
    print(f"baseline 20 participants with {blas_threads() or 'default'} BLAS threads: "
          f"MixedLM {base['mixedlm_s']:.2f} s, total {base['total_s']:.2f} s; "
          f"one thread is {float(base['total_s']) / totals[20]:.1f}x faster")  # type: ignore[arg-type]
    recognition_timed(20)  # imports and first-call set-up
    for participants in (20, 200):
        answers, seconds = recognition_timed(participants)
        print(f"recognition {participants:4d} participants: {answers} answers, cluster "
              f"bootstrap (2000) + Hu + trend tests {seconds:.2f} s")


if __name__ == "__main__":
    main()
