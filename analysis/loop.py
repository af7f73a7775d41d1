"""`propcomm loop`: plan, render, study, answer, estimate, update the planner, replan, report."""

from __future__ import annotations

import contextlib
import io
import json
import re
import threading
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import click
from tqdm import tqdm

from analysis.inputs import METHOD_PROPERTIES
from planner.utilities import TABLE2_PATH, active_utilities_path

STAGES: tuple[str, ...] = (
    "Plan with the current utility table",
    "Render the rating clip set",
    "Create the rating study",
    "Collect rating answers",
    "Estimate utilities",
    "Install the new utility table in the planner",
    "Replan and list the plans that change",
    "Render the recognition clip set",
    "Create the recognition study",
    "Collect recognition answers",
    "Analyse recognition",
    "Write the report",
)
#: Join limit of the loop's private server when only its own bots take part.
_BOT_JOIN_LIMIT = "100000 per minute"
#: Seconds between checks of the database while waiting for real participants.
_POLL_S = 10.0


@dataclass(frozen=True)
class LoopSettings:
    """Everything one run of the loop needs; see `propcomm loop --help`."""

    out: Path
    database_url: str
    name: str
    properties: tuple[str, ...]
    elements: tuple[str, ...]
    repetitions: tuple[int, ...]
    ratios: tuple[float, ...]
    n: int = 20
    width: int = 640
    height: int = 360
    fps: int = 30
    seed: int = 0
    n_boot: int = 2000
    start_table: Path | None = None
    truth: Path | None = None
    wait: bool = False
    host: str = "127.0.0.1"
    port: int = 0
    workers: int | None = None
    allow_missing: bool = False

    @property
    def rating_slug(self) -> str:
        """Return the rating study's slug."""
        return f"{self.name}-rating"

    @property
    def recognition_slug(self) -> str:
        """Return the recognition study's slug."""
        return f"{self.name}-recognition"


@dataclass
class LoopRecord:
    """What the loop produced, written to <out>/loop.json as it goes."""

    settings: dict[str, Any]
    started: str
    previous_table: str | None = None
    updated_table: str | None = None
    plans_changed: int | None = None
    stages_done: list[str] = field(default_factory=list)
    paths: dict[str, str] = field(default_factory=dict)
    finished: str | None = None


def run_cli(args: list[str]) -> None:
    """Run another propcomm command in this process; its failure stops the loop."""
    from planner.cli import main  # the root group; imported late since it loads this module

    # Not standalone: a failing command raises its ClickException here instead of exiting.
    code = main.main(args, prog_name="propcomm", standalone_mode=False)
    if isinstance(code, int) and code:
        raise click.ClickException(f"propcomm {' '.join(args)} exited with {code}")


def capture_cli(args: list[str]) -> str:
    """Run a propcomm command in this process and return what it printed."""
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        run_cli(args)
    return buffer.getvalue()


@contextlib.contextmanager
def serve_study(database_url: str, host: str, port: int, bots_only: bool) -> Iterator[str]:
    """Serve the study platform from a background thread; yield its base URL."""
    from werkzeug.serving import WSGIRequestHandler, make_server

    from study import create_app

    class QuietHandler(WSGIRequestHandler):
        """Handle requests without one log line each; the loop shows its own progress."""

        def log_request(self, code: int | str = "-", size: int | str = "-") -> None:
            """Log nothing for a served request."""

    config: dict[str, Any] = {"DATABASE_URL": database_url}
    if bots_only:
        # Every join comes from this process's own simulated participants.
        config["JOIN_RATE_LIMIT"] = _BOT_JOIN_LIMIT
    server = make_server(host, port, create_app(config), threaded=True,
                         request_handler=QuietHandler)
    thread = threading.Thread(target=server.serve_forever, name="propcomm-loop-server",
                              daemon=True)
    thread.start()
    try:
        yield f"http://{host}:{server.server_port}"
    finally:
        server.shutdown()
        thread.join()
        server.server_close()


def completed_participants(database_url: str, slug: str) -> int:
    """Return how many participants of a study have finished it."""
    from analysis.inputs import study_frames

    people = study_frames(database_url, slug).get("participants")
    if people is None or people.empty:
        return 0
    return int((people["state"] == "done").sum())


def wait_for_participants(database_url: str, slug: str, n: int, link: str) -> None:
    """Block until `n` real participants have completed the study, showing progress."""
    click.echo(f"  waiting for {n} participants: {link}", err=True)
    with tqdm(total=n, desc=f"participants {slug}", unit="participant") as bar:
        while (done := completed_participants(database_url, slug)) < n:
            bar.update(done - bar.n)
            time.sleep(_POLL_S)
        bar.update(min(done, n) - bar.n)


