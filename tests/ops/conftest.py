"""Shared pieces of the operations tests: tiny manifests, a migrated app, live servers."""

from __future__ import annotations

import contextlib
import hashlib
import os
import random
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator, Mapping
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from flask import Flask
from sqlalchemy import create_engine, inspect, text

from analysis.bots import Walker, flask_transport, run

ROOT = Path(__file__).resolve().parents[2]
PROPCOMM = str(Path(sys.executable).with_name("propcomm"))
#: Clip duration of the tiny manifests (0.15 s to wait after the viewing tolerance).
CLIP_S = 0.4


def write_manifest(folder: Path, kind: str, properties: tuple[str, ...] = ("hot", "light"),
                   reps: tuple[int, ...] = (1, 2), ratios: tuple[float, ...] = (1.0, 2.0)) -> Path:
    """Write a manifest of tiny placeholder clips of one kind and return its path."""
    from sim.manifest import ClipRecord
    from sim.manifest import write_manifest as write_clip_manifest

    folder.mkdir(parents=True, exist_ok=True)
    cells: list[dict[str, Any]] = []
    if kind == "rating":
        cells = [{"property": p, "element": "fan", "repetitions": r, "time_ratio": None,
                  "plan": None, "id": f"rating-{p}-fan-r{r}"} for p in properties for r in reps]
    else:
        cells = [{"property": p, "element": None, "repetitions": None, "time_ratio": t,
                  "plan": {"kind": "propcomm.plan", "property": p},
                  "id": f"recognition-{p}-t{t:g}"} for t in ratios for p in properties]
    clips = []
    for cell in cells:
        body = f"placeholder {cell['id']}".encode()
        (folder / f"{cell['id']}.mp4").write_bytes(body)
        (folder / f"{cell['id']}.png").write_bytes(b"\x89PNG placeholder")
        # Short clips: every participant watches each to its end before answering.
        clips.append(ClipRecord(**cell, kind=kind, duration_s=CLIP_S, width=160, height=90,
                                fps=10, sha256=hashlib.sha256(body).hexdigest(),
                                path=f"{cell['id']}.mp4", poster=f"{cell['id']}.png"))
    return write_clip_manifest(folder / "manifest.json", kind, clips)


def row_counts(database_url: str) -> dict[str, int]:
    """Return the number of rows in every table of a database."""
    engine = create_engine(database_url)
    try:
        with engine.connect() as conn:
            return {
                table: int(conn.execute(text(f'SELECT count(*) FROM "{table}"')).scalar_one())
                for table in inspect(conn).get_table_names()
            }
    finally:
        engine.dispose()


def propcomm(env: dict[str, str], *args: str, stdin: str | None = None) -> str:
    """Run one propcomm command, asserting success, and return its stdout."""
    done = subprocess.run([PROPCOMM, *args], env=env, input=stdin, capture_output=True,
                          text=True, cwd=ROOT, timeout=600)
    assert done.returncode == 0, f"propcomm {' '.join(args)}:\n{done.stdout}\n{done.stderr}"
    return done.stdout


