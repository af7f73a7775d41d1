"""Fixtures of the study tests: tiny clips and manifests, databases, app and client."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

import imageio_ffmpeg
import numpy as np
import pytest
from flask import Flask
from flask.testing import FlaskClient
from sqlalchemy import text

from study import create_app
from study.db import dispose_engine, session_factory, upgrade
from study.design import PROPERTIES
from study.studies import StudySettings, create_study

from .manifests import rating_entries, recognition_entries, write_manifest

RATING_CLIPS = [
    ("hot", "fan", 1),
    ("hot", "fan", 2),
    ("hot", "touch and withdraw", 1),
    ("cold", "rub", 1),
    ("cold", "rub", 2),
    ("heavy", "jitter while move", 1),
]
RECOGNITION_RATIOS = (1.0, 1.5, 2.0, 2.5, 3.0)


def write_clip(
    path: Path, shade: int = 128, size: tuple[int, int] = (64, 36), frames: int = 3
) -> None:
    """Write a tiny H.264 clip of a moving bar (10 fps: 3 frames last CLIP_S)."""
    writer = imageio_ffmpeg.write_frames(
        str(path),
        size,
        fps=10,
        codec="libx264",
        pix_fmt_out="yuv420p",
        macro_block_size=1,
        output_params=["-movflags", "+faststart"],
    )
    writer.send(None)
    for i in range(frames):
        frame = np.full((size[1], size[0], 3), shade, dtype=np.uint8)
        frame[:, (i * 6) % size[0] : (i * 6) % size[0] + 6] = 255
        writer.send(frame.tobytes())
    writer.close()


@pytest.fixture(scope="session")
def clip_source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Return one tiny clip file that every manifest entry copies."""
    path = tmp_path_factory.mktemp("clip") / "source.mp4"
    write_clip(path)
    return path


@pytest.fixture(scope="session")
def rating_manifest(tmp_path_factory: pytest.TempPathFactory, clip_source: Path) -> Path:
    """Return a rating-set manifest: 3 properties, 6 clips, one familiarisation clip."""
    clips = rating_entries(RATING_CLIPS)
    return write_manifest(tmp_path_factory.mktemp("rating"), "rating", clips, clip_source)


@pytest.fixture(scope="session")
def recognition_manifest(tmp_path_factory: pytest.TempPathFactory, clip_source: Path) -> Path:
    """Return the full recognition grid: five time ratios by eight properties."""
    clips = recognition_entries(RECOGNITION_RATIOS, PROPERTIES)
    return write_manifest(tmp_path_factory.mktemp("recognition"), "recognition", clips, clip_source)


@pytest.fixture(scope="session")
def small_recognition_manifest(tmp_path_factory: pytest.TempPathFactory, clip_source: Path) -> Path:
    """Return a 2-ratio by 2-property recognition grid for browser sessions."""
    clips = recognition_entries((1.0, 3.0), ("heavy", "light"))
    return write_manifest(tmp_path_factory.mktemp("recog-small"), "recognition", clips, clip_source)


@pytest.fixture(scope="session")
def _postgres_server_db(
    fresh_postgres: Callable[[str], AbstractContextManager[str]],
) -> Iterator[str | None]:
    """Create one migrated PostgreSQL database for the session (None without a server)."""
    if not os.environ.get("PROPCOMM_TEST_DATABASE_URL"):
        yield None
        return
    with fresh_postgres("propcomm_study") as url:
        upgrade(url)
        yield url


def _truncate(url: str) -> None:
    """Empty every table so each test starts from a clean PostgreSQL database."""
    with session_factory(url)() as session, session.begin():
        session.execute(
            text("TRUNCATE responses, participants, studies, users RESTART IDENTITY CASCADE")
        )


@pytest.fixture
def sqlite_url(tmp_path: Path) -> Iterator[str]:
    """Return a fresh SQLite database created by the Alembic migrations."""
    url = f"sqlite:///{tmp_path / 'study.db'}"
    upgrade(url)
    yield url
    dispose_engine(url)


@pytest.fixture(
    params=["sqlite", pytest.param("postgres", marks=[pytest.mark.slow, pytest.mark.postgres])]
)
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """Return an empty migrated database on each backend (PostgreSQL when CI provides it)."""
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'study.db'}"
        upgrade(url)
        yield url
        dispose_engine(url)
        return
    url = request.getfixturevalue("_postgres_server_db")
    if url is None:
        pytest.skip("PROPCOMM_TEST_DATABASE_URL is not set")
    _truncate(url)
    yield url


def make_app(url: str, **config: Any) -> Flask:
    """Build a test app over a database URL."""
    return create_app(
        {
            "TESTING": True,
            "SECRET_KEY": "test-secret",
            "DATABASE_URL": url,
            "JOIN_RATE_LIMIT": "100000 per minute",
            **config,
        }
    )


@pytest.fixture
def app_for() -> Callable[..., Flask]:
    """Return the test-app builder, for tests that need their own config."""
    return make_app


@pytest.fixture
def app(db_url: str) -> Flask:
    """Return the app over the parametrised database."""
    return make_app(db_url)


@pytest.fixture
def client(app: Flask) -> FlaskClient:
    """Return a test client of the app."""
    return app.test_client()


@pytest.fixture
def make_study() -> Callable[..., str]:
    """Return a function creating a study in a database; it returns the slug."""

    def make(url: str, kind: str, manifest: Path, slug: str | None = None, **settings: Any) -> str:
        slug = slug or f"{kind}-study"
        with session_factory(url)() as session, session.begin():
            create_study(
                session, StudySettings(kind=kind, slug=slug, manifest=str(manifest), **settings)
            )
        return slug

    return make


@pytest.fixture
def new_study(db_url: str, make_study: Callable[..., str]) -> Callable[..., str]:
    """Return a function creating a study in the parametrised database."""
    return lambda kind, manifest, slug=None, **kw: make_study(db_url, kind, manifest, slug, **kw)


class LiveServer:
    """A threaded WSGI server running an app on a free local port."""

    def __init__(self, app: Flask) -> None:
        import threading

        from werkzeug.serving import make_server

        self.server = make_server("127.0.0.1", 0, app, threaded=True)
        self.url = f"http://127.0.0.1:{self.server.server_port}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def stop(self) -> None:
        """Shut the server down."""
        self.server.shutdown()
        self.thread.join()


@pytest.fixture
def live_server() -> Iterator[Callable[[Flask], LiveServer]]:
    """Return a function starting live servers, all stopped after the test."""
    started: list[LiveServer] = []

    def run(app: Flask) -> LiveServer:
        server = LiveServer(app)
        started.append(server)
        return server

    yield run
    for server in started:
        server.stop()
