"""Segments are keyed by content: unchanged ones are reused, a changed motion re-renders."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pytest

from sim.motions import MOTIONS_PATH
from sim.parallel import ensure_segments, plan_work
from sim.segments import (
    TAIL_S,
    KeyContext,
    RenderSettings,
    SegmentCache,
    SegmentSpec,
    frame_indices,
)

SETTINGS = RenderSettings(96, 54, 4)
ROTATE = SegmentSpec("rotate", 1, "left", "left")
TAP = SegmentSpec("tap", 1, "left", "left", terminal=True)


def test_frame_indices_cover_the_segment_once() -> None:
    # 2 s sampled at 30 Hz (61 samples) shown at 6 fps: 12 frames over [0, 2).
    idx = frame_indices(2.0, 61, 30.0, 6, terminal=False)
    assert idx == list(range(0, 60, 5))
    end = frame_indices(2.0, 61, 30.0, 6, terminal=True)
    assert end[:12] == idx and end[12:] == [60] * (1 + round(TAIL_S * 6))
    assert frame_indices(0.01, 2, 30.0, 6, terminal=False) == [0]


@pytest.mark.parametrize("speed", [2.0, 4.0, 2.5])
def test_faster_playback_shows_the_same_motion_in_fewer_frames(speed: float) -> None:
    # 4 s sampled at 30 Hz (121 samples) shown at 4 fps.
    real = frame_indices(4.0, 121, 30.0, 4, terminal=True)
    fast = frame_indices(4.0, 121, 30.0, 4, terminal=True, playback_speed=speed)
    moving = [i for i in fast if i < 120]
    assert len(moving) == math.ceil(16 / speed)
    # Frame k shows motion time k * speed / fps: evenly faster, from the start to the end.
    assert moving == [round(k * speed / 4 * 30) for k in range(len(moving))]
    assert fast[-1] == real[-1] == 120
    assert fast.count(120) == 1 + round(TAIL_S * 4 / speed)
    assert len(fast) < len(real)


def test_segments_join_without_repeating_a_frame() -> None:
    # Two segments of 1 s at 4 fps: 4 + 4 frames, the end state appears once (in the next).
    a = frame_indices(1.0, 31, 30.0, 4, terminal=False)
    assert len(a) == 4 and 30 not in a


def test_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="even width"):
        RenderSettings(95, 54, 4)
    with pytest.raises(ValueError, match="'fps'"):
        RenderSettings(96, 54, 0)
    for speed in (0, -2, float("nan"), 1000, True):
        with pytest.raises(ValueError, match="'playback_speed' must be a number in"):
            RenderSettings(96, 54, 4, playback_speed=speed)


def _modified_motions(tmp_path: Path) -> str:
    """Write motions.json with a pause added to a sub-goal only rotate uses."""
    data = json.loads(MOTIONS_PATH.read_text())
    data["subgoals"]["rotate_out"]["pause_s"] = 0.25
    path = tmp_path / "motions.json"
    path.write_text(json.dumps(data))
    return str(path)


def test_keys_depend_on_content_only(tmp_path: Path) -> None:
    base = KeyContext(SETTINGS)
    assert base.key(ROTATE) == KeyContext(SETTINGS).key(ROTATE)
    keys = {base.key(s) for s in (ROTATE, TAP, replace(ROTATE, repetitions=2),
                                  replace(TAP, terminal=False))}
    assert len(keys) == 4
    bigger = KeyContext(RenderSettings(160, 90, 4))
    assert bigger.key(ROTATE) != base.key(ROTATE)
    faster = KeyContext(replace(SETTINGS, playback_speed=4.0))
    assert faster.key(ROTATE) != base.key(ROTATE)
    # Real time (given as an int or a float) keeps the keys segments were cached under.
    assert KeyContext(replace(SETTINGS, playback_speed=1)).key(ROTATE) == base.key(ROTATE)
    changed = KeyContext(replace(SETTINGS, motions_path=_modified_motions(tmp_path)))
    assert changed.key(ROTATE) != base.key(ROTATE)
    assert changed.key(TAP) == base.key(TAP)


def test_keys_cover_the_look_room_lights_and_camera(tmp_path: Path) -> None:
    from sim.scene import SCENE_PATH

    base = KeyContext(SETTINGS)
    assert KeyContext(replace(SETTINGS, look="room")).key(ROTATE) == base.key(ROTATE)
    assert KeyContext(replace(SETTINGS, look="plain")).key(ROTATE) != base.key(ROTATE)
    data = json.loads(SCENE_PATH.read_text())
    changes = {"camera": lambda r: r["camera"].update(fov_deg=45.0),
               "lights": lambda r: r["lights"]["fill"].update(strength=0.5),
               "room": lambda r: r["walls"].pop()}
    keys = set()
    for name, change in changes.items():
        copy = json.loads(json.dumps(data))
        change(copy["looks"]["room"])
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(copy))
        keys.add(KeyContext(replace(SETTINGS, scene_path=str(path))).key(ROTATE))
    assert len(keys) == 3 and base.key(ROTATE) not in keys


@pytest.mark.slow
@pytest.mark.render
def test_second_render_renders_nothing_and_a_changed_motion_only_itself(
        tmp_path: Path) -> None:
    cache = SegmentCache(tmp_path / "segments")
    first = ensure_segments([ROTATE, TAP, ROTATE], SETTINGS, cache, workers=1, progress=False)
    assert (first.rendered, first.reused, first.failed) == (2, 0, {})
    second = ensure_segments([ROTATE, TAP], SETTINGS, cache, workers=1, progress=False)
    assert (second.rendered, second.reused) == (0, 2)
    assert {k: s.path for k, s in second.segments.items()} == {
        k: s.path for k, s in first.segments.items()}
    changed = replace(SETTINGS, motions_path=_modified_motions(tmp_path))
    third = ensure_segments([ROTATE, TAP], changed, cache, workers=1, progress=False)
    assert (third.rendered, third.reused) == (1, 1)
    ctx = KeyContext(changed)
    new_rotate = third.segments[ctx.key(ROTATE)]
    old_rotate = first.segments[KeyContext(SETTINGS).key(ROTATE)]
    # The 0.25 s pause shows as one more frame at 4 fps.
    assert new_rotate.frames == old_rotate.frames + 1


def test_a_damaged_cache_entry_is_rendered_again(tmp_path: Path) -> None:
    cache = SegmentCache(tmp_path)
    ctx = KeyContext(SETTINGS)
    key = ctx.key(TAP)
    video, poster, meta = cache.paths(key)
    video.parent.mkdir(parents=True)
    video.write_bytes(b"x" * 10)
    poster.write_bytes(b"p")
    meta.write_text(json.dumps({"frames": 3, "duration_s": 0.75, "size": 10}))
    report, missing = plan_work([TAP], ctx, cache)
    assert report.reused == 1 and not missing
    video.write_bytes(b"truncated")  # size no longer matches the metadata
    report, missing = plan_work([TAP], ctx, cache)
    assert report.reused == 0 and list(missing) == [key]
