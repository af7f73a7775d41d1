"""Creating, listing, opening and closing studies (shared by the CLI and the dashboard)."""

from __future__ import annotations

import difflib
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from sqlalchemy import select
from sqlalchemy.orm import Session

from sim.manifest import Manifest
from study.defaults import (
    CONSENT_FIELD_HELP,
    default_texts,
    fill_consent,
    looks_japanese,
    unfilled_blanks,
)
from study.design import PROPERTIES
from study.languages import DEFAULT_LANGUAGE, LANGUAGE_NAMES, LANGUAGES
from study.manifest import clip_record, load_manifest
from study.models import Study, StudyMember, User, new_stimulus_key
from study.trial_types import KINDS, TrialType, is_familiarisation, trial_type

SLUG = re.compile(r"^[a-z0-9][a-z0-9-]{1,63}$")
MAX_PROMPTS = 10  # the post-study schema accepts at most ten answers
MAX_PROMPT_CHARS = 500
MAX_CATCH_TRIALS = 20

#: The exclusion policy a study gets when it declares none; the study stores it and the
#: analysis applies the stored policy, not its own defaults. An answer is
#: excluded below min_watched_fraction, above max_playback_errors or below min_rt_ms; a
#: participant who failed a catch trial (catch_trials) or gave one answer to every
#: ordinary trial (identical_answers). None switches a rule off.
EXCLUSION_DEFAULTS: dict[str, Any] = {
    "min_watched_fraction": 0.95,
    "max_playback_errors": 0,
    "min_rt_ms": 200,
    "catch_trials": True,
    "identical_answers": True,
}
# What each rule accepts: (JSON type name, check of the value, wording of the check).
_POLICY_RULES: dict[str, tuple[str, Any, str]] = {
    "min_watched_fraction": (
        "number", lambda v: _is_number(v) and 0 <= v <= 1, "a number from 0 to 1"
    ),
    "max_playback_errors": (
        "integer", lambda v: _is_int(v) and v >= 0, "a non-negative integer"
    ),
    "min_rt_ms": ("integer", lambda v: _is_int(v) and v >= 0, "a non-negative integer"),
    "catch_trials": ("boolean", lambda v: isinstance(v, bool), "true or false"),
    "identical_answers": ("boolean", lambda v: isinstance(v, bool), "true or false"),
}


def _is_number(value: Any) -> bool:
    """Tell a JSON number (never a boolean)."""
    return isinstance(value, int | float) and not isinstance(value, bool)


def _is_int(value: Any) -> bool:
    """Tell a JSON integer (never a boolean)."""
    return isinstance(value, int) and not isinstance(value, bool)


class StudyError(ValueError):
    """Study settings that cannot be used, with the setting named."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


@dataclass(frozen=True)
class StudySettings:
    """What an experimenter chooses when creating a study."""

    kind: str
    slug: str
    manifest: str
    title: str | None = None
    planned_n: int | None = None
    lease_minutes: int = 60
    plausible: bool = False
    completion_url: str | None = None
    consent_text: str | None = None
    properties: tuple[str, ...] = ()
    post_prompts: tuple[str, ...] = ()
    exclusion_policy: dict[str, Any] | None = None
    catch_trials: int = 0
    #: Offer the catalogue's property groups (e.g. "hot or cold") as answers (recognition).
    offer_groups: bool = False
    #: The language of the platform's text on participant pages (study.languages).
    language: str = DEFAULT_LANGUAGE
    #: The semi-structured interview questions of lab sessions, asked in this order.
    interview_questions: tuple[str, ...] = ()
    #: The owner's email; None: the only experimenter (several: required; none: the
    #: first account created claims the study).
    owner: str | None = None
    #: What fills the consent's blanks ({researcher}, ...: CONSENT_FIELDS).
    consent_details: dict[str, str] | None = None
    #: Refuse a consent text with a blank left unfilled (the CLI and the dashboard do).
    require_filled_consent: bool = False
    #: Give each participant the clips whose ratings most help the plans (planner.adaptive).
    adaptive: bool = False
    #: An adaptive study's clips per participant (None: a third of the clip set).
    clips_per_participant: int | None = None


def check_exclusion_policy(policy: Any, source: str = "exclusion_policy") -> dict[str, Any]:
    """Return the full policy (defaults for keys not given); refuse unknown keys and bad values."""
    if policy is None:
        return dict(EXCLUSION_DEFAULTS)
    if not isinstance(policy, dict):
        raise StudyError("exclusion_policy", f"{source}: must be a JSON object of rules")
    for key, value in policy.items():
        if key not in _POLICY_RULES:
            close = difflib.get_close_matches(str(key), _POLICY_RULES, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise StudyError(
                "exclusion_policy",
                f"{source}: {key!r} is not a rule ({', '.join(_POLICY_RULES)}){hint}",
            )
        _type, valid, wording = _POLICY_RULES[key]
        if value is not None and not valid(value):
            raise StudyError(
                "exclusion_policy",
                f"{source}: {key} must be {wording} or null (off), not {value!r}",
            )
    return {**EXCLUSION_DEFAULTS, **policy}


def exclusion_policy_from_file(path: str | None) -> dict[str, Any] | None:
    """Read an exclusion policy JSON file, if one is given (checked at study creation)."""
    if not path:
        return None
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise StudyError("exclusion_policy", f"{path}: not readable JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise StudyError("exclusion_policy", f"{path}: must be a JSON object of rules")
    return data


def exclusion_policy_of(study: Study) -> dict[str, Any]:
    """Return a study's declared exclusion policy, the defaults filling the rules it omits."""
    return {**EXCLUSION_DEFAULTS, **(study.exclusion_policy or {})}


