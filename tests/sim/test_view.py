"""The fast view draws links that stay put once per run of frames, with the same pictures."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pybullet as p
import pytest

from sim.segments import RenderSettings, SegmentRenderer, SegmentSpec, frame_indices
from sim.view import CompositeCamera, _settle, _union


def test_spans_join_into_the_span_of_the_whole() -> None:
    assert _union((10, 20, 30, 40), (5, 25, 20, 60)) == (5, 20, 30, 60)
    assert _union(None, (0, 0, 4, 4)) is None
    # No bounds span (width, height, 0, 0), which leaves the other span as it is.
    assert _union((160, 90, 0, 0), (3, 4, 5, 6)) == (3, 4, 5, 6)
    assert _settle((160, 90, 0, 0)) == (0, 0, 0, 0)
    assert _settle((7, 3, 7, 9)) == (0, 0, 0, 0)
    assert _settle(None) is None and _settle((1, 2, 3, 4)) == (1, 2, 3, 4)


@pytest.fixture(scope="module")
def room() -> Iterator[SegmentRenderer]:
    """Return a small renderer in the room look (shadows, fill light, edge smoothing)."""
    renderer = SegmentRenderer(RenderSettings(320, 180, 10, look="room"))
    yield renderer
    renderer.close()


def _link_names(renderer: SegmentRenderer, links: frozenset[int]) -> set[str]:
    """Return the names of a robot's links by index."""
    kin = renderer.view.kin
    return {p.getJointInfo(kin.robot.body, i, physicsClientId=kin.client)[12].decode()
            for i in links}


@pytest.mark.slow
@pytest.mark.render
def test_a_one_arm_motion_holds_torso_head_and_the_other_arm_still(
        room: SegmentRenderer) -> None:
    ex = room.execute(SegmentSpec("tap", 1, "left", "left"))
    idx = list(range(0, len(ex.trajectory.times), 7))
    camera = room.view.camera
    assert isinstance(camera, CompositeCamera)
    still = room.view._still_links(camera.bounds, ex.trajectory.positions, ex.object_poses,
                                   idx)
    names = _link_names(room, still[room.view.kin.robot.body])
    assert {"torso_lift_link", "head_2_link", "arm_left_4_link"} <= names
    assert not {n for n in names if n.startswith(("arm_right", "hand_right"))}
    # The box (and its tape) stays on the table while the free hand taps.
    box = next(b for b in camera.bounds if b.body == room.view.kin.world.obj)
    assert still[box.body] == frozenset(box.ids) and -1 in box.ids


@pytest.mark.slow
@pytest.mark.render
@pytest.mark.parametrize("spec", [SegmentSpec("tap", 1, "left", "left"),
                                  SegmentSpec("raise_and_lower", 1, "left", "left"),
                                  SegmentSpec("switch_while_move", 1, "both_middle",
                                              "both_middle", terminal=True)])
def test_frames_over_a_still_layer_match_frames_drawn_whole(room: SegmentRenderer,
                                                             spec: SegmentSpec) -> None:
    ex = room.execute(spec)
    traj = ex.trajectory
    idx = frame_indices(ex.duration_s, len(traj.times), 1.0 / traj.dt, 10, spec.terminal)
    layered = [f.copy() for f in room.view.frames(traj.positions, ex.object_poses, idx)]
    camera = room.view.camera
    assert isinstance(camera, CompositeCamera) and camera.still is None
    assert len(layered) == len(idx)
    for k in range(0, len(idx), 3):
        whole = room.view.show(traj.positions[idx[k]], ex.object_poses[idx[k]])
        diff = np.abs(layered[k].astype(int) - whole.astype(int)).max(axis=-1)
        # Drawing a part alone rasterises its edge pixels the same but for float rounding.
        assert (diff > 0).mean() < 0.002, f"{spec.label} frame {k}: {(diff > 0).mean():.3%}"


@pytest.mark.slow
@pytest.mark.render
def test_releasing_the_layer_draws_every_link_again(room: SegmentRenderer) -> None:
    home = room.executor.canonical("left")
    before = room.view.show(home.q, home.obj).copy()
    camera = room.view.camera
    assert isinstance(camera, CompositeCamera)
    robot = room.view.kin.robot.body
    camera.hold({robot: frozenset(camera.bounds[0].ids[:5])})
    assert camera.still is not None and camera.still.moving
    held = room.view.show(home.q, home.obj).copy()
    camera.release()
    after = room.view.show(home.q, home.obj)
    assert np.array_equal(before, after)
    assert (np.abs(held.astype(int) - before.astype(int)).max(axis=-1) > 0).mean() < 0.002


@pytest.mark.slow
@pytest.mark.render
def test_with_nothing_moving_the_held_frame_is_the_whole_frame(room: SegmentRenderer) -> None:
    home = room.executor.canonical("both_middle")
    whole = room.view.show(home.q, home.obj).copy()
    camera = room.view.camera
    assert isinstance(camera, CompositeCamera) and camera.shadows is not None
    camera.hold({b.body: frozenset(b.ids) for b in camera.bounds})
    try:
        assert camera.still is not None and not camera.still.moving
        held = room.view.show(home.q, home.obj)
    finally:
        camera.release()
    assert (np.abs(held.astype(int) - whole.astype(int)).max(axis=-1) > 0).mean() < 0.002
