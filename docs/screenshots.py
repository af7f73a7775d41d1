"""Take the README's rating-trial screenshots from the demo, as a participant sees them.

Builds the demo (`propcomm demo --no-serve`) in a throwaway instance folder, serves it on a
free port (`propcomm serve`), joins the demo rating study through its public join link in
Chromium and, once the first trial's clip has played to its end, shows the clip paused a
moment into the motion with a rating chosen, and writes:

  screenshot-trial.png     English, 1280x800
  screenshot-phone.png     English, a 390x844 phone (device pixel ratio 2)
  screenshot-trial-ja.png  Japanese (?lang=ja on the join link), 1280x800

Run as `.venv/bin/python docs/screenshots.py` (or `make screenshots`). Chromium is
/usr/bin/chromium unless PROPCOMM_CHROMIUM names another; Japanese text needs a Japanese
font (fonts-ipafont-gothic). Rendering the demo's clips takes a few minutes of CPU;
`--work DIR` keeps the instance folder there so a second run reuses them.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

DOCS = Path(__file__).resolve().parent
#: The demo prints one line per study: "  rating study (created): http://HOST:PORT/s/SLUG".
JOIN_LINE = re.compile(r"rating study \((?:created|reused)\): (\S+)")
#: Long enough for the demo's longest rating clip to play to its end in a loaded machine.
CLIP_END_TIMEOUT_MS = 180_000
SERVER_START_TIMEOUT_S = 60.0
STEPS = 7


@dataclass(frozen=True)
class Shot:
    """One screenshot: its file, window size, whether on a phone, and the page's language."""

    name: str
    width: int
    height: int
    phone: bool = False
    language: str = "en"


SHOTS = (
    Shot("screenshot-trial.png", 1280, 800),
    Shot("screenshot-phone.png", 390, 844, phone=True),
    Shot("screenshot-trial-ja.png", 1280, 800, language="ja"),
)

# Pause the clip at `at` seconds and resolve once that frame is decoded and painted.
SHOW_FRAME = """async (at) => {
  const v = document.getElementById("clip");
  v.pause();
  await new Promise((resolve) => {
    v.addEventListener("seeked", resolve, { once: true });
    v.currentTime = Math.min(at, v.duration);
  });
  if (v.readyState < 2) {
    await new Promise((resolve) => v.addEventListener("loadeddata", resolve, { once: true }));
  }
  await new Promise((resolve) => requestAnimationFrame(() => requestAnimationFrame(resolve)));
  return { width: v.videoWidth, height: v.videoHeight, duration: v.duration,
           time: v.currentTime, ready: v.readyState, paused: v.paused };
}"""

IN_VIEW = """(selector) => {
  const r = document.querySelector(selector).getBoundingClientRect();
  return r.height > 0 && r.top >= 0 && r.left >= 0 &&
         r.bottom <= window.innerHeight && r.right <= window.innerWidth;
}"""


def cpu_seconds() -> float:
    """Return the CPU seconds (user and system) of this script and the commands it ran."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def terminated(signum: int, _frame: object) -> None:
    """Turn SIGTERM into an exit that runs the clean-up."""
    raise SystemExit(128 + signum)


def step(number: int, text: str) -> None:
    """Print one numbered progress line."""
    print(f"[{number}/{STEPS}] {text}", flush=True)


def chromium() -> str:
    """Return the Chromium to drive: PROPCOMM_CHROMIUM, else /usr/bin/chromium."""
    chosen = os.environ.get("PROPCOMM_CHROMIUM") or "/usr/bin/chromium"
    found = chosen if Path(chosen).exists() else shutil.which(chosen)
    if not found:
        raise SystemExit(f"no Chromium at {chosen} (set PROPCOMM_CHROMIUM)")
    return found


def free_port(host: str) -> int:
    """Return a port nothing listens on at the moment."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def propcomm() -> str:
    """Return the project CLI installed beside this Python."""
    cli = Path(sys.executable).with_name("propcomm")
    if not cli.exists():
        raise SystemExit(f"{cli} is missing: run `make install` first")
    return str(cli)


def instance_env(folder: Path) -> dict[str, str]:
    """Return the environment that points propcomm at the throwaway instance folder."""
    env = dict(os.environ, PROPCOMM_INSTANCE=str(folder))
    env.pop("DATABASE_URL", None)  # the instance's own SQLite, never a configured database
    return env


