"""First run: build a small clip set, create demo studies and an account, then serve them."""

from __future__ import annotations

import hashlib
import json
import secrets
from dataclasses import dataclass
from pathlib import Path

import click

from planner.common.instance import instance_dir

DEMO_EMAIL = "demo@example.org"
#: What fills the default consent's blanks in the demo studies (a real study names its own).
DEMO_CONSENT = {
    "researcher": "the propcomm demo",
    "institution": "this computer",
    "contact": DEMO_EMAIL,
    "retention": "as long as this demo's instance folder exists",
}
# Two contrasting properties, each with its best-rated key element (Table II).
DEMO_PROPERTIES = ("heavy", "light")
DEMO_ELEMENTS = ("fail", "raise and lower")
DEMO_RATIOS = (1.0, 2.0)
DEMO_SIZE = (640, 360)
DEMO_FPS = 12


@dataclass(frozen=True)
class DemoStudy:
    """One demo study: its slug (which also names the clip set it is built from) and kind."""

    slug: str
    kind: str
    plausible: bool = False


STUDIES = (
    DemoStudy("demo-rating", "rating"),
    DemoStudy("demo-recognition", "recognition", plausible=True),
)


def _step(number: int, text: str) -> None:
    """Print one numbered progress line."""
    click.secho(f"[{number}/6] {text}", bold=True, err=True)


def _reusable(manifest: Path, size: tuple[int, int], fps: int) -> int:
    """Return how many clips an earlier demo render left intact at this size, else 0."""
    try:
        clips = json.loads(manifest.read_text())["clips"]
        for clip in clips:
            if (clip["width"], clip["height"], clip["fps"]) != (*size, fps):
                return 0
            if clip["kind"] != "familiarisation" and clip["property"] not in DEMO_PROPERTIES:
                return 0
            body = (manifest.parent / clip["path"]).read_bytes()
            if hashlib.sha256(body).hexdigest() != clip["sha256"]:
                return 0
            if not (manifest.parent / clip["poster"]).is_file():
                return 0
    except (OSError, ValueError, KeyError, TypeError):
        return 0  # missing, unreadable or from another version: render again
    shown = {c["property"] for c in clips if c["kind"] != "familiarisation"}
    return len(clips) if shown == set(DEMO_PROPERTIES) else 0


def _render_set(demo: DemoStudy, out: Path, size: tuple[int, int], fps: int) -> Path:
    """Render the clip set of one demo study into `out`; return its manifest."""
    # sim's renderer loads PyBullet: imported only when a clip set is rendered, not reused.
    from sim.clipset import render_rating_set, render_recognition_set
    from sim.segments import default_settings

    settings = default_settings(size[0], size[1], fps)
    if demo.kind == "rating":
        return render_rating_set(out, properties=list(DEMO_PROPERTIES),
                                 elements=list(DEMO_ELEMENTS), repetitions=[1, 2],
                                 settings=settings)
    return render_recognition_set(out, properties=list(DEMO_PROPERTIES),
                                  ratios=list(DEMO_RATIOS), settings=settings)


def _render(clips: Path, size: tuple[int, int], fps: int, again: bool) -> dict[str, Path]:
    """Render the demo clip sets unless an earlier run left them intact; return manifests."""
    manifests: dict[str, Path] = {}
    for demo in STUDIES:
        name = demo.slug
        folder = clips / name
        kept = 0 if again else _reusable(folder / "manifest.json", size, fps)
        if kept:
            click.echo(f"  {name}: reusing {kept} clips rendered earlier at "
                       f"{size[0]}x{size[1]}, {fps} fps (--rerender renders them again)")
            manifests[name] = folder / "manifest.json"
        else:
            try:
                manifests[name] = _render_set(demo, folder, size, fps)
            except (ValueError, RuntimeError) as exc:
                raise click.ClickException(f"rendering {name}: {exc}") from exc
            click.echo(f"  {name}: rendered -> {manifests[name]}")
    return manifests


def _studies(database_url: str, manifests: dict[str, Path]) -> list[tuple[DemoStudy, bool]]:
    """Create each demo study unless it exists; return them with whether each is new."""
    from study.db import session_factory
    from study.studies import StudyError, StudySettings, create_study, find_study, share_study

    made = []
    with session_factory(database_url)() as session, session.begin():
        for demo in STUDIES:
            try:
                find_study(session, demo.slug)
            except StudyError:
                create_study(session, StudySettings(
                    kind=demo.kind, slug=demo.slug, manifest=str(manifests[demo.slug]),
                    title=f"Demo {demo.kind} study",
                    plausible=demo.plausible, owner=DEMO_EMAIL, consent_details=DEMO_CONSENT,
                    require_filled_consent=True,
                ))
                made.append((demo, True))
            else:
                # A demo study the demo account cannot see would be no demo at all.
                share_study(session, demo.slug, DEMO_EMAIL)
                made.append((demo, False))
    return made


def _account(database_url: str) -> str:
    """Create the demo experimenter, or reset its password; return the new password."""
    from study.dashboard.auth import ensure_user
    from study.db import session_factory

    password = secrets.token_urlsafe(12)
    with session_factory(database_url)() as session, session.begin():
        ensure_user(session, DEMO_EMAIL, password, reset=True)
    return password


@click.command("demo")
@click.option("--host", default="127.0.0.1", show_default=True)
@click.option("--port", default=5000, show_default=True, type=int)
@click.option("--workers", default=2, show_default=True, type=int)
@click.option("--no-serve", is_flag=True, help="set everything up, print the links, then stop")
@click.option("--width", default=DEMO_SIZE[0], show_default=True, type=click.IntRange(16, 1920),
              help="clip width in pixels")
@click.option("--height", default=DEMO_SIZE[1], show_default=True, type=click.IntRange(16, 1080),
              help="clip height in pixels")
@click.option("--fps", default=DEMO_FPS, show_default=True, type=click.IntRange(1, 60))
@click.option("--rerender", is_flag=True, help="render the clips even if intact ones exist")
def demo(host: str, port: int, workers: int, no_serve: bool, width: int, height: int,
         fps: int, rerender: bool) -> None:
    """Build a small clip set, create demo studies and an account, and serve them."""
    from study.db import default_database_url, upgrade
    from study.serving import check_port_free

    if not no_serve:
        check_port_free(host, port)  # before minutes of rendering, not after
    database_url = default_database_url()
    base = f"http://{host}:{port}"
    _step(1, "Upgrading the database")
    upgrade(database_url)
    _step(2, f"Rendering the demo clips at {width}x{height}, {fps} fps "
             "(clips from an earlier run are reused)")
    manifests = _render(instance_dir() / "clips", (width, height), fps, rerender)
    _step(3, f"Setting a new password for {DEMO_EMAIL}")
    password = _account(database_url)
    _step(4, f"Creating the demo studies, owned by {DEMO_EMAIL}")
    studies = _studies(database_url, manifests)
    _step(5, "Ready")
    for study, new in studies:
        state = "created" if new else "reused"
        click.echo(f"  {study.kind} study ({state}): {base}/s/{study.slug}")
    click.echo(f"  dashboard: {base}/dashboard/")
    click.echo(f"  login: {DEMO_EMAIL}  password: {password}  (shown once; rerun to reset)")
    if no_serve:
        _step(6, "Not serving (--no-serve)")
        return
    _step(6, f"Serving on {base} with {workers} workers (Ctrl-C stops)")
    from study.cli import serve

    click.get_current_context().invoke(serve, host=host, port=port, workers=workers)
