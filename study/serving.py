"""One server per port, workers that end with their server, and a word about plain http."""

from __future__ import annotations

import ctypes
import errno
import ipaddress
import os
import signal
import socket
import sys
import threading
import time

import click

#: The environment variable a server sets so its workers know whose children they are.
SERVER_PID_ENV = "PROPCOMM_SERVER_PID"
_PR_SET_PDEATHSIG = 1


def check_port_free(host: str, port: int) -> None:
    """Exit with one line when the port is taken (the servers' SO_REUSEPORT would share it)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    probe = socket.socket(family, socket.SOCK_STREAM)
    try:
        # SO_REUSEADDR (not SO_REUSEPORT): a socket lingering in TIME_WAIT after a server
        # stopped does not count, any socket still bound or listening does.
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        probe.bind((host, port))
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            _fail(f"port {port} is in use — is another propcomm server running?")
        _fail(f"cannot listen on {host}:{port}: {exc.strerror or exc}")
    finally:
        probe.close()


def _fail(message: str) -> None:
    """Print one line to stderr and exit 1."""
    click.echo(message, err=True)
    sys.exit(1)


def is_loopback(host: str) -> bool:
    """Tell whether an address only this machine can reach."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def plain_http_warning(host: str) -> str | None:
    """Return a warning when serving beyond this machine without an https public URL."""
    if is_loopback(host):
        return None
    if os.environ.get("PROPCOMM_PUBLIC_URL", "").lower().startswith("https://"):
        return None
    return (
        f"serving on {host}, beyond this machine, over plain http: passwords, session "
        "cookies and participants' tokens cross the network readable; put an https proxy "
        "in front (docs/production.md) and set PROPCOMM_PUBLIC_URL=https://..."
    )


def mark_server() -> None:
    """Tell the workers about to start which process is their server."""
    os.environ[SERVER_PID_ENV] = str(os.getpid())


def die_with_server() -> None:
    """Make this worker end when its server process does, however the server ends."""
    server = os.environ.get(SERVER_PID_ENV, "")
    if not server.isdigit() or int(server) == os.getpid():
        return  # not a worker of `propcomm serve` (a test, or the server itself)
    parent = int(server)
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    else:
        threading.Thread(target=_watch_server, args=(parent,), daemon=True).start()
    # The server may have died before prctl took effect: the kernel never signals then.
    if os.getppid() != parent:
        os._exit(1)


def _watch_server(parent: int) -> None:
    """Exit this worker once it is no longer the server's child."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)
