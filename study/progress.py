"""A participant's session as one sequence of steps, and the one index into it.

As oTree's `_index_in_pages`: consent, demographics, instructions, one step per trial,
the post-study questions, done. `Participant.progress` is the index; the state the API
reports and the count of answered trials are read off it, never stored apart.
"""

from __future__ import annotations

#: The steps before the first trial, in order (their index is their position).
PRE_TRIAL: tuple[str, ...] = ("consent", "demographics", "instructions")
#: The index of trial 0.
FIRST_TRIAL = len(PRE_TRIAL)
#: Every state the API reports, in session order ("trials" covers every trial step).
STATES: tuple[str, ...] = (*PRE_TRIAL, "trials", "post", "done")


def trial_step(index: int) -> int:
    """Return the progress index of trial `index`."""
    return FIRST_TRIAL + index


def post_step(trial_count: int) -> int:
    """Return the progress index of the post-study questions."""
    return FIRST_TRIAL + trial_count


def done_step(trial_count: int) -> int:
    """Return the progress index of a finished session."""
    return FIRST_TRIAL + trial_count + 1


def state_of(progress: int, trial_count: int) -> str:
    """Return the state name of a progress index."""
    if progress < FIRST_TRIAL:
        return PRE_TRIAL[progress]
    if progress < post_step(trial_count):
        return "trials"
    return "post" if progress == post_step(trial_count) else "done"


def answered_of(progress: int, trial_count: int) -> int:
    """Return how many trials are answered at a progress index (the next trial's index)."""
    return min(max(progress - FIRST_TRIAL, 0), trial_count)


def answered_count(progress: int, finished: bool) -> int:
    """Return how many trials are answered, from the index and whether the session is done.

    Past the trials the index is post (first trial + n) or done (one more, the only step
    with a finish time), so the count needs no trial count: a detached participant or a
    Core row can tell it without its study.
    """
    return max(progress - FIRST_TRIAL - finished, 0)


def before(state: str, progress: int, trial_count: int) -> bool:
    """Tell whether the participant has not yet reached the step named `state`."""
    return STATES.index(state_of(progress, trial_count)) < STATES.index(state)