class Loop:
    """One run of the research loop; each stage calls a propcomm command."""

    def __init__(self, settings: LoopSettings) -> None:
        self.s = settings
        self.out = settings.out
        self.record = LoopRecord(
            settings={k: (str(v) if isinstance(v, Path) else v)
                      for k, v in asdict(settings).items()},
            started=datetime.now(UTC).isoformat(timespec="seconds"),
        )
        self.previous = settings.start_table or active_utilities_path() or TABLE2_PATH
        self.truth = settings.truth or TABLE2_PATH
        self.updated: Path | None = None
        self._stage = 0

    def _begin(self) -> None:
        """Announce the next stage."""
        self._stage += 1
        text = STAGES[self._stage - 1]
        click.secho(f"[{self._stage}/{len(STAGES)}] {text}", bold=True, err=True)

    def _done(self, **paths: Path) -> None:
        """Record the finished stage and its outputs, and save the record."""
        self.record.stages_done.append(STAGES[self._stage - 1])
        self.record.paths.update({k: str(v) for k, v in paths.items()})
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "loop.json").write_text(json.dumps(asdict(self.record), indent=2) + "\n",
                                           encoding="utf-8")

    def _csv(self, values: tuple[Any, ...]) -> str:
        """Join option values with commas."""
        return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in values)

    def _render_options(self) -> list[str]:
        """Return the size, frame-rate and worker options both render commands take."""
        size = ["--width", str(self.s.width), "--height", str(self.s.height),
                "--fps", str(self.s.fps)]
        if self.s.workers:
            size += ["--workers", str(self.s.workers)]
        return size + (["--allow-missing"] if self.s.allow_missing else [])

    def plans(self, table: Path, target: Path) -> Path:
        """Plan every loop property at every ratio with `table`; save the plans as JSON."""
        plans = []
        for prop in self.s.properties:
            for ratio in self.s.ratios:
                text = capture_cli(["plan", "--property", prop, "--ratio", f"{ratio:g}",
                                    "--utilities", str(table), "--json"])
                plans.append(json.loads(text))
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(json.dumps(plans, indent=2) + "\n", encoding="utf-8")
        return target

    def render_rating(self) -> Path:
        """Render the rating clips; return their manifest."""
        folder = self.out / "clips" / "rating"
        args = ["render", "rating-set", "--out", str(folder),
                "--properties", ",".join(self.s.properties),
                "--repetitions", self._csv(self.s.repetitions),
                "--utilities", str(self.previous), *self._render_options()]
        if self.s.elements:
            args[4:4] = ["--elements", ",".join(self.s.elements)]
        run_cli(args)
        return self._manifest(folder)

    def render_recognition(self, table: Path) -> Path:
        """Render the recognition clips planned with `table`; return their manifest."""
        folder = self.out / "clips" / "recognition"
        run_cli(["render", "recognition-set", "--out", str(folder),
                 "--ratios", self._csv(self.s.ratios),
                 "--properties", ",".join(self.s.properties),
                 "--utilities", str(table), *self._render_options()])
        return self._manifest(folder)

    @staticmethod
    def _manifest(folder: Path) -> Path:
        """Return a rendered set's manifest, failing if the renderer wrote none."""
        manifest = folder / "manifest.json"
        if not manifest.is_file():
            raise click.ClickException(f"rendering wrote no manifest at {manifest}")
        return manifest

    def create_study(self, kind: str, slug: str, manifest: Path) -> None:
        """Create one study from a clip manifest."""
        extra = ["--plausible"] if kind == "recognition" else []
        run_cli(["study", "create", "--kind", kind, "--slug", slug, "--clips", str(manifest),
                 "--title", f"{self.s.name} {kind}", "--planned-n", str(self.s.n),
                 "--database-url", self.s.database_url, *extra])

    def collect(self, slug: str, manifest: Path, base_url: str) -> None:
        """Get `n` completed participants: bots over HTTP, or real ones with --wait."""
        if self.s.wait:
            wait_for_participants(self.s.database_url, slug, self.s.n, f"{base_url}/s/{slug}")
            return
        run_cli(["bots", "--study", slug, "--n", str(self.s.n), "--url", base_url,
                 "--manifest", str(manifest), "--utilities", str(self.truth),
                 "--seed", str(self.s.seed), "--database-url", self.s.database_url])

    def run(self) -> Path:
        """Run every stage; return the report's path."""
        self.record.previous_table = str(self.previous)
        self._begin()
        click.echo(f"  utility table: {self.previous}", err=True)
        self._done(plans_before=self.plans(self.previous, self.out / "plans" / "before.json"))
        self._begin()
        rating_manifest = self.render_rating()
        self._done(rating_manifest=rating_manifest)
        self._begin()
        run_cli(["db", "upgrade", "--database-url", self.s.database_url])
        self.create_study("rating", self.s.rating_slug, rating_manifest)
        self._done()
        with serve_study(self.s.database_url, self.s.host, self.s.port,
                         bots_only=not self.s.wait) as base_url:
            click.echo(f"  study platform at {base_url}", err=True)
            self._begin()
            self.collect(self.s.rating_slug, rating_manifest, base_url)
            self._done()
            updated, changes = self.update_planner()
            self._begin()
            recognition_manifest = self.render_recognition(updated)
            self._done(recognition_manifest=recognition_manifest)
            self._begin()
            self.create_study("recognition", self.s.recognition_slug, recognition_manifest)
            self._done()
            self._begin()
            self.collect(self.s.recognition_slug, recognition_manifest, base_url)
            self._done()
        return self.finish(updated, changes)

    def update_planner(self) -> tuple[Path, Path]:
        """Estimate utilities, install them, replan; return the new table and the diff file."""
        s = self.s
        self._begin()
        utilities_dir = self.out / "analysis" / "utilities"
        run_cli(["analyze", "utilities", "--study", s.rating_slug,
                 "--database-url", s.database_url, "--out", str(utilities_dir),
                 "--base", str(self.previous), "--n-boot", str(s.n_boot),
                 "--seed", str(s.seed)])
        self._done(utilities=utilities_dir / "utilities.csv")

        self._begin()
        run_cli(["utilities", "update", "--from", str(utilities_dir)])
        updated = active_utilities_path()
        if updated is None:
            raise click.ClickException("`propcomm utilities update` left no active table")
        self.updated = updated
        self.record.updated_table = str(updated)
        self._done(updated_table=updated)

        self._begin()
        plans_after = self.plans(updated, self.out / "plans" / "after.json")
        diff = capture_cli(["utilities", "diff", str(self.previous), str(updated),
                            "--ratios", self._csv(s.ratios)])
        changes = self.out / "plans" / "changes.txt"
        changes.write_text(diff, encoding="utf-8")
        self.record.plans_changed = count_plan_changes(diff)
        click.echo(f"  {self.record.plans_changed} plan(s) change", err=True)
        self._done(plans_after=plans_after, plan_changes=changes)
        return updated, changes

    def finish(self, updated: Path, changes: Path) -> Path:
        """Analyse the recognition answers and write the report; return its path."""
        s = self.s
        self._begin()
        recognition_dir = self.out / "analysis" / "recognition"
        run_cli(["analyze", "recognition", "--study", s.recognition_slug,
                 "--database-url", s.database_url, "--out", str(recognition_dir)])
        self._done(recognition=recognition_dir / "recognition_rates.csv")

        self._begin()
        report_path = self.out / "report.html"
        run_cli(["report", "--study", s.rating_slug, "--study", s.recognition_slug,
                 "--database-url", s.database_url, "--previous", str(self.previous),
                 "--updated", str(updated), "--plan-changes", str(changes),
                 "--title", f"propcomm loop {s.name}", "--out", str(report_path)])
        self.record.finished = datetime.now(UTC).isoformat(timespec="seconds")
        self._done(report=report_path)
        return report_path

