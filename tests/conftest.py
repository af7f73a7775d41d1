"""Session-wide test settings shared by every package's tests."""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

import pytest


@pytest.fixture(autouse=True)
def _isolated_instance(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """Point PROPCOMM_INSTANCE at a temporary folder so tests never touch ./instance."""
    inst = tmp_path / "instance"
    monkeypatch.setenv("PROPCOMM_INSTANCE", str(inst))
    yield inst


def postgres_url() -> str | None:
    """Return the throwaway PostgreSQL URL CI provides, if any."""
    return os.environ.get("PROPCOMM_TEST_DATABASE_URL")


@contextlib.contextmanager
def _fresh_database(prefix: str) -> Iterator[str]:
    """Create a uniquely named database on CI's PostgreSQL server, yield its URL, drop it."""
    base = postgres_url()
    if not base:
        pytest.skip("PROPCOMM_TEST_DATABASE_URL is not set")
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    from study.db import dispose_engine

    name = f"{prefix}_{uuid.uuid4().hex[:12]}"
    admin = create_engine(base, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    url = make_url(base).set(database=name).render_as_string(hide_password=False)
    try:
        yield url
    finally:
        dispose_engine(url)
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture
def chromium_page() -> Iterator[Callable[..., Any]]:
    """Return a maker of Chromium pages (skipped without Chromium); all closed after the test."""
    import shutil

    chosen = os.environ.get("PROPCOMM_CHROMIUM")
    found = (chosen if Path(chosen).exists() else shutil.which(chosen)) if chosen else None
    if chosen and not found:
        pytest.fail(f"PROPCOMM_CHROMIUM={chosen} does not exist")
    if not chosen:
        if not Path("/usr/bin/chromium").exists():
            pytest.skip("no Chromium: PROPCOMM_CHROMIUM is unset and /usr/bin/chromium is missing")
        found = "/usr/bin/chromium"
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=found)
        try:
            yield lambda width=1280, height=800: browser.new_page(
                viewport={"width": width, "height": height}
            )
        finally:
            browser.close()


@pytest.fixture(scope="session")
def fresh_postgres() -> Callable[[str], AbstractContextManager[str]]:
    """Return the maker of throwaway PostgreSQL databases (it skips without a server)."""
    return _fresh_database


def pytest_sessionstart(session: pytest.Session) -> None:
    """Refuse to run when CI asked for PostgreSQL but none is configured."""
    # Without this, a CI run whose database failed to start would skip every
    # PostgreSQL test and still pass.
    if not os.environ.get("PROPCOMM_REQUIRE_POSTGRES"):
        return
    url = postgres_url()
    if not url:
        raise pytest.UsageError(
            "PROPCOMM_REQUIRE_POSTGRES is set but PROPCOMM_TEST_DATABASE_URL is not"
        )
    # One clear line up front instead of every PostgreSQL test erroring at setup.
    import sqlalchemy as sa

    engine = sa.create_engine(url, connect_args={"connect_timeout": 10})
    try:
        with engine.connect() as conn:
            conn.execute(sa.text("SELECT 1"))
    except sa.exc.OperationalError as exc:
        raise pytest.UsageError(
            f"PROPCOMM_REQUIRE_POSTGRES is set but PostgreSQL at {url} does not answer: "
            f"{str(exc.orig).splitlines()[0]}"
        ) from None
    finally:
        engine.dispose()
