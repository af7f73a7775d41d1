"""Clip composition follows the published embedding; sets assemble locally and on Dask."""

from __future__ import annotations

from itertools import pairwise
from pathlib import Path
from typing import Any

import pytest

from planner.catalogue import load_catalogue
from planner.generator import plan_sequence
from planner.timings import load_timings
from planner.utilities import load_utilities
from sim.clips import (
    ClipJob,
    CompositionError,
    chain,
    familiarisation_job,
    plan_segments,
    rating_jobs,
    recognition_job,
)
from sim.clipset import build_set
from sim.render import probe
from sim.segments import RenderSettings, SegmentCache, SegmentSpec

CAT = load_catalogue()
TIMINGS = load_timings()


def _names(specs: tuple[SegmentSpec, ...]) -> list[str]:
    return [s.motion for s in specs]


def _holds_chain(specs: tuple[SegmentSpec, ...]) -> None:
    """Every segment starts from the hold the previous one left, the first from 'none'."""
    hold = "none"
    for s in specs:
        assert s.hold_in == hold, specs
        hold = s.hold_out
    assert [s.terminal for s in specs] == [False] * (len(specs) - 1) + [True]


@pytest.mark.parametrize(("element", "expected"), [
    ("fan", ["fan", "grasp_from_middle", "move"]),
    ("grasp from top", ["grasp_from_top", "move"]),
    ("grasp with one hand", ["grasp_with_one_hand", "move"]),
    ("raise and lower", ["grasp_from_middle", "raise_and_lower", "move"]),
    ("cradle", ["grasp_from_middle", "cradle", "move"]),
    ("jitter while move", ["grasp_from_middle", "jitter_while_move"]),
    ("fan while move", ["grasp_from_middle", "fan_while_move"]),
])
def test_rating_embedding_as_published(element: str, expected: list[str]) -> None:
    from sim.clips import rating_steps

    specs = chain(CAT, rating_steps(CAT, element, 2), TIMINGS)
    assert [s.motion for s in specs if not s.transition] == expected
    _holds_chain(specs)
    # A regrasp stands exactly where a key element does not accept the hold before it
    # (which holds those are is the catalogue's business), and chooses by the planner's
    # rule: the cheapest hold the next element accepts, then by name.
    for i, s in enumerate(specs):
        follows = specs[i - 1].hold_out if i else "none"
        if s.transition:
            accepted = CAT.motion(specs[i + 1].motion).hold_in
            assert s.hold_in not in accepted
            best = min((h for h in accepted if (s.hold_in, h) in TIMINGS.transitions),
                       key=lambda h: (TIMINGS.transition(s.hold_in, h), h))
            assert s.hold_out == best
        else:
            assert follows in CAT.motion(s.motion).hold_in
    reps = {s.motion: s.repetitions for s in specs}
    m = CAT.motion(element)
    assert reps[m.id] == (2 if m.stage in ("prepare", "handle") else 1)


def test_rating_set_covers_every_rated_element_and_count() -> None:
    table = load_utilities()
    jobs = rating_jobs(CAT, table, TIMINGS)
    expected = {(p, e, r) for p in table.properties for e in table.elements(p)
                if not CAT.motion(e).default
                for r in range(1, CAT.motion(e).max_repetitions + 1)}
    assert {(j.property, j.element, j.repetitions) for j in jobs} == expected
    assert len({j.id for j in jobs}) == len(jobs)


def test_rating_selection_and_unknown_names() -> None:
    table = load_utilities()
    jobs = rating_jobs(CAT, table, TIMINGS, ["hot", "light"],
                       ["touch and withdraw", "raise and lower"], [1, 2])
    assert {(j.property, j.element) for j in jobs} <= {
        (p, e) for p in ("hot", "light") for e in ("touch and withdraw", "raise and lower")}
    assert {j.repetitions for j in jobs} == {1, 2}
    with pytest.raises(CompositionError, match="Valid: .*raise and lower"):
        rating_jobs(CAT, table, TIMINGS, elements=["raise and lowr"])
    with pytest.raises(ValueError, match="Unknown property 'warm'"):
        rating_jobs(CAT, table, TIMINGS, properties=["warm"])
    with pytest.raises(CompositionError, match="repetitions"):
        rating_jobs(CAT, table, TIMINGS, repetitions=[5])


