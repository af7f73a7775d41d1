"""Load-test the production server with simulated participants on PostgreSQL and SQLite.

Loopback only. For each database this starts a throwaway server (`propcomm serve
--workers N`), creates one rating study per load level from a generated tiny manifest,
and ramps N participants: arrivals spread over a few seconds, each one answering a trial
every 2 s (jittered) through a whole session. It prints throughput, p50/p95/p99 of trial
submission and errors per level, searches for the largest N holding p99 <= 100 ms with no
errors (stopping after two misses in a row, then bisecting between the last level held
and the first missed), and checks afterwards that every acknowledged answer is stored
exactly once.

    .venv/bin/python bench/load.py                 # both databases, default levels
    .venv/bin/python bench/load.py --db sqlite --levels 50,100 --workers 3
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hashlib
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
# Run as a script, this folder comes first on sys.path, and its planner.py would shadow
# the planner package that sim and the walker import.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != ROOT / "bench"]
PROPCOMM = str(Path(sys.executable).with_name("propcomm"))
P99_LIMIT_MS = 100.0
PG_PORT = 55433
PG_DIR = "/tmp/propcomm-pg-bench"


@dataclass
class LevelResult:
    """What one load level measured."""

    participants: int
    submit_ms: list[float] = field(default_factory=list)
    requests: int = 0
    errors: Counter[str] = field(default_factory=Counter)
    acknowledged: dict[str, int] = field(default_factory=dict)
    finished: int = 0
    wall_s: float = 0.0
    stored_ok: bool | None = None
    storage_note: str = ""
    server_cpu_s: float = 0.0
    database_cpu_s: float = 0.0
    load_average: float = 0.0

    def cpu_ms_per_request(self) -> float:
        """Return server plus database CPU time per request, in ms."""
        return 1000 * (self.server_cpu_s + self.database_cpu_s) / max(self.requests, 1)

    def capacity(self, pace_s: float) -> int:
        """Estimate how many participants this machine's cores could hold at full use.

        From CPU time per request (not wall time), so it does not depend on what else the
        machine was doing; each participant makes about two requests per answer.
        """
        per_request = self.cpu_ms_per_request() / 1000
        if per_request <= 0:
            return 0
        return int((os.cpu_count() or 1) / per_request / (2 / pace_s))

    def percentile(self, q: float) -> float:
        """Return the q-th percentile of trial-submission latency in ms."""
        if len(self.submit_ms) < 2:
            return self.submit_ms[0] if self.submit_ms else float("nan")
        return statistics.quantiles(self.submit_ms, n=100, method="inclusive")[int(q) - 1]

    @property
    def error_count(self) -> int:
        """Return the number of failed requests."""
        return sum(self.errors.values())

    @property
    def held(self) -> bool:
        """Return whether this level met the target (p99, no errors, storage exact)."""
        return (
            self.error_count == 0
            and self.percentile(99) <= P99_LIMIT_MS
            and self.stored_ok is not False
        )

    def line(self) -> str:
        """Return the one-line report of this level."""
        rps = self.requests / self.wall_s if self.wall_s else 0.0
        return (
            f"N={self.participants:4d}  {rps:6.1f} req/s  "
            f"{len(self.submit_ms) / self.wall_s if self.wall_s else 0:6.1f} answers/s  "
            f"submit p50={self.percentile(50):6.1f} p95={self.percentile(95):6.1f} "
            f"p99={self.percentile(99):6.1f} ms  errors={self.error_count}"
            f"{' ' + dict(self.errors).__repr__() if self.errors else ''}  "
            f"finished={self.finished}/{self.participants}  "
            f"cpu/request: app {1000 * self.server_cpu_s / max(self.requests, 1):.1f} ms"
            f" + db {1000 * self.database_cpu_s / max(self.requests, 1):.1f} ms  "
            f"load avg {self.load_average:.1f}  "
            f"stored-once={'yes' if self.stored_ok else 'NO' if self.stored_ok is False else '?'}"
            f"{' (' + self.storage_note + ')' if self.storage_note else ''}"
        )


def tree_cpu_s(root: int | None) -> float:
    """Return the CPU seconds (user + system) of a process, its reaped and living children."""
    if root is None:
        return 0.0
    parents: dict[int, int] = {}
    used: dict[int, float] = {}
    tick = os.sysconf("SC_CLK_TCK")
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # exited while we looked
        parents[int(entry.name)] = int(fields[1])
        # utime, stime, and cutime, cstime of children that exited and were waited for
        used[int(entry.name)] = sum(int(f) for f in fields[11:15]) / tick
    tree, grew = {root}, True
    while grew:
        more = {pid for pid, parent in parents.items() if parent in tree} - tree
        tree |= more
        grew = bool(more)
    return sum(used.get(pid, 0.0) for pid in tree)


def postmaster_pid() -> int | None:
    """Return the pid of the bench's PostgreSQL server, if it runs."""
    pid_file = Path(PG_DIR) / "data" / "postmaster.pid"
    return int(pid_file.read_text().split()[0]) if pid_file.is_file() else None


