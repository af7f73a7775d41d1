"""Measure CPU and SQL statements per participant request, against a baseline commit.

Drives whole participant sessions through Flask's test client (no network, no server)
and counts, for `GET trials/next` and `POST trials/<i>` separately, the statements sent
to the database and the app process's CPU time per request. The same measurement runs
on the current tree and on a baseline commit (checked out with `git worktree add`), in
one run, and the ratios are printed. PostgreSQL's own CPU is not in the app figure; the
statement count is the guide to it. Usage:

    .venv/bin/python bench/study_requests.py --baseline df2db30 --db both
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BASELINE = "df2db30"  # the participant request path before it became one app


def _load_file(name: str, path: Path) -> Any:
    """Import a module of this checkout by path, whatever tree the packages come from."""
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while building
    spec.loader.exec_module(module)
    return module


def _load_manifest_writer() -> Any:
    """Import write_tiny_manifest from bench/load.py (a script, not a package)."""
    return _load_file("bench_load", ROOT / "bench" / "load.py").write_tiny_manifest


def _load_client() -> Any:
    """Import the bench's frozen participant client, so both trees are driven alike."""
    return _load_file("propcomm_baseline_client", ROOT / "bench" / "baseline_client.py")


def _database(kind: str, folder: Path) -> tuple[str, Any]:
    """Create an empty database; return its URL and a function that drops it."""
    if kind == "sqlite":
        return f"sqlite:///{folder / 'bench.db'}", lambda: None
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    base = os.environ["PROPCOMM_TEST_DATABASE_URL"]
    name = f"propcomm_bench_{uuid.uuid4().hex[:10]}"
    admin = create_engine(base, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))

    def drop() -> None:
        from study.db import dispose_engine

        dispose_engine(url)
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()

    url = make_url(base).set(database=name).render_as_string(hide_password=False)
    return url, drop


def _timed_sessions(client: Any, url: str, participants: int, clips: int
                    ) -> dict[str, list[float]]:
    """Walk whole sessions; return per step CPU seconds, statements and requests.

    Statements are those sent through SQLAlchemy: a participant read the tree runs on
    the driver's cursor (PostgreSQL in both trees, SQLite in the current one) is not
    counted, so the CPU figures are the ones to compare.
    """
    from sqlalchemy import event
    from tqdm import tqdm

    from study.db import get_engine

    statements = [0]

    def count(*_args: Any) -> None:
        statements[0] += 1

    event.listen(get_engine(url), "before_cursor_execute", count)
    totals = {"next": [0.0, 0, 0], "answer": [0.0, 0, 0]}
    client_module = _load_client()
    send = client_module.flask_transport(client)

    def timed(call: Any) -> Any:
        """Send a call; add its CPU time and statements to its step's totals."""
        before_s, before_n = time.process_time(), statements[0]
        reply = send(call)
        if call.step in totals:
            totals[call.step][0] += time.process_time() - before_s
            totals[call.step][1] += statements[0] - before_n
            totals[call.step][2] += 1
        return reply

    for number in tqdm(range(participants), desc="sessions", file=sys.stderr):
        if client_module.walk(timed, "bench", number) != clips:
            raise SystemExit(f"session {number} did not answer every trial")
    return totals


def measure(db: str, participants: int, clips: int) -> dict[str, Any]:
    """Run sessions on the importable study package; return per-request figures."""
    import study
    from study import create_app
    from study.db import session_factory, upgrade
    from study.studies import StudySettings, create_study

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        os.environ["PROPCOMM_INSTANCE"] = str(folder / "instance")
        url, drop = _database(db, folder)
        try:
            upgrade(url)
            # Clips no longer than the viewing tolerance: answerable at once, so the
            # sessions measure request cost, not waiting.
            manifest = _load_manifest_writer()(folder / "clips", clips, duration_s=0.25)
            with session_factory(url)() as session, session.begin():
                create_study(
                    session, StudySettings(kind="rating", slug="bench", manifest=str(manifest))
                )
            app = create_app(
                {"TESTING": True, "SECRET_KEY": "bench", "DATABASE_URL": url,
                 "JOIN_RATE_LIMIT": "1000000 per minute"}
            )
            totals = _timed_sessions(app.test_client(), url, participants, clips)
        finally:
            drop()
    return {
        "tree": str(Path(study.__file__).resolve().parents[1]),
        **{
            f"{name}_{what}": totals[name][i] / totals[name][2] * (1000.0 if i == 0 else 1.0)
            for name in totals
            for i, what in enumerate(("cpu_ms", "statements"))
        },
    }


def run_tree(tree: Path, db: str, participants: int, clips: int) -> dict[str, Any]:
    """Measure in a fresh interpreter whose study package comes from `tree`."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "study_requests.py"), "--measure", db,
         "--participants", str(participants), "--clips", str(clips)],
        env=env, cwd=tree, check=True, stdout=subprocess.PIPE, text=True,
    ).stdout
    result: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    if Path(result["tree"]) != tree.resolve():
        raise SystemExit(f"measured {result['tree']}, not {tree}: check PYTHONPATH handling")
    return result


def baseline_tree(commit: str) -> Path:
    """Return a worktree checked out at the baseline commit (created once)."""
    tree = Path(tempfile.gettempdir()) / f"propcomm-bench-{commit}"
    if not tree.exists():
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), commit], check=True
        )
    return tree


def main() -> None:
    """Print per-request CPU and statements, baseline against current, with ratios."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default=DEFAULT_BASELINE, help="commit to compare with")
    parser.add_argument("--db", choices=["sqlite", "postgres", "both"], default="both")
    parser.add_argument("--participants", type=int, default=40)
    parser.add_argument("--clips", type=int, default=8, help="rating clips (trials) per session")
    parser.add_argument("--measure", choices=["sqlite", "postgres"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.measure:
        print(json.dumps(measure(args.measure, args.participants, args.clips)))
        return
    dbs = ["sqlite", "postgres"] if args.db == "both" else [args.db]
    if "postgres" in dbs and not os.environ.get("PROPCOMM_TEST_DATABASE_URL"):
        raise SystemExit("set PROPCOMM_TEST_DATABASE_URL to measure on PostgreSQL")
    base = baseline_tree(args.baseline)
    print(f"{args.participants} sessions x {args.clips} trials; baseline {args.baseline}")
    print(f"{'db':9} {'request':7} {'figure':11} {'baseline':>9} {'current':>9} {'ratio':>6}")
    for db in dbs:
        old = run_tree(base, db, args.participants, args.clips)
        new = run_tree(ROOT, db, args.participants, args.clips)
        for name in ("next", "answer"):
            for what in ("cpu_ms", "statements"):
                key = f"{name}_{what}"
                ratio = old[key] / new[key] if new[key] else float("inf")
                print(f"{db:9} {name:7} {what:11} {old[key]:9.2f} {new[key]:9.2f} {ratio:5.2f}x")


if __name__ == "__main__":
    main()
