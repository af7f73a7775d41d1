"""The published planning outcomes, on the shipped catalogue, timings and Table II.

The paper singles out short, expressive elements recognised early: at ratio 1 heavy and
smelly already get one, slip appears for slippery early, and light gains raise and lower
or rotate as time is added. These hold in both transition modes.
"""

from __future__ import annotations

import pytest

from planner.catalogue import load_catalogue
from planner.common.method import DEFAULT_RATIOS, PROPERTIES
from planner.plan import TRANSITION_MODES, Plan, plan_all
from planner.timings import load_timings
from planner.utilities import TABLE2_PATH, load_utilities


@pytest.fixture(scope="module", params=TRANSITION_MODES)
def plans(request: pytest.FixtureRequest) -> dict[tuple[str, float], Plan]:
    catalogue = load_catalogue()
    made = plan_all(PROPERTIES, DEFAULT_RATIOS, load_utilities(TABLE2_PATH, catalogue),
                    request.param, catalogue=catalogue, timings=load_timings())
    assert {p.transitions for p in made} == {request.param}
    return {(p.property, p.time_ratio): p for p in made}


def _names(plan: Plan) -> set[str]:
    return {e.element for e in plan.key_elements()}


def _by(plans: dict[tuple[str, float], Plan], prop: str, ratio: float) -> list[Plan]:
    """Return the property's plans at every default ratio up to `ratio`."""
    return [plans[(prop, r)] for r in DEFAULT_RATIOS if r <= ratio]


@pytest.mark.parametrize("prop", ["heavy", "smelly"])
def test_at_ratio_1_heavy_and_smelly_get_an_expressive_element(plans, prop: str) -> None:
    catalogue = load_catalogue()
    plan = plans[(prop, 1.0)]
    best = [e for e in plan.key_elements()
            if not catalogue.motion(e.element).default and e.utility >= 2.0]
    assert best, f"{prop} at ratio 1: {[(e.element, e.utility) for e in plan.elements]}"


def test_at_ratio_1_the_properties_do_not_all_look_alike(plans) -> None:
    sequences = {plans[(p, 1.0)].sequence() for p in PROPERTIES}
    assert len(sequences) >= 3, sequences


def test_slip_shows_slippery_by_ratio_1_5(plans) -> None:
    assert any("slip" in _names(p) for p in _by(plans, "slippery", 1.5))


def test_light_is_raised_and_lowered_or_rotated_by_ratio_2(plans) -> None:
    assert any(_names(p) & {"raise and lower", "rotate"} for p in _by(plans, "light", 2.0))


@pytest.mark.parametrize("prop", PROPERTIES)
def test_utility_never_falls_as_the_ratio_grows(plans, prop: str) -> None:
    utilities = [plans[(prop, r)].utility for r in sorted(DEFAULT_RATIOS)]
    assert utilities == sorted(utilities)
