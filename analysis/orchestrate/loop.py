"""The research loop as a Python API: plan, render, study, answer, estimate, update, replan,
recognise, report.

Each stage is a function over the other packages' public functions that returns what it
made (plans, manifests, tables, the list of changed plans); `Loop.run` chains them and
`propcomm loop` (analysis.orchestrate.commands) is a thin layer over it. Nothing here builds argv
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

from planner.common.files import write_json
from planner.common.method import DEFAULT_RATIOS, PROPERTIES
from planner.plan import OBJECTIVES
from planner.utilities import TABLE2_PATH, active_utilities_path, load_utilities

if TYPE_CHECKING:
    from analysis.bots import BotSummary
    from planner.plan import Plan, PlanChange
    from planner.recognition import RecognitionModel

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
#: The stages `--element-study` adds after the rating answers: an element-recognition
#: study whose answers fit the recognition model the recognition objective plans with.
ELEMENT_STAGES: tuple[str, ...] = (
    "Create the element-recognition study",
    "Collect element-recognition answers",
    "Analyse element recognition and fit the recognition model",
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
    #: Also run an element-recognition study over the rating clips and fit a model on it.
    element_study: bool = False
    #: The replan's objective: "utility" (published) or "recognition" (needs a model).
    objective: str = "utility"
    #: A recognition model file to replan with instead of (or before) fitting one.
    model: Path | None = None
    #: Run the rating study adaptively: each participant rates the clips most useful to
    #: the plans (planner.adaptive), `clips_per_participant` of them (None: a third).
    adaptive: bool = False
    clips_per_participant: int | None = None

    def __post_init__(self) -> None:
        if self.wait and self.speed != 1:
            raise LoopError(f"playback speed {self.speed:g}: real participants (--wait) "
                            "watch the clips in real time; leave the speed at 1")
        if self.objective not in OBJECTIVES:
            raise LoopError(f"objective {self.objective!r}: choose one of {', '.join(OBJECTIVES)}")
        if self.objective == "recognition" and not (self.element_study or self.model):
            raise LoopError("the recognition objective plans with a recognition model: run "
                            "the element study (--element-study) or give one (--model FILE)")
        if self.clips_per_participant is not None and not self.adaptive:
            raise LoopError("--clips-per-participant applies to an adaptive rating study: "
                            "add --adaptive")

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

    @property
    def elements_slug(self) -> str:
        """Return the element-recognition study's slug."""
        return f"{self.name}-elements"

    @property
    def stages(self) -> tuple[str, ...]:
        """Return the stages this run goes through, in order."""
        if not self.element_study:
            return STAGES
        at = STAGES.index("Collect rating answers") + 1
        return (*STAGES[:at], *ELEMENT_STAGES, *STAGES[at:])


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
    objective: str = "utility"
    recognition_model: str | None = None
    #: Plans whose sequence the recognition objective changes from the utility one.
    objective_changes: int | None = None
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
    #: The recognition model the replan used (fitted by the element study, or given).
    recognition_model: Path | None = None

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

def make_plans(s: LoopSettings, table: Path, objective: str = "utility",
               model: RecognitionModel | None = None) -> list[Plan]:
    """Return one plan per loop property x ratio with `table` (and the objective's model)."""
    from planner.plan import plan_all

    if objective == "utility" and model is None:
        return plan_all(s.properties, s.ratios, table, s.transitions)
    return plan_all(s.properties, s.ratios, table, s.transitions, objective=objective,
                    model=model)


def plan_keys(plan: Plan) -> tuple[tuple[str, int], ...]:
    """Return a plan's key elements as (element, repetitions), transitions left out."""
    return tuple((e["element"], int(e["repetitions"])) for e in plan.to_dict()["elements"]
                 if e.get("stage") != "transition")


def _keys_text(plan: Plan) -> str:
    """Return a plan's key elements as one line (element xN when repeated)."""
    return ", ".join(e if r == 1 else f"{e} x{r}" for e, r in plan_keys(plan)) or "(none)"


