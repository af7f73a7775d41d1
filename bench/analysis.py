"""Time utilities (bootstrap + MixedLM) on 20 participants x all rating clips, and on 10x."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path

# Run as a script, bench/ leads sys.path and this file's name would shadow the package.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

from analysis import utilities as utilities_module  # noqa: E402
from analysis.blas import blas_threads  # noqa: E402
from analysis.simulate import simulate_ratings  # noqa: E402
from analysis.utilities import bootstrap_ci, fit_mixed  # noqa: E402
from planner.catalogue import load_catalogue  # noqa: E402
from planner.utilities import TABLE2_PATH, load_utilities  # noqa: E402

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


if __name__ == "__main__":
    main()
