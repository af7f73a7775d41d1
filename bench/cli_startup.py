"""Time the command line's start-up against a bare interpreter and click, in one run.

    .venv/bin/python bench/cli_startup.py [--repeat 7]

Each command runs as a fresh process (as a person runs it); the figure is the median wall
time, printed beside the interpreter's own start-up and a bare `import click`, and the goal
is `propcomm --help` under one second.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent
COMMANDS: dict[str, list[str]] = {
    "python -c pass (floor)": [sys.executable, "-c", "pass"],
    "python -c 'import click'": [sys.executable, "-c", "import click"],
    "propcomm --help": [str(BIN / "propcomm"), "--help"],
    "propcomm study list": [str(BIN / "propcomm"), "study", "list"],
    "propcomm plan --property hot --ratio 2": [str(BIN / "propcomm"), "plan", "--property",
                                               "hot", "--ratio", "2"],
}
GOAL_S = 1.0


def median_wall(argv: list[str], repeat: int, env: dict[str, str]) -> float:
    """Return the median wall time of running `argv` `repeat` times, after one warm-up."""
    subprocess.run(argv, env=env, capture_output=True, check=True)
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        subprocess.run(argv, env=env, capture_output=True, check=True)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    """Print each command's median start-up and its ratio to the interpreter's."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=7)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as instance:
        # A throwaway instance, so `study list` reads an empty, freshly upgraded database.
        env = {**os.environ, "PROPCOMM_INSTANCE": instance}
        subprocess.run([str(BIN / "propcomm"), "db", "upgrade"], env=env,
                       capture_output=True, check=True)
        print(f"load average {os.getloadavg()[0]:.1f}; median of {args.repeat} runs")
        floor = None
        for label, argv in COMMANDS.items():
            wall = median_wall(argv, args.repeat, env)
            floor = floor or wall
            goal = f"  (goal < {GOAL_S:.0f} s)" if label == "propcomm --help" else ""
            print(f"{label:42s} {wall * 1000:7.0f} ms  {wall / floor:5.1f}x floor{goal}")


if __name__ == "__main__":
    main()