def build_demo(env: dict[str, str], host: str, port: int) -> str:
    """Run `propcomm demo --no-serve` and return the rating study's join link it prints."""
    done = subprocess.run(
        [propcomm(), "demo", "--no-serve", "--host", host, "--port", str(port)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, check=False,
    )
    if done.returncode != 0:
        sys.stdout.write(done.stdout)
        raise SystemExit(f"propcomm demo failed (exit {done.returncode})")
    found = JOIN_LINE.search(done.stdout)
    if not found:
        sys.stdout.write(done.stdout)
        raise SystemExit("propcomm demo printed no rating study link")
    for line in done.stdout.splitlines():
        if "rendered" in line or "reusing" in line:
            print(f"      {line.strip()}", flush=True)
    return found.group(1)


@contextmanager
def served(env: dict[str, str], host: str, port: int, log: Path) -> Iterator[str]:
    """Serve the instance with `propcomm serve` until the block ends; yield its base URL."""
    base = f"http://{host}:{port}"
    with log.open("w") as out:
        server = subprocess.Popen(
            [propcomm(), "serve", "--host", host, "--port", str(port), "--workers", "1",
             "--no-access-log"],
            env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
        )
    try:
        wait_for(base, server, log)
        yield base
    finally:
        step(6, "Stopping the server")
        stop(server)


def wait_for(base: str, server: subprocess.Popen[bytes], log: Path) -> None:
    """Wait until the server answers its landing page; fail with its log if it exits."""
    deadline = time.monotonic() + SERVER_START_TIMEOUT_S
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise SystemExit(f"propcomm serve exited ({server.returncode}):\n{log.read_text()}")
        try:
            with urllib.request.urlopen(f"{base}/", timeout=2) as reply:
                if reply.status == 200:
                    return
        except (urllib.error.URLError, OSError):
            pass
        time.sleep(0.5)
    raise SystemExit(f"propcomm serve did not answer within {SERVER_START_TIMEOUT_S:.0f} s")


def stop(server: subprocess.Popen[bytes]) -> None:
    """Stop the server and its workers (its own process group), politely first."""
    if server.poll() is None:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()
    try:
        os.killpg(server.pid, 0)
    except ProcessLookupError:
        return
    os.killpg(server.pid, signal.SIGKILL)  # a worker outlived its server


def to_first_trial(page: Any, link: str) -> None:
    """Join through the link and pass consent, demographics and instructions."""
    page.goto(link)
    page.click("#start")
    page.locator("#step-consent").wait_for(state="visible")
    page.check("#agree")
    page.click("#consent-form button[type=submit]")
    page.locator("#step-demographics").wait_for(state="visible")
    page.fill("#age", "34")
    page.select_option("#gender", "female")
    page.click("#demographics-form button[type=submit]")
    page.locator("#step-instructions").wait_for(state="visible")
    page.click("#begin")
    page.locator("#step-trial").wait_for(state="visible")


def take(browser: Any, shot: Shot, link: str, at: float, rating: str, out: Path) -> str:
    """Write one screenshot of the first rating trial; return what it shows."""
    context = browser.new_context(
        viewport={"width": shot.width, "height": shot.height},
        device_scale_factor=2 if shot.phone else 1, is_mobile=shot.phone,
        has_touch=shot.phone, locale="ja-JP" if shot.language == "ja" else "en-GB",
    )
    try:
        page = context.new_page()
        page.set_default_timeout(30_000)
        to_first_trial(page, f"{link}?lang={shot.language}" if shot.language != "en" else link)
        # The scale unlocks when the clip has played to its end, as for every participant.
        page.wait_for_function("() => !document.getElementById('rating-set').disabled",
                               timeout=CLIP_END_TIMEOUT_MS)
        frame = page.evaluate(SHOW_FRAME, at)
        if frame["ready"] < 2 or not frame["paused"]:
            raise SystemExit(f"{shot.name}: the clip's frame at {at} s is not shown: {frame}")
        page.check(f"#rating-set input[value='{rating}']")
        page.evaluate("() => document.activeElement && document.activeElement.blur()")
        page.mouse.move(0, 0)  # no hover highlight on the chosen point
        for selector in ("#clip", "#rating-set", "#submit-answer"):
            if not page.evaluate(IN_VIEW, selector):
                raise SystemExit(f"{shot.name}: {selector} is not in the window")
        if page.locator("#submit-answer").is_disabled():
            raise SystemExit(f"{shot.name}: Next is still disabled after choosing a rating")
        page.screenshot(path=str(out / shot.name))
        label = page.locator("#property-name").inner_text()
        return (f"{frame['width']}x{frame['height']} clip, frame at {frame['time']:.2f} s "
                f"of {frame['duration']:.2f} s, property {label}")
    finally:
        context.close()


def main() -> None:
    """Build, serve and photograph the demo's first rating trial; stop the server."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DOCS, help="folder the PNGs go to")
    parser.add_argument("--work", type=Path,
                        help="instance folder to build in and keep (default: a temporary one)")
    parser.add_argument("--at", type=float, default=1.5,
                        help="seconds into the clip of the frame shown")
    parser.add_argument("--rating", default="2", choices=[str(v) for v in range(-3, 4)],
                        help="scale point shown as chosen")
    parser.add_argument("--host", default="127.0.0.1")
    args = parser.parse_args()

    from playwright.sync_api import sync_playwright

    started = time.monotonic()
    # A terminated run still stops its server and removes its folder (the finally blocks).
    signal.signal(signal.SIGTERM, terminated)

    executable = chromium()
    work = args.work.resolve() if args.work else Path(tempfile.mkdtemp(prefix="propcomm-shots-"))
    work.mkdir(parents=True, exist_ok=True)
    args.out.mkdir(parents=True, exist_ok=True)
    env = instance_env(work)
    port = free_port(args.host)
    try:
        step(1, f"Building the demo in {work} (renders its clips unless they are there)")
        link = build_demo(env, args.host, port)
        print(f"      {cpu_seconds():.0f} CPU-s for the build", flush=True)
        step(2, f"Serving it on http://{args.host}:{port}")
        with served(env, args.host, port, work / "serve.log"), sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=executable)
            try:
                for number, shot in enumerate(SHOTS, start=3):
                    size = f"{shot.width}x{shot.height}{' phone' if shot.phone else ''}"
                    step(number, f"{shot.name}: {link} in {shot.language}, {size}")
                    print(f"      {take(browser, shot, link, args.at, args.rating, args.out)}",
                          flush=True)
            finally:
                browser.close()
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)
    step(7, f"Wrote {', '.join(str(args.out / s.name) for s in SHOTS)}")
    print(f"      {time.monotonic() - started:.0f} s in all", flush=True)


if __name__ == "__main__":
    main()
