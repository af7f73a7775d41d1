"""Measure the dashboard study page with 20 participants x 117 answers, figures cached.

Walks 20 whole rating sessions of a 117-clip set through Flask's test client (no network,
no server; the clips are placeholders a few milliseconds long), logs an experimenter in,
and times: the first study-page GET (which only starts the figure computation), the
computation itself in the background, warm GETs of the study page and of figures.json,
and a GET after one more answer (old figures shown, new ones started). Usage:

    .venv/bin/python bench/dashboard.py [--db sqlite|postgres] [--repeat 50]

`--db postgres` uses a throwaway database on PROPCOMM_TEST_DATABASE_URL's server.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import re
import statistics
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
PARTICIPANTS, CLIPS = 20, 117
EMAIL, PASSWORD = "bench@example.org", "bench password"


def _load_manifest_writer() -> Any:
    """Import write_tiny_manifest from bench/load.py (a script, not a package)."""
    spec = importlib.util.spec_from_file_location("bench_load", ROOT / "bench" / "load.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_load"] = module  # dataclasses look their module up while building
    spec.loader.exec_module(module)
    return module.write_tiny_manifest


def _database(kind: str, folder: Path) -> tuple[str, Callable[[], None]]:
    """Create an empty database; return its URL and a function that drops it."""
    if kind == "sqlite":
        return f"sqlite:///{folder / 'bench.db'}", lambda: None
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    base = os.environ.get("PROPCOMM_TEST_DATABASE_URL")
    if not base:
        raise SystemExit("--db postgres needs PROPCOMM_TEST_DATABASE_URL")
    name = f"propcomm_bench_{uuid.uuid4().hex[:10]}"
    admin = create_engine(base, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    url = make_url(base).set(database=name).render_as_string(hide_password=False)

    def drop() -> None:
        from study.db import dispose_engine

        dispose_engine(url)
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()

    return url, drop


class Ratings:
    """Answers of a bench participant: a rating that depends on the clip and the person."""

    def __init__(self, number: int) -> None:
        self.number = number

    def demographics(self) -> dict[str, Any]:
        """Return this participant's demographics answers."""
        return {"age": 20 + self.number, "gender": "female"}

    def answer(self, trial: dict[str, Any]) -> dict[str, Any]:
        """Return the answer to one trial."""
        # Watched to the end and answered at a human pace, so no exclusion rule drops it.
        return {"rating": (int(trial["index"]) * 5 + self.number) % 7 - 3, "rt_ms": 1800,
                "watched_fraction": 1.0, "replays": 0, "playback_errors": 0}

    def post(self) -> dict[str, Any]:
        """Return the post-study questionnaire's answers."""
        return {"comments": "bench"}


def _ms(seconds: float) -> str:
    """Format seconds as milliseconds."""
    return f"{seconds * 1000:.1f} ms"


def _timed(call: Callable[[], Any]) -> tuple[float, Any]:
    """Return how long a call took and what it returned."""
    started = time.perf_counter()
    result = call()
    return time.perf_counter() - started, result


def main() -> None:
    """Build the study, walk the sessions, and print the timings."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", choices=("sqlite", "postgres"), default="sqlite")
    parser.add_argument("--repeat", type=int, default=50, help="warm GETs to time")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="propcomm-bench-dashboard-") as tmp:
        folder = Path(tmp)
        os.environ["PROPCOMM_INSTANCE"] = str(folder / "instance")
        from analysis.bots import Walker, flask_transport, run
        from study import create_app
        from study.dashboard.auth import create_user
        from study.dashboard.views import FIGURES, compute_figures
        from study.db import session_factory, upgrade
        from study.studies import StudySettings, create_study

        url, drop = _database(args.db, folder)
        try:
            upgrade(url)
            manifest = _load_manifest_writer()(folder / "clips", CLIPS, duration_s=0.01)
            with session_factory(url)() as session, session.begin():
                create_study(session, StudySettings(kind="rating", slug="bench",
                                                    manifest=str(manifest)))
                create_user(session, EMAIL, PASSWORD)
            app = create_app({"DATABASE_URL": url, "SECRET_KEY": "bench",
                              "JOIN_RATE_LIMIT": "100000 per minute",
                              "WTF_CSRF_ENABLED": False,
                              # Recompute on the next view, not 30 s later as a server does.
                              "FIGURES_MIN_INTERVAL_S": 0})
            client = app.test_client()
            walked, _ = _timed(lambda: [
                run(Walker("bench", Ratings(n), number=n, simulated=False),
                    flask_transport(client)) for n in range(PARTICIPANTS)])
            from sqlalchemy import func, select

            from study.models import Response

            with session_factory(url)() as session:
                answers = int(session.scalar(select(func.count()).select_from(Response)) or 0)
            print(f"{args.db}: {PARTICIPANTS} participants x {CLIPS} clips = {answers} answers "
                  f"(walked in {walked:.1f} s)")
            assert answers == PARTICIPANTS * CLIPS, answers

            reply = client.post("/dashboard/login", data={"email": EMAIL, "password": PASSWORD})
            assert reply.status_code == 302, reply.status_code
            page = "/dashboard/studies/bench"
            cache = app.extensions[FIGURES]

            first, reply = _timed(lambda: client.get(page))
            assert reply.status_code == 200 and 'data-fresh="0"' in reply.get_data(as_text=True)
            computing, _ = _timed(cache.wait)
            print(f"first GET (starts the figures): {_ms(first)}; "
                  f"figures computed in the background in {_ms(computing)}")

            warm: list[float] = []
            cpu_started = time.process_time()
            for _ in range(args.repeat):
                took, reply = _timed(lambda: client.get(page))
                assert 'data-fresh="1"' in reply.get_data(as_text=True)
                warm.append(took)
            # CPU time of this process: steadier than wall time on a shared machine.
            cpu = (time.process_time() - cpu_started) / args.repeat
            figures = re.findall(r"<figcaption>([^<]*)</figcaption>", reply.get_data(as_text=True))
            polled = [_timed(lambda: client.get(f"{page}/figures.json"))[0]
                      for _ in range(args.repeat)]
            print(f"warm study page GET, {args.repeat} times: median {_ms(statistics.median(warm))}"
                  f", p95 {_ms(sorted(warm)[int(0.95 * (len(warm) - 1))])}, max {_ms(max(warm))} "
                  f"({len(reply.data) // 1024} KiB, figures: {'; '.join(figures)}); "
                  f"app CPU per GET {_ms(cpu)}; load average {os.getloadavg()[0]:.1f}")
            print(f"warm figures.json GET: median {_ms(statistics.median(polled))}")
            assert cache.computed == 1, cache.computed

            late = Walker("bench", Ratings(PARTICIPANTS), number=PARTICIPANTS, simulated=False,
                          max_answers=1)
            run(late, flask_transport(client))
            stale, reply = _timed(lambda: client.get(page))
            assert 'data-fresh="0"' in reply.get_data(as_text=True)
            cache.wait()
            assert cache.computed == 2, cache.computed
            print(f"GET after one more answer (old figures shown, new ones started): "
                  f"{_ms(stale)}")
            inline, _ = _timed(lambda: compute_figures(url, "bench"))
            print(f"for comparison, computing the figures on the request path (as before): "
                  f"{_ms(inline)}")
        finally:
            from study.db import dispose_engine

            dispose_engine(url)
            drop()


if __name__ == "__main__":
    main()