def objective_changes(utility_plans: Sequence[Plan], recognition_plans: Sequence[Plan]
                      ) -> list[tuple[Plan, Plan]]:
    """Return the (utility, recognition) plan pairs whose key-element sequences differ."""
    by_cell = {(p.property, p.time_ratio): p for p in utility_plans}
    return [(by_cell[(p.property, p.time_ratio)], p) for p in recognition_plans
            if (p.property, p.time_ratio) in by_cell
            and plan_keys(by_cell[(p.property, p.time_ratio)]) != plan_keys(p)]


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
                 plausible: bool = False, adaptive: bool = False) -> None:
    """Create one study of `kind` from a clip manifest (plausibility, adaptive if told)."""
    from study.db import session_factory
    from study.studies import StudyError, StudySettings
    from study.studies import create_study as create

    settings = StudySettings(kind=kind, slug=slug, manifest=str(manifest),
                             title=f"{s.name} {kind}", planned_n=s.n, plausible=plausible,
                             adaptive=adaptive,
                             clips_per_participant=s.clips_per_participant if adaptive else None)
    try:
        with session_factory(s.database_url)() as session, session.begin():
            create(session, settings)
    except StudyError as exc:
        raise LoopError(f"cannot create study {slug!r}: {exc}") from exc


def collect(s: LoopSettings, slug: str, manifest: Path, base_url: str,
            echo: Callable[[str], None] = _quiet_echo, kind: str = "") -> BotSummary | None:
    """Get `n` completed participants: bots over HTTP, or real ones with `wait`."""
    from analysis.bots import MUST_FAIL, load_clips, run_bots

    if s.wait:
        wait_for_participants(s.database_url, slug, s.n, f"{base_url}/s/{slug}", echo)
        return None
    # The first bot also sends the steps the server must refuse, so every loop checks that
    # a changed replay, an early answer and a wrong token are refused with nothing stored.
    from study.participant.credentials import issue_for

    summary = run_bots(base_url, slug, s.n, load_clips(manifest),
                     load_utilities(s.truth or TABLE2_PATH), seed=s.seed, progress=False,
                     database_url=s.database_url, concurrency=s.concurrency,
                     must_fail=tuple(MUST_FAIL), must_fail_participants=1,
                     bot_credential=issue_for(s.database_url, slug, "propcomm loop"))
    echo(f"  {summary.message()}")
    return summary


def analyse_elements(s: LoopSettings, folder: Path,
                     echo: Callable[[str], None] = _quiet_echo) -> Path:
    """Write the element study's confusion table and heatmap into `folder`; return the table."""
    from analysis.cli import run_elements
    from analysis.elements import study_element_answers

    answers = study_element_answers(s.database_url, s.elements_slug)
    for line in run_elements(answers.frame, folder, answers.settings.policy, n_boot=s.n_boot,
                             seed=s.seed):
        echo(f"  {line}")
    return folder / "element_confusion.csv"


