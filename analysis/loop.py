"""The research loop as a Python API: plan, render, study, answer, estimate, update, replan,
recognise, report.

Each stage is a function over the other packages' public functions that returns what it
made (plans, manifests, tables, the list of changed plans); `Loop.run` chains them and
`propcomm loop` (analysis.bots_cli) is a thin layer over it. Nothing here builds argv
lists or reads text printed for people.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from planner.files import write_json
from planner.method import DEFAULT_RATIOS, PROPERTIES
from planner.utilities import TABLE2_PATH, active_utilities_path, load_utilities

if TYPE_CHECKING:
    from analysis.bots import BotSummary
    from planner.plan import Plan, PlanChange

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
#: How much faster than real time the loop renders clips for simulated participants, who
#: watch every clip to its end (the server's viewing rule) but need not do so in real time.
BOT_PLAYBACK_SPEED = 10.0


class LoopError(RuntimeError):
    """A stage of the loop could not be done; the message says which and why."""


@dataclass(frozen=True)
class LoopSettings:
    """Everything one run of the loop needs; see `propcomm loop --help`."""

    out: Path
    database_url: str
    name: str
    properties: tuple[str, ...] = PROPERTIES
    elements: tuple[str, ...] = ()
    repetitions: tuple[int, ...] = (1, 2, 3, 4)
    ratios: tuple[float, ...] = DEFAULT_RATIOS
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
    transitions: str = "measured"
    #: Clip time over real time; None: BOT_PLAYBACK_SPEED with bots, 1 with real people.
    playback_speed: float | None = None
    concurrency: int = 8

    def __post_init__(self) -> None:
        if self.wait and self.speed != 1:
            raise LoopError(f"playback speed {self.speed:g}: real participants (--wait) "
                            "watch the clips in real time; leave the speed at 1")

    @property
    def speed(self) -> float:
        """Return the playback speed the clips are rendered at."""
        if self.playback_speed is not None:
            return float(self.playback_speed)
        return 1.0 if self.wait else BOT_PLAYBACK_SPEED

    @property
    def simulated(self) -> bool:
        """Return whether the answers come from the loop's own simulated participants."""
        return not self.wait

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
    simulated: bool = True
    playback_speed: float = 1.0
    previous_table: str | None = None
    updated_table: str | None = None
    installed_simulated: bool = False
    plans_changed: int | None = None
    utility_only_changes: int | None = None
    stages_done: list[str] = field(default_factory=list)
    paths: dict[str, str] = field(default_factory=dict)
    answers: dict[str, int] = field(default_factory=dict)
    finished: str | None = None


@dataclass
class LoopResult:
    """The values a whole run returns."""

    plans_before: list[Plan]
    plans_after: list[Plan]
    rating_manifest: Path
    recognition_manifest: Path
    previous_table: Path
    updated_table: Path
    changes: list[PlanChange]
    report: Path
    bots: dict[str, BotSummary] = field(default_factory=dict)

    @property
    def changed_plans(self) -> list[PlanChange]:
        """Return the plans whose key-element sequence changed."""
        return by_kind(self.changes).get("sequence", [])


def by_kind(changes: Sequence[PlanChange]) -> dict[str, list[PlanChange]]:
    """Group plan changes by kind: "sequence", "utility" (only), "unchanged"."""
    groups: dict[str, list[PlanChange]] = {}
    for change in changes:
        groups.setdefault(change.kind, []).append(change)
    return groups


def _quiet_echo(text: str) -> None:
    """Print nothing (the default reporter of the Python API)."""


# --- stages, each returning what it made ------------------------------------------------------

def make_plans(s: LoopSettings, table: Path) -> list[Plan]:
    """Return one plan per loop property x ratio with `table`."""
    from planner.plan import plan_all

    return plan_all(s.properties, s.ratios, table, s.transitions)


def save_plans(plans: Sequence[Plan], target: Path) -> Path:
    """Write plans as one JSON list and return the path."""
    target.parent.mkdir(parents=True, exist_ok=True)
    return write_json(target, [p.to_dict() for p in plans])


