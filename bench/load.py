"""Load-test `propcomm serve` with simulated participants on PostgreSQL and SQLite.

Loopback only. For each database this starts a throwaway server (`propcomm serve
--server granian --join-rate-limit ...`, the production settings otherwise, 2 workers x
4 threads: docs/production.md), then measures in one run: the floor (app CPU per
request of the minimal endpoint /healthz), the cost per answer (app CPU per answer over
whole sessions answered as fast as the viewing rule allows) and its ratio to the floor,
and the largest N held. For each load level it creates one rating study of 1.5 s clips
and ramps N participants, each an outside client: one thread per participant, a new
connection per request (sent and read on a bare socket: `connection_transport` says
why), an answer every 2 s (jittered) through a whole session (one request per trial:
the answer's reply carries the next trial). Arrivals are spread over 60 s, as a
recruiting site fills its places over minutes, and sessions of 48 trials outlast the
ramp, so all N answer at once; one more level at the largest N held lets them arrive
within 5 s, to show the limit a burst sets. It prints throughput, p50/p95/p99 of trial
submission and errors per level, searches for the largest N holding p99 <= 100 ms with
no errors (stopping after two misses in a row, then bisecting between the last level
held and the first missed), and checks afterwards that every acknowledged answer is
stored exactly once.

    .venv/bin/python bench/load.py                 # both databases, default levels
    .venv/bin/python bench/load.py --db postgres --cost-only --server gunicorn
    .venv/bin/python bench/load.py --db sqlite --levels 50,100 --workers 3
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import importlib.util
import json
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
PROPCOMM = str(Path(sys.executable).with_name("propcomm"))
P99_LIMIT_MS = 100.0
PG_PORT = 55433
PG_DIR = "/tmp/propcomm-pg-bench"
#: Load studies' clips: no longer than 1.5 s, so a 2 s pace respects the viewing rule.
CLIP_S = 1.5
#: The server docs/production.md recommends, where it is installed.
DEFAULT_SERVER = "granian" if importlib.util.find_spec("granian") else "gunicorn"
#: The cost phase's clips: no longer than the viewing tolerance, so answers go at once.
INSTANT_CLIP_S = 0.2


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
    client_cpu_s: float = 0.0
    load_average: float = 0.0

    def cpu_ms_per_request(self) -> float:
        """Return server plus database CPU time per request, in ms."""
        return 1000 * (self.server_cpu_s + self.database_cpu_s) / max(self.requests, 1)

    def capacity(self, pace_s: float) -> int:
        """Estimate how many participants this machine's cores could hold at full use.

        From CPU time per answer, every request of the sessions included (not wall time),
        so it does not depend on what else the machine was doing.
        """
        per_answer = (self.server_cpu_s + self.database_cpu_s) / max(len(self.submit_ms), 1)
        if per_answer <= 0:
            return 0
        return int((os.cpu_count() or 1) / per_answer * pace_s)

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
            f"cpu/request: app {1000 * self.server_cpu_s / max(self.requests, 1):.2f} ms"
            f" + db {1000 * self.database_cpu_s / max(self.requests, 1):.2f} ms"
            f" (client {1000 * self.client_cpu_s / max(self.requests, 1):.2f} ms)  "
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
def app_server(env: dict[str, str], workers: int, worker_class: str = "gthread",
               threads: int = 4, server: str = "gunicorn",
               access_log: bool = True) -> Iterator[tuple[str, int]]:
    """Run `propcomm serve` with the join limit raised (all clients share loopback)."""
    port = free_port()
    log = open(Path(env["PROPCOMM_INSTANCE"]) / f"serve-{port}.log", "w")  # noqa: SIM115
    choice = [] if server == "gunicorn" else ["--server", server]
    if not access_log:
        choice.append("--no-access-log")
    proc = subprocess.Popen(
        [PROPCOMM, "serve", "--host", "127.0.0.1", "--port", str(port), *choice,
         "--workers", str(workers), "--threads", str(threads), "--worker-class", worker_class,
         "--join-rate-limit", "1000000 per minute"],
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
                log.flush()
                raise SystemExit(f"server exited early:\n{Path(log.name).read_text()[-3000:]}")
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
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


def connection_transport(url: str) -> Any:
    """Return a walker transport that opens a new connection for every request.

    Each request is sent as a browser behind a proxy would send it: HTTP/1.1 on a
    connection of its own (Connection: close), the reply read until the server closes
    it. The client is not the system under test but shares the machine's cores with it,
    so it does no more than a request needs: the request's bytes are joined by hand and
    the reply's head split by hand (http.client parses headers with the email package,
    as much CPU as the server's work for an answer).
    """
    from analysis.bots import Call, Reply, _reply

    parts = httpx.URL(url)
    address = (parts.host, parts.port or 80)
    host = f"Host: {parts.host}:{address[1]}\r\nConnection: close\r\n"

    def send(call: Call) -> Reply:
        started = time.perf_counter()
        head = [f"{call.method} {call.path} HTTP/1.1\r\n", host,
                *(f"{name}: {value}\r\n" for name, value in call.headers.items())]
        body = b""
        if call.body is not None:
            body = json.dumps(call.body, separators=(",", ":")).encode()
            head.append(f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n")
        head.append("\r\n")
        chunks = []
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
                sock.settimeout(30)
                sock.connect(address)
                sock.sendall("".join(head).encode("latin-1") + body)
                while chunk := sock.recv(65536):
                    chunks.append(chunk)
            status, headers, content = parse_reply(b"".join(chunks))
        except (OSError, ValueError) as exc:
            return Reply(0, error=f"{type(exc).__name__}: {exc}")
        return _reply(status, content, headers, started)

    return send


def parse_reply(data: bytes) -> tuple[int, dict[str, str], bytes]:
    """Split a whole HTTP/1.1 reply into status, headers and body (ValueError if broken)."""
    head, found, content = data.partition(b"\r\n\r\n")
    if not found:
        raise ValueError(f"incomplete reply ({len(data)} bytes)")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split(" ", 2)[1])
    headers = dict(line.split(": ", 1) for line in lines[1:])
    if headers.get("transfer-encoding", headers.get("Transfer-Encoding", "")) == "chunked":
        content = _unchunked(content)
    return status, headers, content


def _unchunked(data: bytes) -> bytes:
    """Return a chunked body's content."""
    out: list[bytes] = []
    at = 0
    while True:
        end = data.index(b"\r\n", at)
        size = int(data[at:end].split(b";", 1)[0], 16)
        if size == 0:
            return b"".join(out)
        out.append(data[end + 2:end + 2 + size])
        at = end + 2 + size + 2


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