def fit_model(s: LoopSettings, folder: Path, baseline: Path,
              echo: Callable[[str], None] = _quiet_echo) -> Path:
    """Fit the recognition model on the element study's answers; return the model file.

    The study's declared exclusion policy is applied first; `baseline` is the utility
    table of the softmax-of-utilities baseline the cross-validation compares against.
    """
    from analysis.elements import study_element_answers
    from analysis.inputs import InputError
    from analysis.quality import screen
    from analysis.recognition_model import fit_recognition_model, write_model

    try:
        answers = study_element_answers(s.database_url, s.elements_slug)
        screening = screen(answers.frame, answers.settings.policy, "chosen")
        if screening.kept.empty:
            raise LoopError(f"no element-recognition answers of {s.elements_slug!r} are left "
                            "after the exclusion policy")
        result = fit_recognition_model(screening.kept, None,
                                       utilities=load_utilities(baseline),
                                       seed=s.seed, source=f"study {s.elements_slug}")
    except InputError as exc:
        raise LoopError(f"cannot fit the recognition model: {exc}") from exc
    for line in [*screening.lines(), *result.notes, *result.cv.lines()]:
        echo(f"  {line}")
    path = write_model(result, folder)
    if result.model.simulated:
        echo(f"  {path.name} comes from SIMULATED participants (its provenance says so)")
    return path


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
    table from simulated answers is otherwise refused, so a loop run on bots never
    replaces the planner's table without saying so.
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
        self.fitted_model: Path | None = None

    def _begin(self) -> None:
        """Announce the next stage."""
        self._stage += 1
        stages = self.s.stages
        self.echo(f"[{self._stage}/{len(stages)}] {stages[self._stage - 1]}")

    def _done(self, **paths: Path) -> None:
        """Record the finished stage and its outputs, and save the record."""
        self.record.stages_done.append(self.s.stages[self._stage - 1])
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
        create_study(s, "rating", s.rating_slug, rating_manifest, adaptive=s.adaptive)
        if s.adaptive:
            self.echo("  adaptive: each participant rates the clips whose ratings most help "
                      "the plans, given the answers so far")
        self._done()
        bots: dict[str, BotSummary] = {}
        with serve_study(s.database_url, s.host, s.port, bots_only=s.simulated) as base_url:
            self.echo(f"  study platform at {base_url}")
            self._begin()
            self._collected(bots, s.rating_slug, collect(s, s.rating_slug, rating_manifest,
                                                         base_url, self.echo))
            if s.element_study:
                self.element_study(rating_manifest, base_url, bots)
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
        model = self.fitted_model or s.model
        return LoopResult(plans_before, plans_after, rating_manifest, recognition_manifest,
                          Path(self.previous), updated, changes, report, bots,
                          recognition_model=Path(model) if model else None)

    def _collected(self, bots: dict[str, BotSummary], slug: str,
                   summary: BotSummary | None) -> None:
        """Record a stage's answers."""
        if summary is not None:
            bots[slug] = summary
            self.record.answers[slug] = summary.answers
        self._done()

    def element_study(self, rating_manifest: Path, base_url: str,
                      bots: dict[str, BotSummary]) -> Path:
        """Run the element-recognition study over the rating clips and fit the model."""
        from study.trial_types.element_recognition import KIND as ELEMENT_KIND

        s = self.s
        self._begin()
        create_study(s, ELEMENT_KIND, s.elements_slug, rating_manifest)
        self._done()
        self._begin()
        self._collected(bots, s.elements_slug, collect(s, s.elements_slug, rating_manifest,
                                                       base_url, self.echo, ELEMENT_KIND))
        self._begin()
        confusion = analyse_elements(s, self.out / "analysis" / "elements", self.echo)
        model = fit_model(s, self.out / "analysis" / "recognition_model", Path(self.previous),
                          self.echo)
        self.fitted_model = model
        self.record.recognition_model = str(model)
        self._done(recognition_model=model, element_confusion=confusion)
        return model

    def recognition_model(self) -> RecognitionModel | None:
        """Return the model the replan uses: the fitted one, else --model, else none."""
        from planner.recognition import load_recognition_model

        path = self.fitted_model or self.s.model
        if path is None:
            return None
        self.record.recognition_model = str(path)
        return load_recognition_model(path)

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
        model = self.recognition_model()
        plans_after = make_plans(s, updated, s.objective, model)
        changes = replan(s, Path(self.previous), updated)
        self.record.objective = s.objective
        if s.objective == "recognition":
            differ = objective_changes(make_plans(s, updated), plans_after)
            self.record.objective_changes = len(differ)
            self.echo(f"  planned for recognition with {self.record.recognition_model}: "
                      f"{len(differ)} plan(s) differ from the utility objective's"
                      + "".join(f"\n    {u.property} at ratio {u.time_ratio:g}: "
                                f"{_keys_text(u)} -> {_keys_text(r)}" for u, r in differ))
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
