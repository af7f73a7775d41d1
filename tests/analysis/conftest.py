"""Shared fixtures for the analysis tests: known (not published) utilities and answers."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from analysis.simulate import Clip

#: Rated clips spanning repeatable and unrepeatable elements of several properties.
CLIPS: tuple[Clip, ...] = (
    *(("light", "rotate", r) for r in range(1, 5)),
    *(("heavy", "fail", r) for r in range(1, 5)),
    *(("hot", "fan", r) for r in range(1, 5)),
    ("smelly", "cover while grasp", 1),
    ("fragile", "tap", 1),
    ("sticky", "open and close", 2),
    ("cold", "rub", 3),
)


def known_utilities(seed: int) -> dict[Clip, float]:
    """Return made-up true utilities, away from the -3/+3 clipping."""
    rng = np.random.default_rng(1000 + seed)
    return {clip: float(rng.uniform(-1.5, 2.0)) for clip in CLIPS}


@pytest.fixture
def true_utilities() -> dict[Clip, float]:
    """Return one seeded set of known utilities."""
    return known_utilities(0)


@pytest.fixture
def make_utilities() -> Callable[[int], dict[Clip, float]]:
    """Return the factory of seeded known utilities."""
    return known_utilities