def count_plan_changes(diff_text: str) -> int:
    """Return how many plans `propcomm utilities diff` reported as changed."""
    match = re.search(r"^(\d+) plan\(s\) change\.$", diff_text, flags=re.MULTILINE)
    return int(match.group(1)) if match else 0



def _split(value: str, option: str) -> list[str]:
    """Split a comma-separated option value, refusing an empty list."""
    items = [v.strip() for v in value.split(",") if v.strip()]
    if not items:
        raise click.BadParameter("give at least one value", param_hint=option)
    return items


def parse_properties(value: str) -> tuple[str, ...]:
    """Return the properties of --properties, refusing unknown names."""
    from analysis.inputs import load_vocabulary

    valid = load_vocabulary().properties
    names = _split(value, "--properties")
    unknown = [n for n in names if n not in valid]
    if unknown:
        raise click.BadParameter(f"unknown {', '.join(map(repr, unknown))}; valid: "
                                 f"{', '.join(valid)}", param_hint="--properties")
    return tuple(dict.fromkeys(names))


def parse_numbers(value: str, option: str, kind: type, low: float, high: float) -> tuple:
    """Return the numbers of a comma-separated option, each within [low, high]."""
    out = []
    for item in _split(value, option):
        try:
            number = kind(item)
        except ValueError:
            what = "an integer" if kind is int else "a number"
            raise click.BadParameter(f"{item!r} is not {what}", param_hint=option) from None
        if not low <= number <= high:
            raise click.BadParameter(f"{item} is outside {low:g}..{high:g}", param_hint=option)
        out.append(number)
    return tuple(dict.fromkeys(out))