def _trial_count(kind: TrialType, clips: list[dict[str, Any]], catch_trials: int) -> int:
    """Return how many trials a participant answers, catch trials included."""
    try:
        return len(kind.trials(clips, 0, catch_trials))
    except ValueError as exc:  # the design names how many catch trials fit
        raise StudyError("catch_trials", str(exc)) from exc


def _adaptive(s: StudySettings, kind: TrialType,
              clips: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Return an adaptive study's settings ({"clips_per_participant": K}), checked, or None."""
    if not s.adaptive:
        if s.clips_per_participant is not None:
            raise StudyError("clips_per_participant", "applies to adaptive studies only "
                                                      "(add --adaptive)")
        return None
    from planner.adaptive import check_adaptive, resolve_k

    if not getattr(kind, "adaptive", False):
        able = [k for k in KINDS if getattr(trial_type(k), "adaptive", False)]
        raise StudyError("adaptive", f"applies to {', '.join(able)} studies only, "
                                     f"not a {s.kind} study")
    try:
        check_adaptive(s.kind, clips, None)
    except ValueError as exc:  # a clip the planner does not offer, or too few clips
        raise StudyError("clips", str(exc)) from exc
    try:
        k = resolve_k(len(clips), s.clips_per_participant)
    except ValueError as exc:
        raise StudyError("clips_per_participant", str(exc)) from exc
    return {"clips_per_participant": k}


def _adaptive_trial_count(kind: TrialType, clips: list[dict[str, Any]], k: int,
                          catch_trials: int) -> int:
    """Return how many trials an adaptive participant answers: K clips plus catch trials."""
    chosen = [str(c["id"]) for c in clips[:k]]
    try:
        return len(kind.design_module.trials(clips, 0, catch_trials, chosen=chosen))
    except ValueError as exc:
        raise StudyError("catch_trials", f"{exc} (each participant rates {k} clips)") from exc


def _hint(name: str, valid: Sequence[str]) -> str:
    """Return "; did you mean 'x'?" for the closest valid name, or nothing."""
    close = difflib.get_close_matches(name, valid, n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


def _check_fields(session: Session, s: StudySettings) -> None:
    """Raise StudyError naming the first setting that is unknown, taken or out of range."""
    if s.kind not in KINDS:
        raise StudyError("kind", f"{s.kind!r} is not a study kind ({', '.join(KINDS)})"
                                 f"{_hint(s.kind, KINDS)}")
    if not SLUG.match(s.slug):
        raise StudyError("slug", f"{s.slug!r} must be 2-64 of a-z, 0-9 and '-'")
    if session.scalars(select(Study).where(Study.slug == s.slug)).first() is not None:
        raise StudyError("slug", f"a study {s.slug!r} already exists")
    if s.planned_n is not None and s.planned_n < 1:
        raise StudyError("planned_n", "must be a positive number of participants")
    if not 1 <= s.lease_minutes <= 24 * 60:
        raise StudyError("lease_minutes", "must be between 1 and 1440 minutes")
    if s.completion_url and urlsplit(s.completion_url).scheme not in ("http", "https"):
        raise StudyError("completion_url", "must be an http(s) URL")
    for prop in s.properties:
        if prop not in PROPERTIES:
            raise StudyError("properties", f"{prop!r} is not a property{_hint(prop, PROPERTIES)}")
    if not 0 <= s.catch_trials <= MAX_CATCH_TRIALS:
        raise StudyError(
            "catch_trials", f"must be from 0 to {MAX_CATCH_TRIALS}, not {s.catch_trials}"
        )


def _post_prompts(s: StudySettings) -> list[str]:
    """Return the post-study prompts (the defaults when none is given), checked for size."""
    prompts = [p.strip() for p in s.post_prompts if p.strip()] or list(
        default_texts(s.language)["closing_questions"]
    )
    if len(prompts) > MAX_PROMPTS:
        raise StudyError(
            "post_prompts", f"at most {MAX_PROMPTS} post-study prompts, not {len(prompts)}"
        )
    if any(len(p) > MAX_PROMPT_CHARS for p in prompts):
        raise StudyError("post_prompts", f"a prompt may have at most {MAX_PROMPT_CHARS} characters")
    return prompts


def _study_clips(s: StudySettings, kind: TrialType) -> tuple[Manifest, list[dict[str, Any]]]:
    """Return the manifest and the records of the clips this study shows, checked."""
    try:
        manifest = load_manifest(s.manifest)
    except ValueError as exc:
        raise StudyError("clips", str(exc)) from exc
    clips = [
        clip_record(c) for c in manifest.clips
        if kind.shows(c) and (not s.properties or c.property in s.properties)
    ]
    if not clips:
        raise StudyError("clips", f"{manifest.path}: no {s.kind} clips to show")
    try:
        kind.check_clips(clips, str(manifest.path))
    except ValueError as exc:
        raise StudyError("clips", str(exc)) from exc
    return manifest, clips


def validate_settings(session: Session, s: StudySettings) -> dict[str, Any]:
    """Check the settings and the manifest; return the column values of the new study."""
    _check_fields(session, s)
    policy = check_exclusion_policy(s.exclusion_policy)
    prompts = _post_prompts(s)
    kind = trial_type(s.kind)
    manifest, clips = _study_clips(s, kind)
    adaptive = _adaptive(s, kind, clips)
    trial_count = (_trial_count(kind, clips, s.catch_trials) if adaptive is None else
                   _adaptive_trial_count(kind, clips, adaptive["clips_per_participant"],
                                         s.catch_trials))
    rows = kind.rows(clips)
    return {
        "offer_groups": _offered_groups(kind, s.offer_groups),
        "slug": s.slug,
        "kind": s.kind,
        "title": s.title or _default_title(s),
        "state": "open",
        "manifest_path": str(manifest.path),
        "clips": clips,
        "familiarisation": [clip_record(c) for c in manifest.clips if is_familiarisation(c)],
        "rows": rows,
        "trial_count": trial_count,
        "adaptive": adaptive,
        "planned_n": s.planned_n,
        "lease_minutes": s.lease_minutes,
        "plausible": s.plausible and kind.asks_plausible,
        "completion_url": s.completion_url or None,
        "consent_text": _consent(s),
        "post_prompts": prompts,
        "stimulus_key": new_stimulus_key(),
        "exclusion_policy": policy,
        "catch_trials": s.catch_trials,
        "language": _language(s),
        "interview_questions": _interview_questions(s),
        "owner_id": _owner_id(session, s.owner),
    }


def _default_title(s: StudySettings) -> str:
    """Return the default title in the study's language."""
    texts = default_texts(s.language)
    kind = texts["kinds"].get(s.kind, s.kind)
    return str(texts["title"]).replace("{kind}", kind).replace("{slug}", s.slug)


def _consent(s: StudySettings) -> str:
    """Return the consent text (the language's default when none is given), blanks filled."""
    text = fill_consent((s.consent_text or default_texts(s.language)["consent"]).strip(),
                        dict(s.consent_details or {}))
    missing = unfilled_blanks(text)
    if missing and s.require_filled_consent:
        wanted = "; ".join(f"--{name} ({CONSENT_FIELD_HELP[name]})" for name in missing)
        raise StudyError(
            "consent_text",
            f"the consent text leaves {', '.join('{' + m + '}' for m in missing)} unfilled: "
            f"give {wanted} (in the dashboard, the fields of those names), or write the "
            "whole text yourself (--consent-file FILE); --draft-consent allows blanks in a pilot",
        )
    return text


def find_user(session: Session, email: str) -> User:
    """Return the experimenter with this email, with a did-you-mean on a miss."""
    email = email.strip().lower()
    user = session.scalars(select(User).where(User.email == email)).first()
    if user is None:
        known = list(session.scalars(select(User.email)))
        raise StudyError(
            "owner", f"no experimenter {email!r}{_hint(email, known)}; create the account "
            "first (propcomm user create EMAIL)"
        )
    return user


def _owner_id(session: Session, owner: str | None) -> int | None:
    """Return the owner's id: the named one, else the only experimenter (or none yet)."""
    if owner:
        return find_user(session, owner).id
    users = list(session.scalars(select(User).order_by(User.id).limit(2)))
    if len(users) > 1:
        raise StudyError(
            "owner", "there are several experimenter accounts: name the study's owner "
            "(--owner EMAIL; `propcomm study share` adds others)"
        )
    return users[0].id if users else None


def text_warnings(s: StudySettings) -> list[str]:
    """Warn about each participant-facing text whose script is not the study's language."""
    # Interview questions are left out: only the experimenter's console shows them.
    custom = [("title", "has", [s.title or ""]), ("consent text", "has", [s.consent_text or ""]),
              ("closing questions", "have", list(s.post_prompts))]
    name = LANGUAGE_NAMES.get(s.language, s.language)
    out = []
    for what, verb, texts in custom:
        texts = [t for t in texts if t.strip()]
        if not texts:
            continue
        japanese = any(looks_japanese(t) for t in texts)
        if (s.language == "ja") != japanese:
            seen = "Japanese characters" if japanese else "no Japanese characters"
            out.append(f"the {what} {verb} {seen}, but the study's language is {name} "
                       f"({s.language}): participants see it as written")
    return out


def share_study(session: Session, slug: str, email: str) -> str:
    """Let another experimenter see and run a study; return what was done."""
    study = find_study(session, slug)
    user = find_user(session, email)
    if study.owner_id is None:
        study.owner_id = user.id
        return f"{user.email} now owns {slug!r} (it had no owner)"
    if study.owner_id == user.id:
        return f"{user.email} already owns {slug!r}"
    if session.get(StudyMember, (study.id, user.id)) is not None:
        return f"{user.email} is already a member of {slug!r}"
    session.add(StudyMember(study_id=study.id, user_id=user.id))
    session.flush()
    return f"{user.email} may now see and run {slug!r}"


def _language(s: StudySettings) -> str:
    """Return the study's language, refusing one without a shipped catalogue."""
    if s.language not in LANGUAGES:
        raise StudyError(
            "language", f"no catalogue for language {s.language!r}{_hint(s.language, LANGUAGES)}"
            f" (shipped: {', '.join(LANGUAGES)})"
        )
    return s.language


def _interview_questions(s: StudySettings) -> list[str]:
    """Return the interview questions, blank ones dropped, checked for number and size."""
    questions = [q.strip() for q in s.interview_questions if q.strip()]
    if len(questions) > MAX_PROMPTS:
        raise StudyError("interview_questions",
                         f"at most {MAX_PROMPTS} interview questions, not {len(questions)}")
    if any(len(q) > MAX_PROMPT_CHARS for q in questions):
        raise StudyError("interview_questions",
                         f"a question may have at most {MAX_PROMPT_CHARS} characters")
    return questions


def _offered_groups(kind: TrialType, offer: bool) -> dict[str, list[str]] | None:
    """Return the catalogue's groups a study offers as answers (None when it offers none)."""
    if not offer:
        return None
    if not getattr(kind, "offers_groups", False):
        able = [k for k in KINDS if getattr(trial_type(k), "offers_groups", False)]
        raise StudyError(
            "offer_groups", f"a {kind.name} study cannot offer property groups as answers "
            f"(only {', '.join(able)} studies can)"
        )
    from study.trial_types.recognition import catalogue_groups

    try:
        groups = catalogue_groups()
    except ValueError as exc:  # the catalogue's own error names the file and the group
        raise StudyError("offer_groups", str(exc)) from exc
    if not groups:
        raise StudyError(
            "offer_groups", "the planner catalogue declares no property groups (\"groups\")"
        )
    # A snapshot: the study keeps offering the groups it started with if the catalogue
    # changes later.
    return groups


def create_study(session: Session, settings: StudySettings) -> Study:
    """Create a study; nothing is stored when a setting is invalid."""
    study = Study(**validate_settings(session, settings))
    session.add(study)
    session.flush()
    return study


def find_study(session: Session, slug: str) -> Study:
    """Return a study by slug, with a did-you-mean on a miss."""
    study = session.scalars(select(Study).where(Study.slug == slug)).first()
    if study is None:
        slugs = list(session.scalars(select(Study.slug)))
        close = difflib.get_close_matches(slug, slugs, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise StudyError("slug", f"no study {slug!r}{hint}")
    return study


def set_state(session: Session, slug: str, state: str) -> Study:
    """Open or close a study."""
    study = find_study(session, slug)
    study.state = state
    return study


def planned_n_warning(study: Study) -> str | None:
    """Warn when the planned N does not fill every design row equally."""
    if study.planned_n and study.planned_n % study.rows:
        return (
            f"The planned N ({study.planned_n}) is not a multiple of the design's "
            f"{study.rows} rows, so the order design will not be fully balanced."
        )
    return None


def consent_from_file(path: str | None) -> str | None:
    """Read consent text from a file, if one is given."""
    return Path(path).read_text(encoding="utf-8") if path else None