def free_port() -> int:
    """Return a free TCP port on loopback."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Server:
    """A `propcomm serve` process group on loopback."""

    env: dict[str, str]
    workers: int
    port: int = 0
    config: dict[str, Any] | None = None
    proc: subprocess.Popen[bytes] | None = None
    #: `propcomm serve --server`: gunicorn, or granian (docs/production.md, section 8).
    server: str = "gunicorn"

    @property
    def url(self) -> str:
        """Return the base URL."""
        return f"http://127.0.0.1:{self.port}"

    def command(self) -> list[str]:
        """Return `propcomm serve`, or gunicorn with its settings on a configured factory."""
        serve = [PROPCOMM, "serve", "--host", "127.0.0.1", "--port", str(self.port),
                 "--workers", str(self.workers), "--server", self.server]
        config = dict(self.config or {})
        if "JOIN_RATE_LIMIT" in config:
            # Every loopback bot shares one address: serve's own option raises the limit.
            serve += ["--join-rate-limit", str(config.pop("JOIN_RATE_LIMIT"))]
        if not config:
            return serve
        assert self.server == "gunicorn", "app settings without a serve option need gunicorn"
        # Other app settings have no serve option: run its gunicorn settings on the factory.
        return [str(Path(sys.executable).with_name("gunicorn")), "--bind",
                f"127.0.0.1:{self.port}", "--workers", str(self.workers), "--threads", "4",
                f"study:create_app({self.config!r})"]

    def start(self) -> Server:
        """Start the server and wait until it answers."""
        self.port = self.port or free_port()
        log = Path(self.env["PROPCOMM_INSTANCE"]) / f"serve-{self.port}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        self.proc = subprocess.Popen(
            self.command(),
            env=self.env, cwd=ROOT, stdout=log.open("ab"), stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        deadline = time.monotonic() + 120  # generous: the machine may be busy
        while True:
            assert self.proc.poll() is None, f"server exited early:\n{log.read_text()}"
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{self.url}/healthz", timeout=2).status_code == 200:
                    return self
            assert time.monotonic() < deadline, f"no answer in 120 s:\n{log.read_text()}"
            time.sleep(0.2)

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Send a signal to the whole process group and reap the leader."""
        if self.proc is None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, sig)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        self.proc = None


@pytest.fixture
def serve() -> Iterator[Callable[..., Server]]:
    """Start `propcomm serve` processes; every one still running is killed at teardown."""
    started: list[Server] = []

    def start(env: dict[str, str], workers: int = 2, port: int = 0,
              config: dict[str, Any] | None = None, server: str = "gunicorn") -> Server:
        server_ = Server(env=env, workers=workers, port=port, config=config,
                         server=server).start()
        started.append(server_)
        return server_

    yield start
    for server in started:
        server.kill(signal.SIGTERM)


@pytest.fixture
def ops_env(tmp_path: Path) -> dict[str, str]:
    """Return an environment for propcomm subprocesses in this test's instance folder."""
    env = {**os.environ, "PROPCOMM_INSTANCE": os.environ["PROPCOMM_INSTANCE"]}
    env.pop("DATABASE_URL", None)
    Path(env["PROPCOMM_INSTANCE"]).mkdir(parents=True, exist_ok=True)
    return env


@dataclass
class Platform:
    """A migrated in-process study app with helpers to set up studies and users."""

    app: Flask
    database_url: str
    clips: Path

    def study(self, kind: str = "rating", slug: str | None = None, **settings: Any) -> str:
        """Create a study over a fresh tiny manifest and return its slug."""
        from study.studies import StudySettings, create_study

        slug = slug or f"{kind}-{uuid.uuid4().hex[:8]}"
        manifest = write_manifest(self.clips / slug, kind)
        with self.app.extensions["propcomm.sessions"]() as session, session.begin():
            create_study(session, StudySettings(kind=kind, slug=slug, manifest=str(manifest),
                                                **settings))
        return slug

    def user(self, email: str = "lab@example.org", password: str = "correct horse") -> str:
        """Create an experimenter account and return its email."""
        from study.dashboard.auth import create_user

        with self.app.extensions["propcomm.sessions"]() as session, session.begin():
            create_user(session, email, password)
        return email

    def rows(self) -> dict[str, int]:
        """Return the row count of every table."""
        return row_counts(self.database_url)

    @staticmethod
    def join(client: Any, slug: str, **body: Any) -> str:
        """Join through the API, pass consent and demographics; return the token."""
        who = walker(0, slug, external_id=body.pop("external_id", None), **body)
        run(who, flask_transport(client), until="ready")
        assert not who.refusals and who.token, who.refusals
        return who.token

    @staticmethod
    def answer(client: Any, token: str, count: int = 1, number: int = 0) -> Walker:
        """Answer the next `count` trials as the page does (after each clip has played)."""
        who = walker(number, token=token, max_answers=count)
        run(who, flask_transport(client))
        assert not who.refusals and len(who.acked) == count, who.refusals
        return who