@pytest.mark.parametrize("prop", ["light", "smelly", "hot"])
@pytest.mark.parametrize("ratio", [1.0, 2.0, 3.0])
def test_recognition_clip_is_the_plan_in_order(prop: str, ratio: float) -> None:
    plan = plan_sequence(prop, ratio)
    specs = plan_segments(CAT, plan)
    assert _names(specs) == [e.motion for e in plan.elements]
    assert [s.repetitions for s in specs] == [e.repetitions for e in plan.elements]
    _holds_chain(specs)
    job = recognition_job(CAT, plan)
    assert job.kind == "recognition" and job.plan == plan.to_dict()
    assert job.time_ratio == ratio and job.element is None


@pytest.mark.parametrize("prop", ["light", "slippery", "sticky"])
@pytest.mark.parametrize("ratio", [1.5, 2.0, 3.0])
def test_a_plan_without_transitions_is_rendered_with_the_regrasps_it_needs(
        prop: str, ratio: float) -> None:
    plan = plan_sequence(prop, ratio, transitions="none")
    specs = plan_segments(CAT, plan)
    # Every key element in order, a regrasp wherever the holds do not meet, and nothing else.
    assert [s.motion for s in specs if not s.transition] == [e.motion for e in plan.elements]
    _holds_chain(specs)
    hold = "none"
    for e in plan.elements:
        if e.hold_in != hold:
            assert any(s.transition and (s.hold_in, s.hold_out) == (hold, e.hold_in)
                       for s in specs)
        hold = e.hold_out
    regrasps = sum(s.transition for s in specs)
    assert regrasps == sum(a.hold_out != b.hold_in
                           for a, b in pairwise(plan.elements))


def test_plans_without_transitions_somewhere_need_a_regrasp() -> None:
    # Otherwise the test above would not exercise the inserted regrasps.
    plans = [plan_sequence(p, r, transitions="none")
             for p in ("light", "slippery", "sticky") for r in (1.5, 2.0, 3.0)]
    assert any(any(s.transition for s in plan_segments(CAT, p)) for p in plans)


def test_measured_plan_whose_holds_do_not_meet_is_refused() -> None:
    from planner.plan import load_plan

    # Make one key element start from another hold it accepts than the one it is given:
    # a measured plan would need a regrasp there and lists none.
    for plan in (plan_sequence(p, 3.0) for p in ("light", "sticky", "hot", "heavy")):
        data = plan.to_dict()
        for i, e in enumerate(data["elements"][1:], 1):
            others = [] if e["stage"] == "transition" else \
                [h for h in CAT.motion(e["motion"]).hold_in if h != e["hold_in"]]
            if others:
                e["hold_in"] = others[0]
                with pytest.raises(CompositionError, match=rf"plan element {i} .*but the "
                                                           rf"step before left"):
                    plan_segments(CAT, load_plan(data))
                return
    pytest.fail("no planned element accepts two holds")


def test_familiarisation_is_the_default_sequence() -> None:
    job = familiarisation_job(CAT, TIMINGS)
    assert _names(job.segments) == ["grasp_from_middle", "move"]
    _holds_chain(job.segments)


def test_plan_with_wrong_hold_is_refused() -> None:
    from planner.plan import load_plan

    data = plan_sequence("light", 2.0).to_dict()
    data["elements"][0]["hold_in"] = "left"
    with pytest.raises(CompositionError, match="plan element 0"):
        plan_segments(CAT, load_plan(data))


# -- rendering ----------------------------------------------------------------------------
SETTINGS = RenderSettings(96, 54, 4)
ROTATE = SegmentSpec("rotate", 1, "left", "left")
TAP = SegmentSpec("tap", 1, "left", "left")
TAP_END = SegmentSpec("tap", 1, "left", "left", terminal=True)
JOBS = [
    ClipJob("familiarisation-handle", "familiarisation", (ROTATE, TAP_END)),
    ClipJob("rating-light-tap-r1", "rating", (TAP, ROTATE, TAP_END), property="light",
            element="tap", repetitions=1),
]