def render_settings(s: LoopSettings) -> Any:
    """Return the render settings of both clip sets (size, frame rate, playback speed)."""
    from sim.segments import default_settings

    return default_settings(s.width, s.height, s.fps, playback_speed=s.speed)


def render_rating(s: LoopSettings, table: Path, folder: Path) -> Path:
    """Render the rating clips of the loop's properties and elements; return the manifest."""
    from sim.clipset import render_rating_set

    return render_rating_set(folder, properties=list(s.properties),
                             elements=list(s.elements) or None,
                             repetitions=list(s.repetitions), utilities=table,
                             settings=render_settings(s), workers=s.workers,
                             allow_missing=s.allow_missing, progress=False)


def render_recognition(s: LoopSettings, plans: Sequence[Plan], folder: Path) -> Path:
    """Render the familiarisation clip and the given plans; return the manifest."""
    from sim.clipset import render_recognition_set

    return render_recognition_set(folder, ratios=list(s.ratios), properties=list(s.properties),
                                  plans=list(plans), settings=render_settings(s),
                                  workers=s.workers, allow_missing=s.allow_missing,
                                  progress=False)


def create_study(s: LoopSettings, kind: str, slug: str, manifest: Path,
                 plausible: bool = False) -> None:
    """Create one study of `kind` from a clip manifest (asking plausibility if told)."""
    from study.db import session_factory
    from study.studies import StudyError, StudySettings
    from study.studies import create_study as create

    settings = StudySettings(kind=kind, slug=slug, manifest=str(manifest),
                             title=f"{s.name} {kind}", planned_n=s.n, plausible=plausible)
    try:
        with session_factory(s.database_url)() as session, session.begin():
            create(session, settings)
    except StudyError as exc:
        raise LoopError(f"cannot create study {slug!r}: {exc}") from exc


def collect(s: LoopSettings, slug: str, manifest: Path, base_url: str,
            echo: Callable[[str], None] = _quiet_echo) -> BotSummary | None:
    """Get `n` completed participants: bots over HTTP, or real ones with `wait`."""
    from analysis.bots import MUST_FAIL, load_clips, run_bots

    if s.wait:
        wait_for_participants(s.database_url, slug, s.n, f"{base_url}/s/{slug}", echo)
        return None
    # The first bot also sends the steps the server must refuse, so every loop checks that
    # a changed replay, an early answer and a wrong token are refused with nothing stored.
    summary = run_bots(base_url, slug, s.n, load_clips(manifest),
                       load_utilities(s.truth or TABLE2_PATH), seed=s.seed, progress=False,
                       database_url=s.database_url, concurrency=s.concurrency,
                       must_fail=tuple(MUST_FAIL), must_fail_participants=1)
    echo(f"  {summary.message()}")
    return summary


def estimate(s: LoopSettings, previous: Path, folder: Path,
             echo: Callable[[str], None] = _quiet_echo) -> Path:
    """Estimate utilities from the rating study into `folder`; return its utility table."""
    from analysis.cli import run_utilities
    from analysis.inputs import study_rating_answers

    answers = study_rating_answers(s.database_url, s.rating_slug)
    for line in run_utilities(answers.frame, folder, f"study {s.rating_slug}", previous, True,
                              s.n_boot, s.seed, policy=answers.settings.policy):
        echo(f"  {line}")
    return folder / "utility_table.json"


def install(s: LoopSettings, table: Path, echo: Callable[[str], None] = _quiet_echo) -> Path:
    """Install the estimated table as the planner's active one; return the installed file.

    Only the loop's own simulated participants make it pass `allow_simulated=True`; a
    table from simulated answers is otherwise refused (CONTRACTS C5).
    """
    from planner.utilities import install_utilities

    installed = install_utilities(table, allow_simulated=s.simulated)
    provenance = load_utilities(installed).provenance
    if provenance.simulated:
        echo(f"  installed {installed.name} with allow_simulated=True: it comes from "
             f"{provenance.simulated_participants} SIMULATED participants, not people")
    else:
        echo(f"  installed {installed.name}")
    return installed