@click.command("loop")
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Folder for clips, analyses, plans and the report "
                   "(default: <instance>/loops/<name>).")
@click.option("--name", default=None, help="Study slug prefix (default: loop-<UTC time>).")
@click.option("--properties", default=",".join(METHOD_PROPERTIES), show_default=True,
              help="Properties to rate, plan and recognise.")
@click.option("--elements", default=None,
              help="Key elements to rate (Table II names; default: every element of the "
                   "properties).")
@click.option("--repetitions", default="1,2,3,4", show_default=True,
              help="Repetition counts of repeatable elements to rate.")
@click.option("--ratios", default="1,1.5,2,2.5,3", show_default=True,
              help="Time ratios of the recognition study.")
@click.option("--n", "n", type=click.IntRange(min=1), default=20, show_default=True,
              help="Participants per study.")
@click.option("--width", type=click.IntRange(min=16), default=640, show_default=True)
@click.option("--height", type=click.IntRange(min=16), default=360, show_default=True)
@click.option("--fps", type=click.IntRange(min=1), default=30, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of the bots and the bootstrap.")
@click.option("--n-boot", type=click.IntRange(min=100), default=2000, show_default=True)
@click.option("--utilities", "start_table", type=click.Path(path_type=Path, dir_okay=False,
              exists=True), default=None,
              help="Utility table to start from (default: the active one, else Table II).")
@click.option("--truth", type=click.Path(path_type=Path, dir_okay=False, exists=True),
              default=None, help="True utilities of the bots' response model "
                                 "(default: Table II).")
@click.option("--wait", is_flag=True,
              help="Wait for real participants instead of running bots.")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address the study platform listens on during the loop.")
@click.option("--port", type=click.IntRange(min=0, max=65535), default=0,
              help="Port of the study platform (default: a free one).")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Render processes (default: the renderer's).")
@click.option("--allow-missing", is_flag=True,
              help="Build the clip sets without clips whose segments fail to render.")
@click.option("--database-url", default=None, metavar="URL",
              help="Study database (default: $DATABASE_URL, else the instance's SQLite file).")
def loop(
    out: Path | None, name: str | None, properties: str, elements: str | None,
    repetitions: str, ratios: str, n: int, width: int, height: int, fps: int, seed: int,
    n_boot: int, start_table: Path | None, truth: Path | None, wait: bool, host: str,
    port: int, workers: int | None, allow_missing: bool, database_url: str | None,
) -> None:
    """Run the research loop: rate, estimate, update the planner, replan, recognise, report.

    Plan -> render the rating set -> rating study -> answers (simulated participants over
    HTTP, or real ones with --wait) -> utilities -> install the new table -> replan ->
    render the recognition set -> recognition study -> answers -> analysis -> report.
    """
    from planner.instance import instance_dir
    from study.db import default_database_url

    name = name or "loop-" + datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    if not re.fullmatch(r"[a-z0-9][a-z0-9-]{0,50}", name):
        raise click.BadParameter("use lower-case letters, digits and '-'", param_hint="--name")
    settings = LoopSettings(
        out=out or instance_dir() / "loops" / name,
        database_url=database_url or default_database_url(),
        name=name,
        properties=parse_properties(properties),
        elements=tuple(_split(elements, "--elements")) if elements else (),
        repetitions=parse_numbers(repetitions, "--repetitions", int, 1, 4),
        ratios=parse_numbers(ratios, "--ratios", float, 1.0, 10.0),
        n=n, width=width, height=height, fps=fps, seed=seed, n_boot=n_boot,
        start_table=start_table, truth=truth, wait=wait, host=host, port=port,
        workers=workers, allow_missing=allow_missing,
    )
    report_path = Loop(settings).run()
    click.echo(f"loop {name} finished; report: {report_path}")
