"""Trial types, each one folder, declared once as jsPsych plugins declare parameters and data.

A folder `study/trial_types/<name>/` holds everything the platform needs to run, store,
export and simulate one kind of trial: its declaration (`TRIAL_TYPE`, a `TrialType`),
its design and catch rule, its answer Struct (`Answer`), its storage, its page template
(`template.html`) and script (`script.js`), and how the bots answer it. The service,
API, export, studies, pages and bots look the type up by the study's kind and never
branch on it. Types are found by `discover`: the built-in folders here, then the
packages named by the `propcomm.trial_types` entry points and by PROPCOMM_TRIAL_TYPES
(comma-separated), so a new type is one folder and nothing else.
"""

from __future__ import annotations

import importlib
import os
import pkgutil
import random
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Protocol, TypeAlias

import jinja2
from flask import Blueprint, abort, send_from_directory
from flask.typing import ResponseReturnValue
from msgspec import UNSET, Meta, Struct, UnsetType

from study.design import Clip, Trial
from study.errors import InvalidAnswer

if TYPE_CHECKING:
    import numpy as np

    from study.models import Response, Study
    from study.snapshot import StudySnapshot

    #: A study as the request path holds it: the ORM row or its per-process snapshot.
    StudyView: TypeAlias = Study | StudySnapshot

__all__ = [
    "ANSWER_COLUMNS", "FAMILIARISATION", "KINDS", "TRIAL_TYPES", "Column", "InvalidAnswer",
    "TrialAnswer", "TrialType", "answer_columns", "answer_text", "blueprint", "discover",
    "is_familiarisation", "register", "trial_type",
]

#: The Response columns that hold an answer; a type's `stored()` fills its own, the rest
#: are stored empty (`answer_columns`).
ANSWER_COLUMNS = ("rating", "chosen", "plausible")
#: The manifest kind of clips shown before the first trial, whatever the study's type.
FAMILIARISATION = "familiarisation"
#: The environment variable naming extra packages of trial-type folders.
EXTRA_PACKAGES = "PROPCOMM_TRIAL_TYPES"


class TrialAnswer(Struct, forbid_unknown_fields=True, kw_only=True):
    """The trial metrics every answer body may carry; each type's `Answer` adds its fields."""

    watched_fraction: Annotated[float, Meta(ge=0, le=1)] | UnsetType = UNSET
    rt_ms: Annotated[int, Meta(ge=0, le=86_400_000)] | UnsetType = UNSET
    replays: Annotated[int, Meta(ge=0, le=1000)] | UnsetType = UNSET
    playback_errors: Annotated[int, Meta(ge=0, le=1000)] | UnsetType = UNSET


@dataclass(frozen=True)
class Column:
    """One exported column of a trial type's answer file, with its codebook entry."""

    name: str
    type: str
    description: str


class Simulated(Protocol):
    """What a simulated participant brings to a trial type's `simulate` (analysis.bots.Bot)."""

    #: The true utility table (planner.utilities.UtilityTable) the answers follow.
    utilities: Any
    #: The participant's own lenient/strict offset on rating scales.
    offset: float
    #: Response models by study kind; a type uses its default model when none is given.
    models: Mapping[str, Any]
    #: Clip ids that had no true utility (the bots report them).
    unknown: list[str]


