"""render recognition-set --objective recognition renders the recognition-aware plans."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from planner.catalogue import load_catalogue
from planner.plan import plan_all
from planner.recognition import load_recognition_model

from .test_commands import _demo_model


def _render(args: list[str]) -> tuple[int, str]:
    from sim.render_cli import render

    result = CliRunner().invoke(render, args)
    return result.exit_code, result.output


def test_recognition_objective_without_a_model_is_refused(tmp_path: Path) -> None:
    code, out = _render(["recognition-set", "--out", str(tmp_path / "rec"),
                         "--objective", "recognition"])
    assert code == 2 and "needs --model FILE" in out
    assert not (tmp_path / "rec").exists()


@pytest.mark.slow
@pytest.mark.render
def test_recognition_set_renders_the_recognition_plans(tmp_path: Path) -> None:
    from sim.manifest import load_manifest

    model_path = _demo_model(tmp_path / "model.json")
    props, ratios = ["cold", "sticky"], [2.0]
    code, out = _render(["recognition-set", "--out", str(tmp_path / "rec"), "--ratios", "2",
                         "--properties", ",".join(props), "--width", "64", "--height", "36",
                         "--fps", "4", "--workers", "1", "--quiet", "--playback-speed", "8",
                         "--objective", "recognition", "--model", str(model_path)])
    assert code == 0, out
    assert "objective recognition: predicted recognition" in out
    model = load_recognition_model(model_path, load_catalogue())
    plans = plan_all(props, ratios, objective="recognition", model=model)
    m = load_manifest(tmp_path / "rec" / "manifest.json")
    shown = {(c.property, c.time_ratio): c.plan for c in m.clips if c.kind == "recognition"}
    assert shown == {(p.property, p.time_ratio): p.to_dict() for p in plans}
    assert all(plan is not None and plan["objective"] == "recognition"
               for plan in shown.values())