@pytest.fixture
def platform(tmp_path: Path) -> Iterator[Platform]:
    """Return a migrated SQLite-backed app (CSRF on, as in production)."""
    from study import create_app
    from study.db import dispose_engine, upgrade

    url = f"sqlite:///{tmp_path / 'ops.db'}"
    upgrade(url)
    app = create_app({"DATABASE_URL": url, "SECRET_KEY": "ops-tests", "TESTING": True})
    yield Platform(app=app, database_url=url, clips=tmp_path / "clips")
    dispose_engine(url)


@pytest.fixture
def manifest() -> Callable[..., Path]:
    """Return the tiny-manifest writer."""
    return write_manifest


@pytest.fixture
def pg_database(fresh_postgres: Callable[[str], AbstractContextManager[str]]) -> Iterator[str]:
    """Yield a fresh PostgreSQL database URL (skipped without PROPCOMM_TEST_DATABASE_URL)."""
    with fresh_postgres("propcomm_ops") as url:
        yield url


class OpsAnswers:
    """Deterministic answers of ops participant `number` (ratings depend on trial index)."""

    def __init__(self, number: int) -> None:
        self.number = number

    def rating(self, index: int) -> int:
        """Return this participant's rating of trial `index`."""
        return (self.number * 7 + index * 3) % 7 - 3

    def demographics(self) -> dict[str, Any]:
        """Return an age and gender."""
        return {"age": 20 + self.number % 50, "gender": "male"}

    def answer(self, trial: Mapping[str, Any]) -> dict[str, Any]:
        """Return a rating, or the first choice of a recognition trial."""
        if trial.get("choices"):
            return {"chosen": str(trial["choices"][0]), "watched_fraction": 1.0}
        return {"rating": self.rating(int(trial["index"])), "watched_fraction": 1.0}

    def post(self) -> dict[str, Any]:
        """Return the post-study comment."""
        return {"comments": "ops"}


def walker(number: int, slug: str = "", **options: Any) -> Walker:
    """Return ops participant `number` as a session walker (analysis.bots)."""
    options.setdefault("external_id", f"ops-{number}")
    return Walker(slug, OpsAnswers(number), number=number, simulated=False, **options)


def rating_of(walker: Walker, index: int) -> int:
    """Return the rating a walker gives trial `index`."""
    answers = walker.answers
    assert isinstance(answers, OpsAnswers)
    return answers.rating(index)


def paced(pause_s: float, seed: int) -> Callable[[], float]:
    """Return a jittered pause between answers (0.5-1.5 x pause_s), seeded."""
    rng = random.Random(seed)
    return lambda: pause_s * rng.uniform(0.5, 1.5)


def stored_answers(database_url: str, slug: str) -> dict[str, list[tuple[int, int]]]:
    """Return, per participant token of a study, its stored (trial index, rating) pairs."""
    engine = create_engine(database_url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(text(
                "SELECT p.token, r.trial_index, r.rating FROM responses r "
                "JOIN participants p ON p.id = r.participant_id "
                "JOIN studies s ON s.id = p.study_id WHERE s.slug = :slug "
                "ORDER BY p.token, r.trial_index"), {"slug": slug}).all()
    finally:
        engine.dispose()
    out: dict[str, list[tuple[int, int]]] = {}
    for token, index, rating in rows:
        out.setdefault(token, []).append((int(index), int(rating)))
    return out


@pytest.fixture
def database(request: pytest.FixtureRequest, tmp_path: Path,
             fresh_postgres: Callable[[str], AbstractContextManager[str]]) -> Iterator[str]:
    """Yield a fresh database URL: PostgreSQL for param "postgres", else a SQLite file."""
    if getattr(request, "param", "postgres") == "sqlite":
        yield f"sqlite:///{tmp_path / 'ops.db'}"
        return
    with fresh_postgres("propcomm_ops") as url:
        yield url


@pytest.fixture
def ops() -> Any:
    """Return this module, so tests reach its helpers (walker, propcomm, ...)."""
    return sys.modules[__name__]