class TrialType:
    """What one kind of trial declares; each folder subclasses it and sets `TRIAL_TYPE`."""

    #: The study kind this type runs (the `kind` of its studies and trials).
    name: ClassVar[str]
    #: Where the type comes in lists of kinds and export files (lowest first).
    order: ClassVar[int] = 100
    #: The export file of its answers, without ".csv" (e.g. "ratings").
    export_name: ClassVar[str]
    #: The answer body's fields: a Struct derived from TrialAnswer, named `Answer`.
    answer: ClassVar[type[TrialAnswer]]
    #: The leading columns of the export file (after "participant", before the trial ones).
    columns: ClassVar[tuple[Column, ...]]
    #: The clip field whose value is constant within a block of trials.
    block: ClassVar[str]
    #: Whether studies of this type may also ask for every plausible property.
    asks_plausible: ClassVar[bool] = False
    #: Whether studies of this type may offer the catalogue's property groups as answers.
    offers_groups: ClassVar[bool] = False
    #: Common trial columns this type's export puts right after "participant".
    leading_trial_columns: ClassVar[tuple[str, ...]] = ()
    #: The folder the type was found in (set by `discover`): template.html, script.js.
    folder: Path
    #: The folder's design module: `rows`, `trials`, `balance_unit`, `catch` and, for a
    #: type with a render set, `render_set`, each taking the method's arguments.
    design_module: ModuleType
    #: The folder's bots module: `simulate(kind, ...)`, `instructed`, `changed_answer` and
    #: `invalid_answer`, each taking the method's arguments (`simulate` the kind first).
    bots_module: ModuleType

    @property
    def template(self) -> str:
        """Return the Jinja name of the macros `instructions(study, lab=False)`, `answer(...)`."""
        return f"{_TEMPLATE_PREFIX}{self.name}/template.html"

    # --- design ----------------------------------------------------------------------

    def rows(self, clips: Sequence[Clip]) -> int:
        """Return the number of design rows over these clips."""
        return self.design_module.rows(clips)

    def trials(self, clips: Sequence[Clip], row: int, catch_trials: int = 0, key: str = ""
               ) -> list[Trial]:
        """Return one design row's ordered trials in a study keyed by `key`."""
        return self.design_module.trials(clips, row, catch_trials, key)

    def balance_unit(self, clips: Sequence[Clip]) -> int:
        """Return the arrival count whose multiples put every block and clip at mean 0.5."""
        return self.design_module.balance_unit(clips)

    def catch(self, rng: random.Random, clip: Clip) -> tuple[str, str]:
        """Pick a catch trial's instructed answer and its instruction in plain words."""
        return self.design_module.catch(rng, clip)

    def render_set(self, ratios: Sequence[float] | None, utilities: str | None) -> list[Any]:
        """Return the clip jobs (sim.clips) the type's render set would produce."""
        make = getattr(self.design_module, "render_set", None)
        if make is None:
            raise ValueError(f"{self.name} studies have no render set of their own")
        return make(ratios, utilities)

    # --- clips, page and answers -------------------------------------------------------

    def shows(self, clip: Any) -> bool:
        """Tell whether a manifest clip record is one of this type's trial clips."""
        return bool(clip.kind == self.name)

    def check_clips(self, clips: list[Clip], source: str) -> None:
        """Refuse a clip set this type cannot run (raise ValueError naming the problem)."""

    def page_fields(self, study: StudyView, trial: Trial) -> dict[str, Any]:
        """Return what the page receives for a trial beyond the common fields."""
        raise NotImplementedError

    def check_answer(self, study: StudyView, body: dict[str, Any]) -> None:
        """Check an answer's values against the study (raise InvalidAnswer naming the field)."""

    def study_answer_schema(self, study: StudyView, schema: dict[str, Any]) -> dict[str, Any]:
        """Return the answer's JSON Schema narrowed to what `study` accepts."""
        return schema

    def stored(self, body: dict[str, Any]) -> dict[str, Any]:
        """Return the answer columns (of ANSWER_COLUMNS) this type fills from a body."""
        raise NotImplementedError

    def same_answer(self, stored: Response, body: dict[str, Any]) -> bool:
        """Tell whether a replayed body carries the answer already stored."""
        raise NotImplementedError

    def export_row(self, response: Response) -> dict[str, Any]:
        """Return the type's own export columns of one stored answer."""
        raise NotImplementedError

    def answer_text(self, response: Response) -> str:
        """Return a stored answer as a person reads it (dashboard tables)."""
        raise NotImplementedError

    def answer_schema(self) -> dict[str, Any]:
        """Return the JSON Schema of an answer body, as the OpenAPI document declares it."""
        from study.schemas import answer_component

        return answer_component(self.name)

    # --- simulated participants ----------------------------------------------------------

    def simulate(self, person: Simulated, trial: Mapping[str, Any], clip_id: str,
                 clip: Mapping[str, Any], rng: np.random.Generator) -> dict[str, Any]:
        """Return the answer fields a simulated participant gives to one ordinary trial."""
        return self.bots_module.simulate(self.name, person, trial, clip_id, clip, rng)

    def instructed(self, trial: Mapping[str, Any]) -> dict[str, Any] | None:
        """Return the answer fields a catch trial instructs, or None for an ordinary trial."""
        return self.bots_module.instructed(trial)

    def changed_answer(self, body: Mapping[str, Any], trial: Mapping[str, Any]
                       ) -> dict[str, Any]:
        """Return a body for the same trial whose answer differs (a replay that must fail)."""
        return self.bots_module.changed_answer(body, trial)

    def invalid_answer(self, trial: Mapping[str, Any]) -> tuple[dict[str, Any], str]:
        """Return answer fields the server must refuse (422), and the field it must name."""
        return self.bots_module.invalid_answer(trial)


TRIAL_TYPES: dict[str, TrialType] = {}


def is_familiarisation(clip: Any) -> bool:
    """Tell whether a manifest clip record is a familiarisation clip."""
    return bool(clip.kind == FAMILIARISATION)