@pytest.fixture(scope="module")
def local_set(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    """Build the tiny set once with the in-process renderer."""
    root = tmp_path_factory.mktemp("local")
    result = build_set(JOBS, root / "set", "rating", SETTINGS, workers=1,
                       cache=SegmentCache(root / "segments"), progress=False)
    return root, result


def _built(local_set: tuple[Path, object]) -> tuple[Any, dict[str, Any]]:
    """Return the tiny set's manifest and its rendered segments by key."""
    from sim.manifest import load_manifest

    root, result = local_set
    report = result.report  # type: ignore[attr-defined]
    return (load_manifest(root / "set" / "manifest.json"),
            {s.key: s for s in report.segments.values()})


@pytest.mark.slow
@pytest.mark.render
def test_concatenation_keeps_frame_counts(local_set: tuple[Path, object]) -> None:
    m, segs = _built(local_set)
    assert local_set[1].report.rendered == 3  # type: ignore[attr-defined]
    for clip in m.clips:
        parts = [segs[k] for k in clip.segments]
        info = probe(m.folder / clip.path)
        assert info["frames"] == sum(p.frames for p in parts) == clip.frames
        assert info["size"] == (96, 54) and info["codec"] == "h264"
        assert clip.duration_s == pytest.approx(clip.frames / 4, abs=1e-3)


@pytest.mark.slow
@pytest.mark.render
def test_rating_clip_names_the_frames_of_its_element(local_set: tuple[Path, object]) -> None:
    from sim.contact_sheet import sample_frames

    m, segs = _built(local_set)
    rating = m.clip("rating-light-tap-r1")
    # The rated tap is the clip's first segment; rotate and the closing tap follow it.
    assert rating.element_span == (0, segs[rating.segments[0]].frames)
    assert m.clip("familiarisation-handle").element_span is None
    picked = sample_frames(m.folder / rating.path, rating.frames or 0, 3, 96,
                           span=rating.element_span)
    assert len(picked) == 3 and picked[0].shape == (54, 96, 3)


def test_frame_picks_spread_over_the_span() -> None:
    from sim.contact_sheet import frame_picks

    assert frame_picks(100, 3) == [0, 50, 99]
    assert frame_picks(100, 3, (20, 41)) == [20, 30, 40]
    assert frame_picks(100, 6, (10, 12)) == [10, 11]
    assert frame_picks(30, 2, (25, 90)) == [25, 29]  # a span past the end is clipped


@pytest.mark.slow
@pytest.mark.render
def test_rebuild_reuses_segments_and_clips(local_set: tuple[Path, object]) -> None:
    root, first = local_set
    again = build_set(JOBS, root / "set", "rating", SETTINGS, workers=1,
                      cache=SegmentCache(root / "segments"), progress=False)
    assert (again.report.rendered, again.report.reused) == (0, 3)
    assert (again.clips_joined, again.clips_reused) == (0, 2)
    assert again.manifest.read_bytes() != b""


@pytest.mark.slow
@pytest.mark.render
def test_rebuild_with_fewer_clips_removes_only_their_files(local_set: tuple[Path, object],
                                                           tmp_path: Path) -> None:
    import shutil

    from sim.manifest import load_manifest

    root, _ = local_set
    out = tmp_path / "set"
    shutil.copytree(root / "set", out)
    (out / "notes.txt").write_text("mine")
    result = build_set(JOBS[1:], out, "rating", SETTINGS, workers=1,
                       cache=SegmentCache(root / "segments"), progress=False)
    assert [c.id for c in load_manifest(result.manifest).clips] == [JOBS[1].id]
    assert not (out / f"{JOBS[0].id}.mp4").exists() and not (out / f"{JOBS[0].id}.png").exists()
    assert (out / f"{JOBS[1].id}.mp4").exists() and (out / "notes.txt").read_text() == "mine"


@pytest.mark.slow
@pytest.mark.render
def test_dask_local_cluster_renders_the_same_set(local_set: tuple[Path, object],
                                                 tmp_path: Path) -> None:
    from distributed import LocalCluster

    from sim.manifest import load_manifest

    root, _ = local_set
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        result = build_set(JOBS, tmp_path / "set", "rating", SETTINGS,
                           scheduler=cluster.scheduler_address,
                           cache=SegmentCache(tmp_path / "segments"), progress=False)
    assert result.report.rendered == 3 and not result.report.failed
    local = load_manifest(root / "set" / "manifest.json")
    remote = load_manifest(result.manifest)
    strip = [(c.id, c.kind, c.segments, c.frames, c.duration_s, c.width, c.height)
             for c in local.clips]
    assert [(c.id, c.kind, c.segments, c.frames, c.duration_s, c.width, c.height)
            for c in remote.clips] == strip
    for c in remote.clips:
        assert probe(remote.folder / c.path)["frames"] == c.frames


@pytest.mark.slow
@pytest.mark.render
def test_faster_playback_renders_shorter_clips_of_the_same_motion(
        local_set: tuple[Path, object], tmp_path: Path) -> None:
    from dataclasses import replace

    from sim.manifest import load_manifest

    real, _ = _built(local_set)
    result = build_set(JOBS, tmp_path / "set", "rating", replace(SETTINGS, playback_speed=4.0),
                       workers=1, cache=SegmentCache(tmp_path / "segments"), progress=False)
    fast = load_manifest(result.manifest)
    assert result.report.rendered == 3  # a new speed is a new segment, never a cached one
    for a, b in zip(real.clips, fast.clips, strict=True):
        assert (a.playback_speed, b.playback_speed) == (1.0, 4.0)
        # Each segment rounds up to whole frames, so allow one frame per segment.
        assert b.frames is not None and a.frames is not None
        assert a.frames / 4 - len(b.segments) <= b.frames < a.frames
        assert probe(fast.folder / b.path)["frames"] == b.frames


@pytest.mark.slow
@pytest.mark.render
def test_recognition_set_command_lists_properties_sharing_a_sequence(tmp_path: Path) -> None:
    from planner.plan import describe_sequence, plan_all, shared_sequences
    from sim.manifest import load_manifest

    props, ratios = ["heavy", "light", "hot", "cold"], [1.0, 2.0]
    code, out = _cli(["recognition-set", "--out", str(tmp_path / "rec"), "--ratios", "1,2",
                      "--properties", ",".join(props), "--width", "64", "--height", "36",
                      "--fps", "4", "--workers", "1", "--quiet", "--playback-speed", "8",
                      "--transitions", "none"])
    assert code == 0, out
    plans = plan_all(props, ratios, transitions="none")
    shared = shared_sequences(plans)
    by_key = {(p.time_ratio, p.property): p for p in plans}
    lines = [f"  ratio {r:g}: {', '.join(g)} share {describe_sequence(by_key[(r, g[0])])}"
             for r in sorted(shared) for g in shared[r]]
    if lines:
        assert "properties sharing one sequence" in out
        assert all(line in out.splitlines() for line in lines)
    else:
        assert "every property has its own sequence at every ratio" in out
    m = load_manifest(tmp_path / "rec" / "manifest.json")
    assert {c.playback_speed for c in m.clips} == {8.0}
    shown = {(c.property, c.time_ratio): c.plan for c in m.clips if c.kind == "recognition"}
    assert shown == {(p.property, p.time_ratio): p.to_dict() for p in plans}


@pytest.mark.slow
@pytest.mark.render
def test_render_rating_set_returns_its_manifest(tmp_path: Path) -> None:
    from sim.clipset import render_rating_set
    from sim.manifest import load_manifest

    path = render_rating_set(tmp_path / "rating", properties=["light"], elements=["rotate"],
                             repetitions=[1], settings=RenderSettings(64, 36, 4,
                                                                      playback_speed=4.0),
                             workers=1, cache=SegmentCache(tmp_path / "segments"),
                             progress=False)
    m = load_manifest(path)
    assert path == tmp_path / "rating" / "manifest.json"
    assert [(c.id, c.playback_speed) for c in m.clips] == [("rating-light-rotate-r1", 4.0)]


def test_shared_sequences_groups_properties_per_ratio() -> None:
    from planner.plan import plan_all, shared_sequences

    plans = plan_all(ratios=(1.0, 3.0))
    shared = shared_sequences(plans)
    for ratio, groups in shared.items():
        for group in groups:
            seqs = {p.sequence() for p in plans if p.time_ratio == ratio and p.property in group}
            assert len(group) > 1 and len(seqs) == 1
    # Every pair of properties with one sequence at a ratio is in one group.
    for a in plans:
        for b in plans:
            if a.time_ratio == b.time_ratio and a.property < b.property and \
                    a.sequence() == b.sequence():
                assert any({a.property, b.property} <= set(g) for g in shared[a.time_ratio])


# -- command line -------------------------------------------------------------------------
def _cli(args: list[str]) -> tuple[int, str]:
    from click.testing import CliRunner

    from sim.render_cli import render

    result = CliRunner().invoke(render, args)
    return result.exit_code, result.output


@pytest.mark.parametrize(("args", "words"), [
    (["rating-set", "--out", "{tmp}/r", "--elements", "fan,raise and lowr"],
     ["unknown key element 'raise and lowr'", "Valid:", "raise and lower"]),
    (["rating-set", "--out", "{tmp}/r", "--properties", "warm"], ["Unknown property 'warm'"]),
    (["rating-set", "--out", "{tmp}/r", "--repetitions", "1,x"], ["--repetitions"]),
    (["rating-set", "--out", "{tmp}/r", "--width", "97"], ["even width"]),
    (["rating-set", "--out", "{tmp}/r", "--look", "studio"],
     ["unknown look 'studio'; valid: room, plain"]),
    (["rating-set", "--out", "{tmp}/r", "--workers", "2", "--scheduler", "tcp://h:1"],
     ["not both"]),
    (["rating-set", "--out", "{tmp}/r", "--scheduler", "http://h"], ["tcp://HOST:PORT"]),
    (["recognition-set", "--out", "{tmp}/r", "--ratios", "0.5"], ["Time ratio"]),
    (["recognition-set", "--out", "{tmp}/r", "--playback-speed", "0"],
     ["--playback-speed", "must be a number in (0, 100]"]),
    (["rating-set", "--out", "{tmp}/r", "--playback-speed", "nan"], ["--playback-speed"]),
    (["recognition-set", "--out", "{tmp}/r", "--transitions", "some"], ["--transitions"]),
    (["plan", "-o", "{tmp}/x.mp4"], ["--property and --ratio"]),
    (["plan", "--property", "hot", "--ratio", "1", "-o", "{tmp}/x.avi"], ["must end in .mp4"]),
])
def test_bad_input_fails_clearly_and_writes_nothing(tmp_path: Path, args: list[str],
                                                    words: list[str]) -> None:
    out = tmp_path / "out"
    code, output = _cli([a.replace("{tmp}", str(out)) for a in args])
    assert code != 0
    for w in words:
        assert w in output
    assert not out.exists()


def test_recognition_clips_of_a_ratio_are_padded_to_its_longest() -> None:
    from sim.clipset import _blind_padding

    jobs = [ClipJob("a", "recognition", (TAP_END,), property="hot", time_ratio=2.0),
            ClipJob("b", "recognition", (TAP_END,), property="cold", time_ratio=2.0),
            ClipJob("c", "recognition", (TAP_END,), property="hot", time_ratio=3.0),
            ClipJob("f", "familiarisation", (TAP_END,))]
    pads = _blind_padding(jobs, {"a": 40, "b": 52, "c": 10, "f": 5})
    # Only the shorter clip of ratio 2 is held; ratio 3 and familiarisation are left alone.
    assert pads == {"a": 12}


@pytest.mark.slow
@pytest.mark.render
def test_recognition_clips_of_one_ratio_last_equally_long(tmp_path: Path) -> None:
    import imageio_ffmpeg
    import numpy as np

    from sim.manifest import load_manifest

    plans = {p: plan_sequence(p, 2.0, catalogue=CAT, timings=TIMINGS).to_dict()
             for p in ("light", "hot")}
    jobs = [ClipJob("recognition-light-ratio2", "recognition", (TAP_END,), property="light",
                    time_ratio=2.0, plan=plans["light"]),
            ClipJob("recognition-hot-ratio2", "recognition", (ROTATE, TAP_END),
                    property="hot", time_ratio=2.0, plan=plans["hot"])]
    build_set(jobs, tmp_path / "set", "recognition", SETTINGS, workers=1,
              cache=SegmentCache(tmp_path / "segments"), progress=False)
    m = load_manifest(tmp_path / "set" / "manifest.json")
    short, long_ = m.clip("recognition-light-ratio2"), m.clip("recognition-hot-ratio2")
    assert short.frames == long_.frames and short.duration_s == long_.duration_s
    for clip in (short, long_):
        assert probe(m.folder / clip.path)["frames"] == clip.frames
    reader = imageio_ffmpeg.read_frames(str(m.folder / short.path))
    next(reader)
    frames = [np.frombuffer(f, dtype=np.uint8) for f in reader]
    # The padding holds the final state: the last frames are (nearly, after H.264) alike.
    assert np.abs(frames[-1].astype(int) - frames[-2].astype(int)).mean() < 2
