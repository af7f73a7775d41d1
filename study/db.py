"""Database URL, engines with the locking each backend needs, and Alembic upgrades."""

from __future__ import annotations

import importlib.resources
import json
import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from flask import current_app
from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.exc import DisconnectionError
from sqlalchemy.orm import Session, sessionmaker

import study
from planner.common.instance import instance_dir, private_file

WRITE_OPTION = "propcomm_write"
#: A pooled server connection unused for longer than this is pinged before it is handed
#: out; one in steady use is not (see _ping_when_idle).
PING_AFTER_IDLE_S = 10.0
#: Server connections older than this are replaced at checkout, whatever their use.
POOL_RECYCLE_S = 1800
_engines: dict[tuple[str, bool], Engine] = {}
_lock = threading.Lock()


def migrations_dir() -> Path:
    """Return the folder of the Alembic migrations, in a checkout or an installed wheel."""
    # The wheel installs the top-level `migrations` package next to `study`, and a checkout
    # has the folder next to it too; the sibling is looked at first so that an unrelated
    # package named `migrations` elsewhere on sys.path is never picked up instead.
    sibling = Path(study.__file__).resolve().parents[1] / "migrations"
    if (sibling / "env.py").is_file():
        return sibling
    try:
        found = Path(str(importlib.resources.files("migrations")))
    except (ModuleNotFoundError, TypeError):
        found = None
    if found is not None and (found / "env.py").is_file() and (found / "versions").is_dir():
        return found
    raise RuntimeError(
        f"the Alembic migrations are missing: no env.py in {sibling} and no installed "
        "`migrations` package; reinstall propcomm (pip install .) to restore them"
    )


def default_database_url() -> str:
    """Return DATABASE_URL, else a SQLite file in the instance folder."""
    url = os.environ.get("DATABASE_URL")
    if url:
        return url
    return f"sqlite:///{instance_dir() / 'propcomm.db'}"


def _configure_sqlite(engine: Engine) -> None:
    """Use WAL, foreign keys, and BEGIN IMMEDIATE so writers serialise instead of failing."""

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        # Hand transaction control to SQLAlchemy's "begin" event below.
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute("PRAGMA busy_timeout=30000")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(connection: Any) -> None:
        # Writers take the write lock up front, which makes read-count-then-insert
        # (assignment) atomic since SQLite has no row locks; readers never block in WAL.
        write = connection.get_execution_options().get(WRITE_OPTION, False)
        connection.exec_driver_sql("BEGIN IMMEDIATE" if write else "BEGIN")


def _ping_when_idle(engine: Engine) -> None:
    """Ping a pooled connection at checkout only if it sat unused for a while.

    pool_pre_ping pings before every checkout, one more round trip per request (about
    a twentieth of an answer's CPU). A connection in steady use was working a moment
    ago; one idle past PING_AFTER_IDLE_S may have been dropped by a database restart or
    a firewall, so it is pinged, and a dead one is replaced before any statement runs
    (DisconnectionError makes the pool connect afresh). A connection that dies while in
    use fails that request before its commit (nothing acknowledged, the client sends
    again) and SQLAlchemy invalidates the pool's older connections with it.
    """

    @event.listens_for(engine, "checkin")
    def _on_checkin(_dbapi_connection: Any, record: Any) -> None:
        record.info["idle_since"] = time.monotonic()

    @event.listens_for(engine, "checkout")
    def _on_checkout(dbapi_connection: Any, record: Any, _proxy: Any) -> None:
        since = record.info.pop("idle_since", None)
        if since is None or time.monotonic() - since <= PING_AFTER_IDLE_S:
            return
        try:
            alive = engine.dialect.do_ping(dbapi_connection)
        except Exception as exc:
            raise DisconnectionError("pooled connection failed its ping") from exc
        if not alive:
            raise DisconnectionError("pooled connection failed its ping")


def _json_text(value: Any) -> str:
    """Serialise a JSON column as readable UTF-8 (no \\u escapes for non-ASCII text)."""
    return json.dumps(value, ensure_ascii=False)


def get_engine(url: str) -> Engine:
    """Return the shared engine for a database URL, creating it on first use."""
    return _engine(url, autocommit=False)


def autocommit_engine(url: str) -> Engine:
    """Return the URL's engine whose connections commit every statement as it runs.

    The participant requests check their participants out of its pool
    (study.participant.store says why each of their writes stands alone). PostgreSQL's
    connections are a pool of their own, set to autocommit once when they connect;
    SQLite's driver connections are in autocommit already (its BEGIN is sent explicitly),
    so there it is the shared engine.
    """
    if make_url(url).get_backend_name() == "sqlite":
        return get_engine(url)
    return _engine(url, autocommit=True)


def _engine(url: str, autocommit: bool) -> Engine:
    """Return the engine of a URL and commit mode, creating it on first use."""
    with _lock:
        engine = _engines.get((url, autocommit))
        if engine is None:
            parsed = make_url(url)
            if parsed.get_backend_name() == "sqlite":
                if parsed.database and parsed.database != ":memory:":
                    # Tokens, PIDs and password hashes: readable by the owner only.
                    private_file(Path(parsed.database))
                engine = create_engine(
                    url, connect_args={"check_same_thread": False, "timeout": 30},
                    json_serializer=_json_text,
                )
                _configure_sqlite(engine)
            else:
                engine = create_engine(
                    url, pool_size=10, max_overflow=20, pool_recycle=POOL_RECYCLE_S,
                    json_serializer=_json_text,
                    # In autocommit no transaction outlives a statement, so a connection
                    # going back to the pool needs no rollback.
                    **({"isolation_level": "AUTOCOMMIT", "pool_reset_on_return": None}
                       if autocommit else {}),
                )
                _ping_when_idle(engine)
            _engines[(url, autocommit)] = engine
        return engine


def dispose_engine(url: str) -> None:
    """Close every pooled connection of a URL's engines and forget them."""
    with _lock:
        engines = [_engines.pop((url, autocommit), None) for autocommit in (False, True)]
    for engine in engines:
        if engine is not None:
            engine.dispose()


def session_factory(url: str, write: bool = True) -> sessionmaker[Session]:
    """Return a session factory; write sessions hold SQLite's write lock from the start."""
    return sessionmaker(write_engine(url) if write else get_engine(url), expire_on_commit=False)


def write_engine(url: str) -> Engine:
    """Return the URL's engine with the option that makes SQLite take its write lock."""
    return get_engine(url).execution_options(**{WRITE_OPTION: True})


@contextmanager
def transaction(write: bool = True) -> Iterator[Session]:
    """Yield a session of the current app inside one transaction, committed if nothing failed."""
    factory = current_app.extensions["propcomm.sessions" if write else "propcomm.read_sessions"]
    with factory() as session, session.begin():
        yield session


def alembic_config(url: str) -> Any:
    """Return an Alembic config over the migrations shipped with propcomm."""
    from alembic.config import Config

    config = Config()
    config.set_main_option("script_location", str(migrations_dir()))
    # ConfigParser interpolation would choke on '%' in passwords.
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return config


def upgrade(url: str, revision: str = "head") -> None:
    """Bring the database schema up to the given Alembic revision."""
    from alembic import command

    command.upgrade(alembic_config(url), revision)