def replan(s: LoopSettings, previous: Path, updated: Path) -> list[PlanChange]:
    """Return how every loop plan changes from the previous to the updated table."""
    from planner.plan import plan_changes

    return plan_changes(load_utilities(previous), load_utilities(updated), s.ratios,
                        properties=s.properties, transitions=s.transitions,
                        include_unchanged=True)


def analyse_recognition(s: LoopSettings, folder: Path,
                        echo: Callable[[str], None] = _quiet_echo) -> Path:
    """Analyse the recognition study into `folder`; return its rates file."""
    from analysis.cli import run_recognition
    from analysis.inputs import study_recognition_answers

    answers = study_recognition_answers(s.database_url, s.recognition_slug)
    for line in run_recognition(answers.frame, folder, policy=answers.settings.policy,
                                seed=s.seed):
        echo(f"  {line}")
    return folder / "recognition_rates.csv"


def write_loop_report(s: LoopSettings, previous: Path, updated: Path, utilities_dir: Path,
                      changes_text: Path, target: Path) -> Path:
    """Write the report over both studies and the table the loop installed."""
    from analysis.cli import collect_report_inputs
    from analysis.report import render_report, write_report

    inputs = collect_report_inputs(
        (s.rating_slug, s.recognition_slug), s.database_url, None, None, previous, updated,
        changes_text, f"propcomm loop {s.name}", utilities_dir=utilities_dir,
        ratios=s.ratios, seed=s.seed)
    return write_report(render_report(inputs), target)


# --- serving and waiting ----------------------------------------------------------------------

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


def wait_for_participants(database_url: str, slug: str, n: int, link: str,
                          echo: Callable[[str], None] = _quiet_echo) -> None:
    """Block until `n` real participants have completed the study, showing progress."""
    from tqdm import tqdm

    echo(f"  waiting for {n} participants: {link}")
    with tqdm(total=n, desc=f"participants {slug}", unit="participant") as bar:
        while (done := completed_participants(database_url, slug)) < n:
            bar.update(done - bar.n)
            time.sleep(_POLL_S)
        bar.update(min(done, n) - bar.n)


# --- the whole run ----------------------------------------------------------------------------

