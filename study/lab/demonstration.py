"""What a lab console shows of a trial: its plan's key elements, stages and motion."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from study.design import Trial
from study.models import Study
from study.snapshot import snapshot_of

# Each manifest's clip records by path and modification time: the console polls often.
_manifest_clips: dict[tuple[str, int], dict[str, dict[str, Any]]] = {}


@dataclass(frozen=True)
class PlanStep:
    """One row of a demonstration's plan as the console lists it."""

    element: str
    stage: str
    repetitions: int | None
    duration_s: float | None
    subgoals: str


@dataclass(frozen=True)
class Demonstration:
    """What the console shows the experimenter about one trial's demonstration."""

    index: int
    clip_id: str
    kind: str
    property: str
    time_ratio: float | None
    element: str | None
    repetitions: int | None
    duration_s: float | None
    plan_duration_s: float | None
    time_limit_s: float | None
    utility: float | None
    steps: tuple[PlanStep, ...]
    catch_instruction: str | None
    source: str
    #: The play_motion2 motion `propcomm export motion` writes for it (what the robot plays).
    motion_name: str | None = None


def motion_name(trial: Trial) -> str | None:
    """Return the play_motion2 motion name `propcomm export motion` gives a trial's motion."""
    # The same rule as sim.export_motion.motion_key (a test checks they agree); sim itself
    # is not imported here, since the study server never needs the simulator.
    def key(text: str) -> str:
        return "propcomm_" + "_".join("".join(c if c.isalnum() else " " for c in text.lower())
                                      .split())

    if trial.time_ratio is not None:
        return key(f"{trial.property} ratio {trial.time_ratio:g}")
    if trial.element:
        return key(f"{trial.element} r{trial.repetitions or 1}")
    return None


def _manifest_records(path: str) -> dict[str, dict[str, Any]]:
    """Return the clip records of a manifest file by id (empty if it cannot be read)."""
    try:
        stamp = Path(path).stat().st_mtime_ns
    except OSError:
        return {}
    key = (path, stamp)
    found = _manifest_clips.get(key)
    if found is None:
        try:
            data = json.loads(Path(path).read_text(encoding="utf-8"))
            found = {str(c["id"]): c for c in data.get("clips", []) if isinstance(c, dict)}
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            found = {}
        if len(_manifest_clips) > 32:
            _manifest_clips.clear()
        _manifest_clips[key] = found
    return found


def _subgoal_names(raw: Any) -> str:
    """Return a plan element's or a motion's sub-goal pose names, in order, as one line."""
    if isinstance(raw, list):
        return ", ".join(str(g.get("name", g)) if isinstance(g, dict) else str(g) for g in raw)
    if isinstance(raw, dict):  # the catalogue's {"enter": [...], "cycle": [...], "exit": [...]}
        parts = [f"{part}: {', '.join(map(str, raw.get(part) or []))}"
                 for part in ("enter", "cycle", "exit") if raw.get(part)]
        return "; ".join(parts)
    return ""


def _motion_step(element: str, repetitions: int | None, duration: float | None) -> PlanStep:
    """Return the catalogue's stage and sub-goals of a rated key element."""
    try:
        from planner.catalogue import load_catalogue

        motion = load_catalogue().motion(element)
    except (ValueError, OSError):
        return PlanStep(element, "", repetitions, duration, "")
    goals = motion.subgoals
    names = {"enter": list(goals.enter), "cycle": list(goals.cycle), "exit": list(goals.exit)}
    return PlanStep(element, motion.stage, repetitions, duration, _subgoal_names(names))


def _float(value: Any) -> float | None:
    """Return a number from a record, None when it has none."""
    try:
        return None if value is None else float(value)
    except (TypeError, ValueError):
        return None


def demonstration(study: Study, trial: Trial) -> Demonstration:
    """Describe the demonstration of one trial from the study's clip record and the manifest."""
    record = snapshot_of(study).clip(trial.clip_id) or {}
    # The study stores only a clip's condition; the plan (elements, sub-goals) is in the
    # manifest file beside the clips, when it is still there.
    full = _manifest_records(study.manifest_path).get(trial.clip_id, {})
    plan = full.get("plan") if isinstance(full.get("plan"), dict) else None
    steps: list[PlanStep] = []
    if plan and isinstance(plan.get("elements"), list):
        for e in plan["elements"]:
            if isinstance(e, dict):
                steps.append(PlanStep(
                    str(e.get("element") or e.get("motion") or "?"), str(e.get("stage") or ""),
                    e.get("repetitions"), _float(e.get("duration_s")),
                    _subgoal_names(e.get("subgoals")),
                ))
    elif trial.element:
        steps.append(_motion_step(trial.element, trial.repetitions, None))
    source = ("the clip manifest's plan" if steps and plan else
              "the catalogue (the manifest carries no plan)" if steps else
              "the study's clip record (the manifest carries no plan)")
    return Demonstration(
        index=trial.index, clip_id=trial.clip_id, kind=trial.kind, property=trial.property,
        time_ratio=trial.time_ratio, element=trial.element, repetitions=trial.repetitions,
        duration_s=_float(record.get("duration_s")),
        plan_duration_s=_float(plan.get("duration_s")) if plan else None,
        time_limit_s=_float(plan.get("time_limit_s")) if plan else None,
        utility=_float(plan.get("utility")) if plan else None,
        steps=tuple(steps), catch_instruction=trial.catch_instruction, source=source,
        motion_name=motion_name(trial),
    )