def register(kind: TrialType, folder: Path) -> TrialType:
    """Add a trial type found in `folder` to the registry, refusing a half declaration."""
    missing = [name for name in ("name", "export_name", "answer", "columns", "block")
               if not hasattr(kind, name)]
    if missing:
        raise ValueError(f"trial type in {folder} declares no {', '.join(missing)}")
    if not issubclass(kind.answer, TrialAnswer):
        raise ValueError(f"trial type {kind.name!r}: its Answer must derive from TrialAnswer")
    if kind.name in TRIAL_TYPES and TRIAL_TYPES[kind.name] is not kind:
        raise ValueError(f"two trial types are named {kind.name!r} ({folder} and "
                         f"{TRIAL_TYPES[kind.name].folder})")
    kind.folder = folder
    TRIAL_TYPES[kind.name] = kind
    ordered = sorted(TRIAL_TYPES.values(), key=lambda t: (t.order, t.name))
    TRIAL_TYPES.clear()
    TRIAL_TYPES.update((t.name, t) for t in ordered)
    return kind


def discover(package: str) -> list[TrialType]:
    """Register the trial type of every folder (sub-package with `TRIAL_TYPE`) of a package."""
    found = []
    parent = importlib.import_module(package)
    for info in pkgutil.iter_modules(parent.__path__):
        if not info.ispkg:
            continue
        module = importlib.import_module(f"{package}.{info.name}")
        declared = getattr(module, "TRIAL_TYPE", None)
        if not isinstance(declared, TrialType):
            raise ValueError(f"{module.__name__}: a trial-type folder must set TRIAL_TYPE "
                             "to an instance of study.trial_types.TrialType")
        found.append(register(declared, Path(module.__file__ or "").parent))
    return found


def _extra_packages() -> list[str]:
    """Return the packages of trial types installed beside the built-in ones."""
    named = [p.strip() for p in os.environ.get(EXTRA_PACKAGES, "").split(",") if p.strip()]
    return [*(ep.value for ep in entry_points(group="propcomm.trial_types")), *named]


def trial_type(name: str) -> TrialType:
    """Return the trial type of a study kind, naming the valid kinds on a miss."""
    found = TRIAL_TYPES.get(name)
    if found is None:
        raise ValueError(f"unknown study kind {name!r}; valid kinds: {', '.join(TRIAL_TYPES)}")
    return found


def answer_columns(kind: str, body: dict[str, Any]) -> dict[str, Any]:
    """Return every answer column of a stored answer: the type's own, the others empty."""
    own = trial_type(kind).stored(body)
    stray = set(own) - set(ANSWER_COLUMNS)
    if stray:
        raise ValueError(f"trial type {kind!r} stores {sorted(stray)}, not answer columns "
                         f"({', '.join(ANSWER_COLUMNS)})")
    return {**dict.fromkeys(ANSWER_COLUMNS), **own}


def answer_text(response: Response) -> str:
    """Return a stored answer as a person reads it, whatever its type (dashboard tables)."""
    return trial_type(response.kind).answer_text(response)


# --- pages: each type's template and script, served from its folder ---------------------

_TEMPLATE_PREFIX = "trial-types/"


class _FolderTemplates(jinja2.BaseLoader):
    """Find "trial-types/<kind>/<file>" in the folder of the trial type named <kind>."""

    def get_source(self, environment: jinja2.Environment, template: str
                   ) -> tuple[str, str | None, Callable[[], bool] | None]:
        if not template.startswith(_TEMPLATE_PREFIX):
            raise jinja2.TemplateNotFound(template)
        kind, _, name = template[len(_TEMPLATE_PREFIX):].partition("/")
        found = TRIAL_TYPES.get(kind)
        if found is None or "/" in name:
            raise jinja2.TemplateNotFound(template)
        return jinja2.FileSystemLoader(found.folder).get_source(environment, name)

    def list_templates(self) -> list[str]:
        return [f"{_TEMPLATE_PREFIX}{kind}/template.html" for kind in TRIAL_TYPES]


class _TrialTypes(Blueprint):
    """The blueprint of the trial types' templates (a loader over their folders) and scripts."""

    @property
    def jinja_loader(self) -> jinja2.BaseLoader:  # type: ignore[override]
        """Return the loader of the trial types' templates."""
        return _FolderTemplates()


blueprint = _TrialTypes("trial_types", __name__)


@blueprint.get("/trial-types/<kind>/script.js")
def script(kind: str) -> ResponseReturnValue:
    """Serve a trial type's browser renderer from its folder."""
    found = TRIAL_TYPES.get(kind)
    if found is None:
        abort(404)
    return send_from_directory(found.folder, "script.js", mimetype="text/javascript")


discover(__name__)
for _package in _extra_packages():
    discover(_package)

#: The study kinds, in the export's file order.
KINDS: tuple[str, ...] = tuple(TRIAL_TYPES)
