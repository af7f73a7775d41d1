"""Constants of the published method that every package shares."""

from __future__ import annotations

#: The eight property categories, in the published order.
PROPERTIES: tuple[str, ...] = (
    "hot", "cold", "heavy", "light", "slippery", "sticky", "fragile", "smelly",
)

#: The rating scale: -3 "hindered recognition" .. +3 "helped me recognise".
RATING_MIN, RATING_MAX = -3, 3
RATING_SCALE: tuple[int, ...] = tuple(range(RATING_MIN, RATING_MAX + 1))

#: The time ratios of the published recognition study.
DEFAULT_RATIOS: tuple[float, ...] = (1.0, 1.5, 2.0, 2.5, 3.0)

#: measured: regrasps between holds are planned and timed; none: the published planner,
#: a sequence's duration is the sum of its elements' (sim still regrasps when rendering).
TRANSITION_MODES: tuple[str, ...] = ("measured", "none")

#: utility: the published objective, the highest summed utility; recognition: the highest
#: probability a recognition model predicts that the viewer chooses the target.
OBJECTIVES: tuple[str, ...] = ("utility", "recognition")
