"""Two servers: on one PostgreSQL database they share one balanced assignment; on one port
the second is refused; and a server's workers never outlive it."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import os
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import create_engine, text

pytestmark = [pytest.mark.slow]

ARRIVALS = 120
NO_JOIN_LIMIT = {"JOIN_RATE_LIMIT": "1000000 per minute"}


async def arrive(urls: list[str], slug: str) -> list[tuple[int, str, int]]:
    """Join every arrival twice at once, once through each server; return what each said."""
    clients = [httpx.AsyncClient(base_url=u, timeout=60) for u in urls]
    try:
        async def one(number: int, server: int) -> tuple[int, str, int]:
            # The same recruiter session both times: the proof that lets the second
            # request resume the participant the first one made.
            body = {"external_id": f"arrival-{number}", "session_id": f"session-{number}"}
            reply = await clients[server].post(f"/api/v1/studies/{slug}/participants",
                                               json=body)
            assert reply.status_code in (200, 201), reply.text
            return number, reply.json()["token"], reply.status_code

        # Alternate which server sees an arrival first, so both create participants.
        order = [(n, (n + k) % 2) for n in range(ARRIVALS) for k in (0, 1)]
        return list(await asyncio.gather(*(one(n, s) for n, s in order)))
    finally:
        for client in clients:
            await client.aclose()


@pytest.mark.postgres
def test_two_servers_share_one_balanced_assignment(ops: Any, ops_env: dict[str, str],
                                                   pg_database: str, serve: Any,
                                                   tmp_path: Path) -> None:
    env = {**ops_env, "DATABASE_URL": pg_database}
    manifest = ops.write_manifest(tmp_path / "clips", "rating",
                                  properties=("hot", "cold", "heavy", "light"))
    ops.propcomm(env, "db", "upgrade")
    ops.propcomm(env, "study", "create", "--kind", "rating", "--slug", "two",
                 "--clips", str(manifest), "--draft-consent")
    # The two servers docs/production.md names, side by side on one database.
    servers = [serve(env, workers=2, config=NO_JOIN_LIMIT, server=name)
               for name in ("gunicorn", "granian")]
    assert servers[0].proc and servers[1].proc and servers[0].port != servers[1].port

    replies = asyncio.run(arrive([s.url for s in servers], "two"))

    # Both replies for one arrival name the same participant, and exactly one created it.
    by_arrival = {n: list(g) for n, g in itertools.groupby(sorted(replies), key=lambda r: r[0])}
    for number, pair in by_arrival.items():
        assert len({token for _, token, _ in pair}) == 1, (number, pair)
        assert sorted(code for *_, code in pair) == [200, 201], (number, pair)
    created_by = Counter(s for (n, s), (*_, code) in zip(
        [(n, (n + k) % 2) for n in range(ARRIVALS) for k in (0, 1)], replies, strict=True)
        if code == 201)
    assert created_by[0] > 0 and created_by[1] > 0, created_by

    engine = create_engine(pg_database)
    try:
        with engine.connect() as conn:
            rows = conn.execute(text(
                "SELECT p.token, p.external_id, p.row FROM participants p "
                "JOIN studies s ON s.id = p.study_id WHERE s.slug = 'two'")).all()
            design_rows = int(conn.execute(text(
                "SELECT rows FROM studies WHERE slug = 'two'")).scalar_one())
    finally:
        engine.dispose()
    assert len(rows) == ARRIVALS
    assert len({r.token for r in rows}) == ARRIVALS
    assert len({r.external_id for r in rows}) == ARRIVALS
    fill = Counter(r.row for r in rows)
    counts = [fill.get(row, 0) for row in range(design_rows)]
    assert max(counts) - min(counts) <= 1, counts


def refused(env: dict[str, str], *args: str) -> tuple[int, list[str], str]:
    """Run a propcomm command that should refuse at once; return code, stderr lines, stdout."""
    propcomm = str(Path(sys.executable).with_name("propcomm"))
    done = subprocess.run([propcomm, *args], env=env, capture_output=True, text=True,
                          timeout=120)
    # PyBullet's import banner is the simulator's own line, whatever the command.
    lines = [ln for ln in done.stderr.splitlines() if not ln.startswith("pybullet build time")]
    return done.returncode, lines, done.stdout


@pytest.mark.parametrize("server", ["granian", "gunicorn"])
def test_a_taken_port_is_refused_in_one_line(ops: Any, ops_env: dict[str, str], serve: Any,
                                             server: str) -> None:
    ops.propcomm(ops_env, "db", "upgrade")
    first = serve(ops_env, workers=1, server=server)
    line = f"port {first.port} is in use — is another propcomm server running?"
    for command in (["serve", "--server", server], ["demo"]):
        code, errors, out = refused(ops_env, *command, "--port", str(first.port))
        assert (code, errors) == (1, [line]), errors
        assert "Listening" not in out and "serving" not in out
    # The first server still answers every request: nothing else took connections.
    for _ in range(20):
        assert httpx.get(f"{first.url}/healthz", timeout=10).status_code == 200


def test_a_port_held_by_another_program_is_refused_in_one_line(ops_env: dict[str, str]) -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        code, errors, _ = refused(ops_env, "serve", "--port", str(port))
    assert (code, errors) == (1, [f"port {port} is in use — is another propcomm server running?"])


def children(pid: int) -> set[int]:
    """Return the ids of the live processes whose parent is `pid`."""
    out = set()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        with contextlib.suppress(OSError):
            fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == pid and fields[0] != "Z":
                out.add(int(entry))
    return out


def listening(port: int) -> bool:
    """Tell whether any socket on this machine listens on a TCP port."""
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with contextlib.suppress(OSError):
            for line in Path(table).read_text().splitlines()[1:]:
                local, state = line.split()[1], line.split()[3]
                if state == "0A" and int(local.rsplit(":", 1)[1], 16) == port:
                    return True
    return False


def alive(pid: int) -> bool:
    """Tell whether a process exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.parametrize("server", ["granian", "gunicorn"])
def test_workers_die_with_a_server_killed_by_sigkill(ops: Any, ops_env: dict[str, str],
                                                     serve: Any, server: str) -> None:
    ops.propcomm(ops_env, "db", "upgrade")
    running = serve(ops_env, workers=2, server=server)
    assert running.proc is not None
    workers = children(running.proc.pid)
    assert len(workers) >= 2, workers
    os.kill(running.proc.pid, signal.SIGKILL)  # the server alone, as the OOM killer would
    running.proc.wait()
    # A wait for the kernel, not a speed requirement: a dead worker's listening socket
    # is torn down a moment after the process itself has gone.
    deadline = time.monotonic() + 60
    while ((any(alive(w) for w in workers) or listening(running.port))
           and time.monotonic() < deadline):
        time.sleep(0.1)
    assert not [w for w in workers if alive(w)], "workers outlived their server"
    assert not listening(running.port), "something still listens on the server's port"
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"{running.url}/healthz", timeout=5)
