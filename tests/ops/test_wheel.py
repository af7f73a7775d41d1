"""An installed wheel, outside the checkout, migrates its database, creates a study and serves;
`make clean` keeps the environment it was installed in."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import sysconfig
import time
import venv
from pathlib import Path
from typing import Any

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[2]
# Everything else in the checkout is built or generated, or not part of the wheel.
LEFT_OUT = {".git", ".venv", "instance", "build", "dist", "tests", "docs", "bench", ".ci",
            ".pytest_cache", ".mypy_cache", ".ruff_cache", ".hypothesis", "test-artifacts"}


def _left_out(folder: str, names: list[str]) -> set[str]:
    """Name what not to copy: generated folders at the top, caches everywhere."""
    top = Path(folder).resolve() == ROOT
    return {n for n in names
            if n == "__pycache__" or n.endswith((".egg-info", ".pyc", ".db"))
            or (top and n in LEFT_OUT)}


def run(env: dict[str, str], cwd: Path, *args: str, stdin: str | None = None) -> str:
    """Run a command, asserting success, and return its stdout."""
    done = subprocess.run(list(args), env=env, cwd=cwd, input=stdin, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, f"{' '.join(args)}:\n{done.stdout}\n{done.stderr}"
    return done.stdout


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Build the wheel from a copy of the sources and install it into a new environment."""
    work = tmp_path_factory.mktemp("wheel")
    source = work / "source"
    shutil.copytree(ROOT, source, ignore=_left_out)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    run(env, work, sys.executable, "-m", "pip", "wheel", str(source), "--no-deps",
        "--quiet", "--wheel-dir", str(work / "dist"))
    (wheel,) = (work / "dist").glob("propcomm-*.whl")
    target = work / "env"
    venv.EnvBuilder(with_pip=False).create(target)
    python = target / "bin" / "python"
    site = run(env, work, str(python), "-c",
               "import sysconfig; print(sysconfig.get_paths()['purelib'])").strip()
    # The dependencies come from the test's own environment (a path line only: its .pth
    # files, such as the editable finder of the checkout, are not processed).
    Path(site, "propcomm-dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    run(env, work, sys.executable, "-m", "pip", "--python", str(python), "install",
        "--no-deps", "--quiet", str(wheel))
    return target


@pytest.mark.slow
def test_an_installed_wheel_migrates_creates_a_study_and_serves(
    installed: Path, tmp_path: Path, ops: Any
) -> None:
    propcomm = str(installed / "bin" / "propcomm")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "DATABASE_URL")}
    database = tmp_path / "wheel.db"
    env.update(PROPCOMM_INSTANCE=str(tmp_path / "instance"), DATABASE_URL=f"sqlite:///{database}")
    where = run(env, tmp_path, str(installed / "bin" / "python"), "-c",
                "import study, migrations; print(study.__file__); print(migrations.__file__)")
    assert all(Path(p).is_relative_to(installed) for p in where.split()), where

    assert "database at revision head" in run(env, tmp_path, propcomm, "db", "upgrade")
    from alembic.script import ScriptDirectory

    from study.db import alembic_config

    head = ScriptDirectory.from_config(alembic_config(f"sqlite:///{database}")).get_current_head()
    with contextlib.closing(sqlite3.connect(database)) as db:
        assert db.execute("SELECT version_num FROM alembic_version").fetchall() == [(head,)]

    manifest = ops.write_manifest(tmp_path / "clips", "rating")
    out = run(env, tmp_path, propcomm, "study", "create", "--kind", "rating", "--slug",
              "wheel-rating", "--clips", str(manifest), "--researcher", "Dr A",
              "--institution", "A Lab", "--contact", "a@example.org", "--retention", "a year")
    assert "created rating study 'wheel-rating'" in out

    port = ops.free_port()
    url = f"http://127.0.0.1:{port}"
    log_path = tmp_path / "serve.log"
    with log_path.open("wb") as log:
        server = subprocess.Popen(
            [propcomm, "serve", "--host", "127.0.0.1", "--port", str(port), "--workers", "1"],
            env=env, cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
        )
    try:
        deadline = time.monotonic() + 120  # generous: the machine may be busy
        while True:
            assert server.poll() is None, f"server exited early:\n{log_path.read_text()}"
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                    break
            assert time.monotonic() < deadline, f"no answer in 120 s:\n{log_path.read_text()}"
            time.sleep(0.2)
        # The templates and static files came with the wheel too.
        join = httpx.get(f"{url}/s/wheel-rating", timeout=10)
        assert join.status_code == 200 and "wheel-rating" in join.text
        assert httpx.get(f"{url}/static/style.css", timeout=10).status_code == 200
        landing = httpx.get(f"{url}/", timeout=10)
        assert landing.status_code == 200 and "/dashboard/login" in landing.text
        assert httpx.get(f"{url}/favicon.ico", timeout=10).status_code == 200
        joined = httpx.post(f"{url}/api/v1/studies/wheel-rating/participants", json={},
                            timeout=10)
        assert joined.status_code == 201, joined.text
        # granian is asked for no websockets, so it says nothing about them at start.
        assert "Websockets" not in log_path.read_text()
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()


@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_make_clean_keeps_the_environment_and_distclean_removes_it(tmp_path: Path) -> None:
    shutil.copy(ROOT / "Makefile", tmp_path / "Makefile")
    for folder in (".venv/bin", ".venv/lib/__pycache__", "instance/clips", "study/__pycache__",
                   ".pytest_cache", "docs"):
        (tmp_path / folder).mkdir(parents=True)
    (tmp_path / "study" / "dashboard.py").write_text("")
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAKE")}
    run(env, tmp_path, "make", "clean")
    assert sorted(p.name for p in tmp_path.iterdir()) == [".venv", "Makefile", "docs", "study"]
    assert [p.name for p in (tmp_path / "study").iterdir()] == ["dashboard.py"]
    assert (tmp_path / ".venv" / "lib" / "__pycache__").is_dir()  # the environment is left whole
    run(env, tmp_path, "make", "distclean")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["Makefile", "docs", "study"]


@pytest.mark.slow
def test_an_editable_install_gives_no_setuptools_warning(tmp_path: Path) -> None:
    source = tmp_path / "source"
    shutil.copytree(ROOT, source, ignore=_left_out)
    target = tmp_path / "env"
    venv.EnvBuilder(with_pip=False).create(target)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    done = subprocess.run([sys.executable, "-m", "pip", "--python", str(target / "bin" / "python"),
                           "install", "--no-deps", "-v", "-e", str(source)],
                          env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    out = done.stdout + done.stderr
    assert done.returncode == 0 and "Successfully installed propcomm" in out, out
    assert "same name" not in out and "meta path finder" not in out


@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_make_demo_takes_the_port(tmp_path: Path) -> None:
    shutil.copy(ROOT / "Makefile", tmp_path / "Makefile")
    (tmp_path / "pyproject.toml").write_text("")
    (tmp_path / ".venv").mkdir()
    stamp = tmp_path / ".venv" / ".installed-stamp"
    stamp.write_text("")
    os.utime(stamp, (time.time() + 60, time.time() + 60))  # installed after the last change
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAKE")}
    assert run(env, tmp_path, "make", "-n", "demo", "PORT=5123").strip() == \
        ".venv/bin/propcomm demo --port 5123"
    assert run(env, tmp_path, "make", "-n", "demo").strip() == ".venv/bin/propcomm demo --port 5000"