class Loop:
    """One run of the research loop, stage by stage; `echo` reports progress."""

    def __init__(self, settings: LoopSettings,
                 echo: Callable[[str], None] = _quiet_echo) -> None:
        self.s = settings
        self.out = settings.out
        self.echo = echo
        self.record = LoopRecord(
            settings={k: (str(v) if isinstance(v, Path) else v)
                      for k, v in asdict(settings).items()},
            started=datetime.now(UTC).isoformat(timespec="seconds"),
            simulated=settings.simulated, playback_speed=settings.speed,
        )
        self.previous = settings.start_table or active_utilities_path() or TABLE2_PATH
        self._stage = 0

    def _begin(self) -> None:
        """Announce the next stage."""
        self._stage += 1
        self.echo(f"[{self._stage}/{len(STAGES)}] {STAGES[self._stage - 1]}")

    def _done(self, **paths: Path) -> None:
        """Record the finished stage and its outputs, and save the record."""
        self.record.stages_done.append(STAGES[self._stage - 1])
        self.record.paths.update({k: str(v) for k, v in paths.items()})
        self.out.mkdir(parents=True, exist_ok=True)
        write_json(self.out / "loop.json", asdict(self.record))

    def run(self) -> LoopResult:
        """Run every stage and return what they made."""
        s = self.s
        self.record.previous_table = str(self.previous)
        self._begin()
        self.echo(f"  utility table: {self.previous}")
        plans_before = make_plans(s, self.previous)
        self._done(plans_before=save_plans(plans_before, self.out / "plans" / "before.json"))

        self._begin()
        if s.speed != 1:
            self.echo(f"  clips at playback speed {s.speed:g}x: the simulated participants "
                      f"watch every clip to its end, in 1/{s.speed:g} of real time")
        rating_manifest = render_rating(s, self.previous, self.out / "clips" / "rating")
        self._done(rating_manifest=rating_manifest)

        self._begin()
        from study.db import upgrade

        upgrade(s.database_url)
        create_study(s, "rating", s.rating_slug, rating_manifest)
        self._done()
        bots: dict[str, BotSummary] = {}
        with serve_study(s.database_url, s.host, s.port, bots_only=s.simulated) as base_url:
            self.echo(f"  study platform at {base_url}")
            self._begin()
            self._collected(bots, s.rating_slug, collect(s, s.rating_slug, rating_manifest,
                                                         base_url, self.echo))
            updated, utilities_dir, changes, plans_after = self.update_planner()

            self._begin()
            recognition_manifest = render_recognition(s, plans_after,
                                                      self.out / "clips" / "recognition")
            self._done(recognition_manifest=recognition_manifest)
            self._begin()
            create_study(s, "recognition", s.recognition_slug, recognition_manifest,
                         plausible=True)
            self._done()
            self._begin()
            self._collected(bots, s.recognition_slug,
                            collect(s, s.recognition_slug, recognition_manifest, base_url,
                                    self.echo))
        report = self.finish(updated, utilities_dir)
        return LoopResult(plans_before, plans_after, rating_manifest, recognition_manifest,
                          Path(self.previous), updated, changes, report, bots)

    def _collected(self, bots: dict[str, BotSummary], slug: str,
                   summary: BotSummary | None) -> None:
        """Record a stage's answers."""
        if summary is not None:
            bots[slug] = summary
            self.record.answers[slug] = summary.answers
        self._done()

    def update_planner(self) -> tuple[Path, Path, list[PlanChange], list[Plan]]:
        """Estimate, install, replan; return the new table, the analysis, changes, plans."""
        from planner.commands import format_changes

        s = self.s
        self._begin()
        utilities_dir = self.out / "analysis" / "utilities"
        estimated = estimate(s, Path(self.previous), utilities_dir, self.echo)
        self._done(utilities=utilities_dir / "utilities.csv")

        self._begin()
        updated = install(s, estimated, self.echo)
        self.record.updated_table = str(updated)
        self.record.installed_simulated = bool(load_utilities(updated).provenance.simulated)
        self._done(updated_table=updated)

        self._begin()
        plans_after = make_plans(s, updated)
        changes = replan(s, Path(self.previous), updated)
        text = self.out / "plans" / "changes.txt"
        text.write_text(format_changes(changes) + "\n", encoding="utf-8")
        groups = by_kind(changes)
        sequence = groups.get("sequence", [])
        self.record.plans_changed = len(sequence)
        self.record.utility_only_changes = len(groups.get("utility", []))
        self.echo(f"  {len(sequence)} plan(s) change their sequence"
                  + "".join(f"\n    {c.property} at ratio {c.time_ratio:g}: {c.side('old')}"
                            f" -> {c.side('new')}" for c in sequence))
        self._done(plans_after=save_plans(plans_after, self.out / "plans" / "after.json"),
                   plan_changes=text)
        return updated, utilities_dir, changes, plans_after

    def finish(self, updated: Path, utilities_dir: Path) -> Path:
        """Analyse the recognition answers and write the report; return its path."""
        self._begin()
        recognition_dir = self.out / "analysis" / "recognition"
        self._done(recognition=analyse_recognition(self.s, recognition_dir, self.echo))

        self._begin()
        report = write_loop_report(self.s, Path(self.previous), updated, utilities_dir,
                                   self.out / "plans" / "changes.txt",
                                   self.out / "report.html")
        if self.s.simulated:
            self.echo("  the report carries the SIMULATED PARTICIPANTS banner")
        self.record.finished = datetime.now(UTC).isoformat(timespec="seconds")
        self._done(report=report)
        return report


def run_loop(settings: LoopSettings,
             echo: Callable[[str], None] = _quiet_echo) -> LoopResult:
    """Run the whole loop with `settings`; return its plans, manifests, tables and report."""
    return Loop(settings, echo).run()


def __getattr__(name: str) -> Any:
    """Serve `loop`, the click command, from analysis.bots_cli (where it moved)."""
    if name == "loop":
        from analysis.bots_cli import loop_command

        return loop_command
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
