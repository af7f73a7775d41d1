"""Profile `propcomm serve` under whole participant sessions with py-spy, by library.

Starts the server as bench/load.py does (same settings, a throwaway PostgreSQL or a
SQLite file), brings `--sessions` participants to their first trial while py-spy samples
every worker (the "pre-trial" phase: join, state, consent, demographics, instructions),
then answers every trial and the post-study step (the "trials" phase, as the bench's cost
per answer). For each phase it prints where the sampled CPU went: the share of each
library (a sample is charged to the deepest frame outside the standard library, so
socket or selector time spent for psycopg counts as psycopg), the top functions by own
samples and by inclusive samples, and the app CPU per request read from /proc.

    .venv/bin/python bench/profile_server.py --db postgres --server gunicorn
    .venv/bin/python bench/profile_server.py --server granian --top 25

py-spy (`pip install py-spy`) must be able to attach to the workers (ptrace); samples are
taken only from threads holding the interpreter lock (`--gil`), so waits for the
database or the network do not count, as they cost no CPU.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import random
import shutil
import signal
import subprocess
import sys
import sysconfig
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent

#: Which library a frame's file belongs to: the first path part that names one.
LIBRARIES = (
    "gunicorn", "granian", "werkzeug", "flask_limiter", "limits", "flask_babel", "babel",
    "flask_login", "flask_wtf", "flask", "jinja2", "sqlalchemy", "psycopg", "msgspec",
    "study", "analysis", "planner",
)


def _load_bench() -> Any:
    """Import bench/load.py (a script, not a package) for its server and client helpers."""
    spec = importlib.util.spec_from_file_location("bench_load", ROOT / "bench" / "load.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_load"] = module
    spec.loader.exec_module(module)
    return module


def library_of(path: str) -> str | None:
    """Return the library a source file belongs to, None for the standard library."""
    parts = Path(path).parts
    for name in LIBRARIES:
        if name in parts or f"{name}.py" in parts:
            return "json (stdlib)" if name == "json" else name
    if "site-packages" in parts:
        return parts[parts.index("site-packages") + 1].split(".")[0]
    if Path(path).name.startswith("<"):
        return None
    return None


def _frames(stack: str) -> list[tuple[str, str]]:
    """Split a py-spy raw stack into (function, file) pairs, root first."""
    frames = []
    for frame in stack.split(";"):
        name, _, where = frame.partition(" (")
        frames.append((name, where.rstrip(")").rsplit(":", 1)[0]))
    return frames


class Profile:
    """Samples of one phase, aggregated by library and by function."""

    def __init__(self, raw: str) -> None:
        self.by_library: Counter[str] = Counter()
        self.own: Counter[str] = Counter()
        self.inclusive: Counter[str] = Counter()
        self.total = 0
        stdlib = sysconfig.get_paths()["stdlib"]
        for line in raw.splitlines():
            stack, _, count_text = line.rpartition(" ")
            if not stack or not count_text.isdigit():
                continue
            count = int(count_text)
            frames = [f for f in _frames(stack) if f[1] and not f[0].startswith("process ")]
            if not frames:
                continue
            self.total += count
            charged = next((lib for _name, file in reversed(frames)
                            if (lib := library_of(file)) is not None), None)
            if charged is None:
                leaf_file = frames[-1][1]
                charged = "stdlib" if leaf_file.startswith(stdlib) else "other"
            self.by_library[charged] += count
            name, file = frames[-1]
            self.own[f"{name} ({_short(file)})"] += count
            for key in {f"{n} ({_short(f)})" for n, f in frames}:
                self.inclusive[key] += count

    def report(self, top: int) -> str:
        """Return the phase's table: libraries, then the top own and inclusive functions."""
        if not self.total:
            return "  no samples (did py-spy attach?)"
        lines = ["  by library (deepest non-stdlib frame):"]
        for lib, n in self.by_library.most_common():
            lines.append(f"    {100 * n / self.total:5.1f} %  {lib}")
        lines.append(f"  top {top} functions by own samples:")
        for name, n in self.own.most_common(top):
            lines.append(f"    {100 * n / self.total:5.1f} %  {name}")
        lines.append(f"  top {top} functions by inclusive samples:")
        for name, n in self.inclusive.most_common(top):
            lines.append(f"    {100 * n / self.total:5.1f} %  {name}")
        return "\n".join(lines)


def _short(path: str) -> str:
    """Return a file path from its package on (site-packages and the checkout cut off)."""
    parts = Path(path).parts
    if "site-packages" in parts:
        parts = parts[parts.index("site-packages") + 1:]
    elif str(ROOT) in path:
        return str(Path(path).relative_to(ROOT))
    return "/".join(parts[-3:])