def free_port() -> int:
    """Return a free TCP port on loopback."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def write_tiny_manifest(folder: Path, n_clips: int, duration_s: float = 1.0) -> Path:
    """Write a rating-set manifest of n_clips tiny placeholder clips and return its path.

    Participants wait `duration_s` (less the server's viewing tolerance) before answering.
    """
    from sim.manifest import ClipRecord, write_manifest

    folder.mkdir(parents=True, exist_ok=True)
    properties = ["hot", "cold", "heavy", "light", "slippery", "sticky", "fragile", "smelly"]
    clips = []
    for i in range(n_clips):
        prop = properties[i % len(properties)]
        reps = 1 + (i // len(properties)) % 4
        element = ("fan", "rub", "shake", "rotate")[i // (4 * len(properties)) % 4]
        clip_id = f"rating-{prop}-{element}-r{reps}-{i}"
        body = f"placeholder clip {clip_id}".encode()
        (folder / f"{clip_id}.mp4").write_bytes(body)
        (folder / f"{clip_id}.png").write_bytes(b"\x89PNG placeholder")
        clips.append(ClipRecord(
            id=clip_id, kind="rating", property=prop, element=element, repetitions=reps,
            time_ratio=None, plan=None, duration_s=duration_s, width=160, height=90, fps=10,
            sha256=hashlib.sha256(body).hexdigest(), path=f"{clip_id}.mp4",
            poster=f"{clip_id}.png"))
    return write_manifest(folder / "manifest.json", "rating", clips)


def propcomm(env: dict[str, str], *args: str, stdin: str | None = None) -> str:
    """Run one propcomm command, failing loudly with its output, and return its stdout."""
    done = subprocess.run(
        [PROPCOMM, *args], env=env, input=stdin, capture_output=True, text=True, cwd=ROOT
    )
    if done.returncode:
        raise SystemExit(f"propcomm {' '.join(args)} failed:\n{done.stdout}\n{done.stderr}")
    return done.stdout


@contextlib.contextmanager
def postgres_server() -> Iterator[str]:
    """Start a throwaway PostgreSQL on loopback for the bench and stop it afterwards."""
    env = {**os.environ, "PROPCOMM_PG_DIR": PG_DIR}
    out = subprocess.run(
        ["bash", str(ROOT / ".ci" / "postgres.sh"), "start", str(PG_PORT)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    url = out.strip().split("=", 1)[1]
    try:
        yield url
    finally:
        subprocess.run(
            ["bash", str(ROOT / ".ci" / "postgres.sh"), "stop"],
            env=env,
            capture_output=True,
            check=False,
        )


@contextlib.contextmanager
def app_server(env: dict[str, str], workers: int) -> Iterator[tuple[str, int]]:
    """Serve the app with gunicorn as `propcomm serve` does; yield its URL.

    `propcomm serve` keys the join rate limit (30 per minute) on the client address and
    offers no way to raise it, while every simulated participant arrives from loopback; so
    the bench runs the same gunicorn settings (workers, 4 threads) on the app factory with
    only JOIN_RATE_LIMIT raised.
    """
    port = free_port()
    log = open(Path(env["PROPCOMM_INSTANCE"]) / f"serve-{port}.log", "w")  # noqa: SIM115
    factory = "study:create_app({'JOIN_RATE_LIMIT': '1000000 per minute'})"
    proc = subprocess.Popen(
        [
            str(Path(sys.executable).with_name("gunicorn")),
            "--bind",
            f"127.0.0.1:{port}",
            "--workers",
            str(workers),
            "--threads",
            "4",
            factory,
        ],
        env=env,
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            if proc.poll() is not None:
                raise SystemExit(f"server exited early; see {log.name}")
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{url}/api/v1/openapi.json", timeout=2).status_code == 200:
                    break
            if time.monotonic() > deadline:
                raise SystemExit(f"server did not answer within 60 s; see {log.name}")
            time.sleep(0.2)
        yield url, proc.pid
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()


class LoadAnswers:
    """A load participant's answers: a random rating after each clip (seeded)."""

    def __init__(self, number: int, pace_s: float, rng: random.Random) -> None:
        self.number, self.pace_s, self.rng = number, pace_s, rng

    def demographics(self) -> dict[str, object]:
        """Return an age and gender."""
        return {"age": 30 + self.number % 40, "gender": "female" if self.number % 2 else "male"}

    def answer(self, trial: Mapping[str, object]) -> dict[str, object]:
        """Return a random rating."""
        return {"rating": self.rng.randint(-3, 3), "watched_fraction": 1.0,
                "rt_ms": int(self.pace_s * 1000)}

    def post(self) -> dict[str, object]:
        """Return the post-study comment."""
        return {"comments": "load test"}


async def participant(
    client: httpx.AsyncClient,
    slug: str,
    number: int,
    start_at: float,
    pace_s: float,
    result: LevelResult,
    rng: random.Random,
) -> None:
    """Walk one participant through a whole session (analysis.bots), recording what it got."""
    from analysis.bots import Walker, arun

    await asyncio.sleep(max(0.0, start_at - time.monotonic()))
    walker = Walker(
        slug, LoadAnswers(number, pace_s, rng), number=number,
        external_id=f"load-{number}", simulated=False,
        # Each participant looks like its own client behind the reverse proxy.
        headers={"X-Forwarded-For":
                 f"10.{number // 65536 % 256}.{number // 256 % 256}.{number % 256}"},
        # An answer comes pace_s (jittered) after its trial, or when the clip has ended.
        pace_s=lambda: pace_s * rng.uniform(0.75, 1.25),
    )
    await arun(walker, client)
    result.requests += walker.requests
    result.submit_ms += walker.timings.get("answer", [])
    for refusal in walker.refusals:
        result.errors[f"{refusal.step} {refusal.status}"] += 1
    if walker.interrupted:
        result.errors[walker.interrupted.split(":")[0]] += 1
    if walker.token:
        result.acknowledged[walker.token] = len(walker.acked)
    result.finished += walker.finished


async def run_level(
    url: str, slug: str, n: int, ramp_s: float, pace_s: float, seed: int
) -> LevelResult:
    """Drive n participants against one study and return what they measured."""
    result = LevelResult(participants=n)
    rng = random.Random(seed)
    limits = httpx.Limits(max_connections=n, max_keepalive_connections=n)
    async with httpx.AsyncClient(base_url=url, limits=limits, timeout=30) as client:
        start = time.monotonic() + 0.5
        t0 = time.perf_counter()
        await asyncio.gather(
            *(
                participant(
                    client,
                    slug,
                    i,
                    start + ramp_s * i / n,
                    pace_s,
                    result,
                    random.Random(rng.random()),
                )
                for i in range(n)
            )
        )
        result.wall_s = time.perf_counter() - t0
    return result


def verify_stored(env: dict[str, str], url: str, slug: str, result: LevelResult, out: Path) -> None:
    """Check every acknowledged answer is stored exactly once, from the export and the API."""
    propcomm(env, "study", "export", "--slug", slug, "--out", str(out))
    ratings = pd.read_csv(out / "ratings.csv")
    people = pd.read_csv(out / "participants.csv")
    duplicates = int(ratings.duplicated(["participant", "trial_index"]).sum())
    stored = ratings.groupby("participant").size()
    by_hash = dict(zip(people["token_hash"], people["participant"], strict=True))
    wrong = 0
    with httpx.Client(base_url=url, timeout=30) as client:
        for token, count in result.acknowledged.items():
            who = by_hash.get(hashlib.sha256(token.encode()).hexdigest())
            resumes_at = client.get(f"/api/v1/participants/{token}").json()["next_index"]
            if who is None or int(stored.get(who, 0)) != count or resumes_at != count:
                wrong += 1
    acked = sum(result.acknowledged.values())
    result.stored_ok = duplicates == 0 and len(ratings) == acked and wrong == 0
    result.storage_note = (
        f"{len(ratings)} rows for {acked} acknowledged, {duplicates} duplicates, "
        f"{wrong} participants differing"
    )


def bench_database(
    name: str, database_url: str | None, args: argparse.Namespace
) -> list[LevelResult]:
    """Run the level search on one database and print one line per level plus a summary."""
    with tempfile.TemporaryDirectory(prefix=f"propcomm-load-{name}-") as tmp:
        env = {**os.environ, "PROPCOMM_INSTANCE": str(Path(tmp) / "instance")}
        if database_url:
            env["DATABASE_URL"] = database_url
        else:
            env.pop("DATABASE_URL", None)
        Path(env["PROPCOMM_INSTANCE"]).mkdir()
        manifest = write_tiny_manifest(Path(tmp) / "clips", args.trials)
        propcomm(env, "db", "upgrade")
        levels = [int(x) for x in args.levels.split(",")]
        results: list[LevelResult] = []
        started = time.monotonic()
        database_pid = postmaster_pid() if database_url else None
        with app_server(env, args.workers) as (url, server_pid):

            def measure(n: int) -> LevelResult:
                slug = f"load-{name}-{n}"
                propcomm(env, "study", "create", "--kind", "rating", "--slug", slug,
                         "--clips", str(manifest))
                cpu = tree_cpu_s(server_pid), tree_cpu_s(database_pid)
                result = asyncio.run(run_level(url, slug, n, args.ramp_s, args.pace_s, args.seed))
                result.server_cpu_s = tree_cpu_s(server_pid) - cpu[0]
                result.database_cpu_s = tree_cpu_s(database_pid) - cpu[1]
                result.load_average = os.getloadavg()[0]
                verify_stored(env, url, slug, result, Path(tmp) / f"export-{n}")
                results.append(result)
                print(f"  [{name}] {result.line()}", flush=True)
                return result

            def over_budget(n: int) -> bool:
                if time.monotonic() - started <= args.budget_s:
                    return False
                print(f"  [{name}] time budget {args.budget_s:.0f} s used; stopping before N={n}")
                return True

            for n in levels:
                if over_budget(n):
                    break
                measure(n)
                # One miss on a shared machine can be noise; two in a row end the search.
                if (not args.every_level and len(results) >= 2
                        and not (results[-1].held or results[-2].held)):
                    break
            # Narrow the gap between the largest level held and the next one missed.
            for _ in range(args.refine):
                held = [r.participants for r in results if r.held]
                if not held:
                    break
                above = [r.participants for r in results
                         if not r.held and r.participants > max(held)]
                if not above:
                    break
                n = (max(held) + min(above)) // 2
                if n in {r.participants for r in results} or over_budget(n):
                    break
                measure(n)
        best = max((r.participants for r in results if r.held), default=0)
        last = next((r for r in results if r.participants == best), None)
        summary = (
            f"{name}: largest N at p99 <= {P99_LIMIT_MS:.0f} ms with 0 errors = {best}"
            + (
                f" (p99 {last.percentile(99):.1f} ms, "
                f"{len(last.submit_ms) / last.wall_s:.1f} answers/s)"
                if last
                else ""
            )
            + f"; {args.workers} workers, pace {args.pace_s:g} s, {args.trials} trials/session"
        )
        print(summary, flush=True)
        if results:
            biggest = max(results, key=lambda r: r.participants)
            print(
                f"{name}: CPU per request {biggest.cpu_ms_per_request():.1f} ms (app + database,"
                f" at N={biggest.participants}); {os.cpu_count()} cores fully used would hold"
                f" about {biggest.capacity(args.pace_s)} participants at this pace"
                + (" (SQLite also serialises writers, so it holds fewer)"
                   if database_url is None else ""),
                flush=True,
            )
        return results


def main() -> None:
    """Parse options and run the bench on the chosen databases."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", choices=["both", "postgres", "sqlite"], default="both")
    parser.add_argument(
        "--levels",
        default="25,50,100,200,350,500",
        help="participant counts to try, ascending (stops after two misses in a row)",
    )
    parser.add_argument("--workers", type=int, default=2 * (os.cpu_count() or 1) + 1)
    parser.add_argument("--trials", type=int, default=8, help="clips (trials) per session")
    parser.add_argument("--pace-s", type=float, default=2.0, help="seconds between answers")
    parser.add_argument("--ramp-s", type=float, default=5.0, help="arrivals spread over this")
    parser.add_argument(
        "--budget-s",
        type=float,
        default=150.0,
        help="per database: start no new level after this many seconds",
    )
    parser.add_argument("--seed", type=int, default=6)
    parser.add_argument("--refine", type=int, default=2,
                        help="extra levels bisecting between the last held and first missed N")
    parser.add_argument("--every-level", action="store_true",
                        help="run every level even after misses (within the time budget)")
    args = parser.parse_args()
    # Turn SIGTERM into an exit so the servers this bench started are stopped on the way out.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    if args.db in ("both", "postgres"):
        with postgres_server() as url:
            bench_database("postgresql", url, args)
    if args.db in ("both", "sqlite"):
        bench_database("sqlite", None, args)


if __name__ == "__main__":
    main()