def participant(url: str, slug: str, number: int, start_at: float, pace_s: float,
                result: LevelResult, rng: random.Random, lock: threading.Lock) -> None:
    """Walk one participant through a whole session (analysis.bots), recording what it got."""
    from analysis.bots import Walker, run

    time.sleep(max(0.0, start_at - time.monotonic()))
    walker = Walker(
        slug, LoadAnswers(number, pace_s, rng), number=number,
        external_id=f"load-{number}", simulated=False,
        # An answer comes pace_s (jittered) after its trial, or when the clip has ended.
        pace_s=lambda: pace_s * rng.uniform(0.75, 1.25),
    )
    run(walker, connection_transport(url))
    with lock:
        result.requests += walker.requests
        result.submit_ms += walker.timings.get("answer", [])
        for refusal in walker.refusals:
            result.errors[f"{refusal.step} {refusal.status}"] += 1
        if walker.interrupted:
            result.errors[walker.interrupted.split(":")[0]] += 1
        if walker.token:
            result.acknowledged[walker.token] = len(walker.acked)
        result.finished += walker.finished


def _run_participants(url: str, slug: str, numbers: list[int], starts: list[float],
                      seeds: list[float], n: int, pace_s: float) -> LevelResult:
    """Drive some participants of a level, one thread each, in this process."""
    result = LevelResult(participants=n)
    lock = threading.Lock()
    threads = [
        threading.Thread(target=participant, daemon=True, args=(
            url, slug, number, start_at, pace_s, result, random.Random(seed), lock))
        for number, start_at, seed in zip(numbers, starts, seeds, strict=True)
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    result.client_cpu_s = time.process_time()
    return result


def run_level(
    url: str, slug: str, n: int, ramp_s: float, pace_s: float, seed: int, processes: int = 1
) -> LevelResult:
    """Drive n participants (one thread each) against one study; return what they measured.

    The threads are shared out over `processes` client processes: in one process, 500
    threads wait for one interpreter lock, and that wait would count as server latency.
    """
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    rng = random.Random(seed)
    seeds = [rng.random() for _ in range(n)]
    start = time.monotonic() + 1.0  # CLOCK_MONOTONIC is shared by forked processes
    starts = [start + ramp_s * i / n for i in range(n)]
    t0 = time.perf_counter()
    shares = [list(range(k, n, processes)) for k in range(processes)]
    with ProcessPoolExecutor(max_workers=processes, mp_context=get_context("fork")) as pool:
        parts = list(pool.map(_run_participants, *zip(*[
            (url, slug, share, [starts[i] for i in share], [seeds[i] for i in share], n,
             pace_s) for share in shares if share], strict=True)))
    result = LevelResult(participants=n)
    for part in parts:
        result.requests += part.requests
        result.submit_ms += part.submit_ms
        result.errors.update(part.errors)
        result.acknowledged.update(part.acknowledged)
        result.finished += part.finished
        result.client_cpu_s += part.client_cpu_s
    result.wall_s = time.perf_counter() - t0
    return result


def _in_threads(count: int, work: Any, items: list[Any]) -> None:
    """Run work(item) for every item on `count` threads."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=count) as pool:
        list(pool.map(work, items))


def floor_ms(url: str, server_pid: int, requests: int, clients: int) -> float:
    """Return the app CPU per request of the minimal endpoint (/healthz), in ms."""
    from analysis.bots import Call

    send = connection_transport(url)
    healthz = Call("floor", "GET", "/healthz")
    _in_threads(clients, lambda _i: send(healthz), list(range(200)))  # warm every worker
    before = tree_cpu_s(server_pid)
    _in_threads(clients, lambda _i: send(healthz), list(range(requests)))
    return 1000 * (tree_cpu_s(server_pid) - before) / requests


def answer_cost_ms(env: dict[str, str], url: str, server_pid: int, name: str, folder: Path,
                   sessions: int, trials: int, clients: int, warm: int = 20,
                   ) -> tuple[float, int]:
    """Return the app CPU per answer over whole trial phases, and the answers counted.

    Participants are first brought to their first trial (not counted); then, measured,
    each fetches it and answers every trial as soon as the viewing rule allows (clips
    within the tolerance), and sends the post-study answers: one GET trials/next, the
    answers and one POST post per participant, all charged to the answers.
    """
    from analysis.bots import Walker, run

    manifest = write_tiny_manifest(folder / "cost-clips", trials, duration_s=INSTANT_CLIP_S)
    slug = f"cost-{name}"
    propcomm(env, "study", "create", "--draft-consent", "--kind", "rating", "--slug", slug,
             "--clips", str(manifest))
    walkers = [Walker(slug, LoadAnswers(i, 0.0, random.Random(i)), number=i,
                      external_id=f"cost-{i}", simulated=False)
               for i in range(warm + sessions)]
    send = connection_transport(url)
    # Whole sessions first, not counted: every worker compiles its statements and fills
    # its caches on its first requests, which a running server has long done.
    _in_threads(clients, lambda w: run(w, send), walkers[:warm])
    walkers = walkers[warm:]
    _in_threads(clients, lambda w: run(w, send, until="ready"), walkers)
    before = tree_cpu_s(server_pid)
    _in_threads(clients, lambda w: run(w, send), walkers)
    used = tree_cpu_s(server_pid) - before
    broken = [w for w in walkers if w.refusals or not w.finished]
    if broken:
        raise SystemExit(f"cost phase: participant {broken[0].number} failed: "
                         f"{broken[0].refusals or broken[0].interrupted}")
    answers = sum(len(w.acked) for w in walkers)
    return 1000 * used / answers, answers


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


@dataclass
class Bench:
    """One database's bench run: its server, the levels measured, and the options."""

    name: str
    env: dict[str, str]
    url: str
    server_pid: int
    database_pid: int | None
    manifest: Path
    folder: Path
    args: argparse.Namespace
    started: float = field(default_factory=time.monotonic)
    results: list[LevelResult] = field(default_factory=list)

    def measure(self, n: int, ramp_s: float | None = None, label: str = "") -> LevelResult:
        """Run one level on a fresh study, check its storage and print its line."""
        args = self.args
        ramp_s = args.ramp_s if ramp_s is None else ramp_s
        slug = f"load-{self.name}-{n}{label}"
        propcomm(self.env, "study", "create", "--draft-consent", "--kind", "rating",
                 "--slug", slug, "--clips", str(self.manifest))
        cpu = tree_cpu_s(self.server_pid), tree_cpu_s(self.database_pid)
        load_before = os.getloadavg()[0]
        result = run_level(self.url, slug, n, ramp_s, args.pace_s, args.seed,
                           args.client_processes)
        result.server_cpu_s = tree_cpu_s(self.server_pid) - cpu[0]
        result.database_cpu_s = tree_cpu_s(self.database_pid) - cpu[1]
        result.load_average = os.getloadavg()[0]
        verify_stored(self.env, self.url, slug, result, self.folder / f"export-{n}{label}")
        if not label:
            self.results.append(result)
        print(f"  [{self.name}]{' ' + label if label else ''} {result.line()}  "
              f"(arrivals over {ramp_s:g} s, load avg before {load_before:.1f}, "
              f"{time.strftime('%H:%M:%S', time.gmtime())} UTC)", flush=True)
        return result

    def over_budget(self, n: int) -> bool:
        """Tell whether the time budget is used up (and say so) before level n."""
        if time.monotonic() - self.started <= self.args.budget_s:
            return False
        print(f"  [{self.name}] time budget {self.args.budget_s:.0f} s used; stopping before N={n}")
        return True

    def search(self, levels: list[int]) -> None:
        """Run the levels (two misses in a row end it), bisect the gap, then the burst."""
        args, results = self.args, self.results
        for n in levels:
            if self.over_budget(n):
                break
            self.measure(n)
            # One miss on a shared machine can be noise; two in a row end the search.
            if (not args.every_level and len(results) >= 2
                    and not (results[-1].held or results[-2].held)):
                break
        # Narrow the gap between the largest level held and the next one missed.
        for _ in range(args.refine):
            held = [r.participants for r in results if r.held]
            above = [r.participants for r in results
                     if held and not r.held and r.participants > max(held)]
            if not above:
                break
            n = (max(held) + min(above)) // 2
            if n in {r.participants for r in results} or self.over_budget(n):
                break
            self.measure(n)
        if args.burst_ramp_s > 0:
            # The same study filled in a burst: where the arrival schedule sets the limit.
            held = [r.participants for r in results if r.held]
            self.measure(args.burst_n or max(held, default=levels[-1]), args.burst_ramp_s,
                         "burst")


def summary(name: str, results: list[LevelResult], args: argparse.Namespace, floor: float,
            cost: float, sqlite: bool) -> None:
    """Print the largest N held and the CPU per request of the largest level."""
    best = max((r.participants for r in results if r.held), default=0)
    last = next((r for r in results if r.participants == best), None)
    print(
        f"{name}: largest N at p99 <= {P99_LIMIT_MS:.0f} ms with 0 errors = {best}"
        + (f" (p99 {last.percentile(99):.1f} ms, "
           f"{len(last.submit_ms) / last.wall_s:.1f} answers/s)" if last else "")
        + f"; {args.server} {args.workers} x {args.threads}"
        f"{' ' + args.worker_class if args.server == 'gunicorn' else ''}, "
        f"pace {args.pace_s:g} s, arrivals over {args.ramp_s:g} s, {args.clip_s:g} s clips, "
        f"{args.trials} trials/session; floor {floor:.2f} ms, "
        f"cost per answer {cost:.2f} ms ({cost / floor:.1f}x)", flush=True)
    if results:
        biggest = max(results, key=lambda r: r.participants)
        print(
            f"{name}: CPU per request {biggest.cpu_ms_per_request():.1f} ms (app + database,"
            f" at N={biggest.participants}, "
            f"{biggest.requests / max(len(biggest.submit_ms), 1):.2f} requests per answer);"
            f" {os.cpu_count()} cores fully used would hold"
            f" about {biggest.capacity(args.pace_s)} participants at this pace"
            + (" (SQLite also serialises writers, so it holds fewer)" if sqlite else ""),
            flush=True,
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
        manifest = write_tiny_manifest(Path(tmp) / "clips", args.trials, duration_s=args.clip_s)
        propcomm(env, "db", "upgrade")
        with app_server(env, args.workers, args.worker_class, args.threads,
                        args.server, args.access_log) as (url, server_pid):
            floor = floor_ms(url, server_pid, args.floor_requests, 8)
            cost, answers = answer_cost_ms(env, url, server_pid, name, Path(tmp),
                                           args.cost_sessions, args.cost_trials, 8)
            print(f"  [{name}] floor (GET /healthz): app CPU {floor:.2f} ms per request; "
                  f"cost per answer: app CPU {cost:.2f} ms = {cost / floor:.1f}x the floor "
                  f"({answers} answers, {args.cost_trials} trials per session; "
                  f"load avg {os.getloadavg()[0]:.1f})", flush=True)
            bench = Bench(name, env, url, server_pid,
                          postmaster_pid() if database_url else None, manifest, Path(tmp), args)
            if not args.cost_only:
                bench.search([int(x) for x in args.levels.split(",")])
        summary(name, bench.results, args, floor, cost, sqlite=database_url is None)
        return bench.results


def _parser() -> argparse.ArgumentParser:
    """Return the bench's command-line options."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", choices=["both", "postgres", "sqlite"], default="both")
    parser.add_argument(
        "--levels",
        default="250,500",
        help="participant counts to try, ascending (stops after two misses in a row)",
    )
    parser.add_argument("--workers", type=int, default=2,
                        help="propcomm serve --workers (its default: docs/production.md "
                             "section 8 compares 2 with 5 on two cores)")
    parser.add_argument("--trials", type=int, default=48,
                        help="clips (trials) per session (48 at 2 s outlast a 60 s ramp)")
    parser.add_argument("--pace-s", type=float, default=2.0, help="seconds between answers")
    parser.add_argument(
        "--ramp-s", type=float, default=60.0,
        help="arrivals spread over this many seconds (a recruiting site fills its places "
             "over minutes); sessions should outlast it, so every participant is active at once")
    parser.add_argument("--client-processes", type=int, default=4,
                        help="client processes sharing the participants' threads")
    parser.add_argument("--burst-ramp-s", type=float, default=5.0,
                        help="then one burst level: arrivals over this many seconds (0: none)")
    parser.add_argument("--burst-n", type=int, default=0,
                        help="participants of the burst level (default: the largest N held)")
    parser.add_argument(
        "--budget-s",
        type=float,
        default=600.0,
        help="per database: start no new level after this many seconds",
    )
    parser.add_argument("--clip-s", type=float, default=CLIP_S,
                        help="clip duration of the load studies (the viewing rule applies)")
    parser.add_argument("--server", default=DEFAULT_SERVER,
                        help="propcomm serve --server (granian where installed: "
                             "docs/production.md section 8)")
    parser.add_argument("--worker-class", default="gthread", help="propcomm serve --worker-class")
    parser.add_argument("--threads", type=int, default=4, help="propcomm serve --threads")
    parser.add_argument("--access-log", action=argparse.BooleanOptionalAction, default=True,
                        help="propcomm serve --access-log (its default, as in production)")
    parser.add_argument("--floor-requests", type=int, default=2000,
                        help="GET /healthz requests measuring the floor")
    parser.add_argument("--cost-sessions", type=int, default=40,
                        help="sessions measuring the cost per answer")
    parser.add_argument("--cost-trials", type=int, default=24,
                        help="trials per session of the cost measurement")
    parser.add_argument("--seed", type=int, default=6)
    parser.add_argument("--refine", type=int, default=2,
                        help="extra levels bisecting between the last held and first missed N")
    parser.add_argument("--cost-only", action="store_true",
                        help="measure the floor and the cost per answer, no load levels")
    parser.add_argument("--every-level", action="store_true",
                        help="run every level even after misses (within the time budget)")
    return parser


def main() -> None:
    """Parse options and run the bench on the chosen databases."""
    parser = _parser()
    args = parser.parse_args()
    if args.clip_s > 1.5:
        parser.error(f"--clip-s {args.clip_s:g}: load studies use clips of at most 1.5 s, so "
                     "a 2 s pace respects the viewing rule")
    # One thread per participant: keep their stacks small.
    threading.stack_size(512 * 1024)
    # Turn SIGTERM into an exit so the servers this bench started are stopped on the way out.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    if args.db in ("both", "postgres"):
        with postgres_server() as url:
            bench_database("postgresql", url, args)
    if args.db in ("both", "sqlite"):
        bench_database("sqlite", None, args)


if __name__ == "__main__":
    main()