class Spy:
    """py-spy recording every process of a server tree, as raw stacks."""

    def __init__(self, pid: int, out: Path, rate: int) -> None:
        self.out = out
        exe = shutil.which("py-spy", path=str(Path(sys.executable).parent)) or "py-spy"
        self.proc = subprocess.Popen(
            [exe, "record", "--pid", str(pid), "--subprocesses", "--format", "raw",
             "--full-filenames", "--nolineno", "--rate", str(rate),
             "--gil", "--nonblocking", "--output", str(out)],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )
        time.sleep(1.5)  # let it attach to every worker before the phase starts

    def stop(self) -> str:
        """Stop recording and return the raw stacks."""
        self.proc.send_signal(signal.SIGINT)
        _, err = self.proc.communicate(timeout=60)
        if not self.out.is_file():
            raise SystemExit(f"py-spy wrote nothing: {err.strip()}")
        return self.out.read_text()


def _profile_phase(bench: Any, args: argparse.Namespace, server_pid: int, folder: Path,
                   walkers: list[Any], send: Any, phase: str, until: str) -> None:
    """Walk every participant to `until` under py-spy; print the phase's CPU and profile."""
    from analysis.bots import run

    spy = Spy(server_pid, folder / f"{phase}.txt", args.rate)
    before = bench.tree_cpu_s(server_pid)
    counted = sum(w.requests for w in walkers)
    bench._in_threads(args.clients, lambda w: run(w, send, until=until), walkers)
    used = bench.tree_cpu_s(server_pid) - before
    requests = sum(w.requests for w in walkers) - counted
    raw = spy.stop()
    broken = [w for w in walkers if w.refusals]
    if broken:
        raise SystemExit(f"{phase}: {broken[0].refusals}")
    answers = sum(len(w.acked) for w in walkers) if phase == "trials" else 0
    per = f"; {1000 * used / answers:.2f} ms per answer ({answers} answers)" if answers else ""
    print(f"== {args.server} on {args.db}, phase {phase}: {requests} requests,"
          f" app CPU {1000 * used / max(requests, 1):.2f} ms per request{per};"
          f" load avg {os.getloadavg()[0]:.1f}", flush=True)
    print(Profile(raw).report(args.top), flush=True)


def main() -> None:
    """Run the two profiled phases and print their reports."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", choices=["postgres", "sqlite"], default="postgres")
    parser.add_argument("--server", default="gunicorn", help="propcomm serve --server")
    parser.add_argument("--workers", type=int, default=2, help="propcomm serve --workers")
    parser.add_argument("--threads", type=int, default=4)
    parser.add_argument("--sessions", type=int, default=60)
    parser.add_argument("--trials", type=int, default=24)
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--rate", type=int, default=200, help="py-spy samples per second")
    parser.add_argument("--top", type=int, default=20)
    args = parser.parse_args()
    if shutil.which("py-spy", path=str(Path(sys.executable).parent)) is None:
        # `make bench` runs every bench; this one needs the profiler installed.
        print("py-spy is not installed in this environment (pip install py-spy); skipped")
        return
    bench = _load_bench()
    from analysis.bots import Walker, run

    with tempfile.TemporaryDirectory(prefix="propcomm-profile-") as tmp:
        folder = Path(tmp)
        env = {**os.environ, "PROPCOMM_INSTANCE": str(folder / "instance")}
        Path(env["PROPCOMM_INSTANCE"]).mkdir()
        with bench.postgres_server() if args.db == "postgres" else _no_database() as url:
            if url:
                env["DATABASE_URL"] = url
            else:
                env.pop("DATABASE_URL", None)
            bench.propcomm(env, "db", "upgrade")
            manifest = bench.write_tiny_manifest(folder / "clips", args.trials,
                                                 duration_s=bench.INSTANT_CLIP_S)
            bench.propcomm(env, "study", "create", "--draft-consent", "--kind", "rating",
                           "--slug", "profile", "--clips", str(manifest))
            with bench.app_server(env, args.workers, server=args.server,
                                  threads=args.threads) as (base, server_pid):
                send = bench.connection_transport(base)
                # Whole sessions first, not profiled: every worker's first requests compile
                # statements and fill caches, which a running server has long done.
                warm = [Walker("profile", bench.LoadAnswers(i, 0.0, random.Random(i)),
                               number=i, external_id=f"warm-{i}", simulated=False)
                        for i in range(4 * args.workers)]
                bench._in_threads(args.clients, lambda w: run(w, send), warm)
                walkers = [Walker("profile", bench.LoadAnswers(i, 0.0, random.Random(i)),
                                  number=i, external_id=f"profile-{i}", simulated=False)
                           for i in range(args.sessions)]
                for phase, until in (("pre-trial", "ready"), ("trials", "done")):
                    _profile_phase(bench, args, server_pid, folder, walkers, send, phase, until)


class _no_database:
    """Stand-in for the PostgreSQL context: SQLite needs no server."""

    def __enter__(self) -> None:
        return None

    def __exit__(self, *_exc: object) -> None:
        return None


if __name__ == "__main__":
    main()
