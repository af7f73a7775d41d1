"""Filmed clips: a lab's videos are probed, checked against the plan, transcoded and listed."""

from __future__ import annotations

import csv
import json
import subprocess
from pathlib import Path

import imageio_ffmpeg
import pytest
from click.testing import CliRunner

from planner.catalogue import load_catalogue
from planner.timings import load_timings
from sim.clips import rating_jobs, recognition_job
from sim.clipset import segment_cost
from sim.filmed import FilmImportError, clips, import_clips, read_map
from sim.manifest import load_manifest
from sim.render import probe

CAT, TIMINGS = load_catalogue(), load_timings()
COST = segment_cost(TIMINGS, CAT)


def planned_s(kind: str, prop: str, element: str = "", reps: int = 1, ratio: float = 1.0) -> float:
    """Return the planned length of a clip: the element's pick-and-move, or the plan's."""
    from planner.generator import plan_sequence
    from planner.utilities import load_utilities

    if kind == "rating":
        job = rating_jobs(CAT, load_utilities(None, CAT), TIMINGS, [prop], [element], [reps])[0]
    else:
        job = recognition_job(CAT, plan_sequence(prop, ratio))
    return sum(COST(s) for s in job.segments)


def film(path: Path, seconds: float, size: str = "160x120", fps: int = 10) -> Path:
    """Make a test video of a given length with ffmpeg's test pattern (4:3, no audio)."""
    subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-v", "error", "-f", "lavfi", "-i",
                    f"testsrc=size={size}:rate={fps}", "-t", f"{seconds:.2f}", "-pix_fmt",
                    "yuv444p", "-c:v", "libx264", str(path)], check=True)
    return path


def write_map(folder: Path, rows: list[dict[str, object]]) -> Path:
    """Write a map CSV with the documented columns (and plan when a row has one)."""
    path = folder / "map.csv"
    names = ["file", "kind", "property", "element", "repetitions", "time_ratio"]
    if any("plan" in r for r in rows):
        names.append("plan")
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=names)
        writer.writeheader()
        writer.writerows(rows)
    return path


RATING = {"kind": "rating", "property": "light", "element": "rotate", "repetitions": 1}
RECOG = {"kind": "recognition", "property": "heavy", "time_ratio": 1}


@pytest.fixture(scope="module")
def filmed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Return a folder with a rating and a recognition video of the planned lengths."""
    folder = tmp_path_factory.mktemp("filmed")
    film(folder / "rotate.mov", planned_s("rating", "light", "rotate", 1) * 1.05)
    film(folder / "heavy.mp4", planned_s("recognition", "heavy", ratio=1.0) * 0.95)
    return folder


def test_import_writes_h264_faststart_clips_posters_and_a_manifest(filmed: Path,
                                                                    tmp_path: Path) -> None:
    rows = [{**RATING, "file": "rotate.mov"}, {**RECOG, "file": "heavy.mp4"}]
    manifest = import_clips(write_map(filmed, rows), tmp_path / "out", 96, 54, 10)
    m = load_manifest(manifest)  # checksums verified by the reader
    assert [c.id for c in m.clips] == ["rating-light-rotate-r1", "recognition-heavy-ratio1"]
    assert {c.source for c in m.clips} == {"filmed"}
    rating, recog = m.clips
    assert rating.element == "rotate" and rating.repetitions == 1 and rating.plan is None
    assert recog.plan is not None and recog.plan["property"] == "heavy" and recog.time_ratio == 1
    for clip in m.clips:
        video = m.folder / clip.path
        info = probe(video)
        assert info["size"] == (96, 54) and info["codec"] == "h264"
        assert "yuv420p" in str(info["stream"]) and clip.frames == info["frames"]
        data = video.read_bytes()
        assert data.index(b"moov") < data.index(b"mdat"), "not faststart"
        assert (m.folder / str(clip.poster)).read_bytes()[:4] == b"\x89PNG"
        assert abs(clip.duration_s - clip.frames / 10) < 1e-6
    # The rated element is placed inside the film by the planned timing.
    assert rating.element_span is not None and 0 < rating.element_span[0] < rating.element_span[1]
    assert json.loads(manifest.read_text())["clips"][0]["source"] == "filmed"
    assert not (tmp_path / "out" / ".import").exists()


def refusal(filmed: Path, tmp_path: Path, rows: list[dict[str, object]]) -> str:
    """Run the import command on rows and return its error; nothing may be written."""
    out = tmp_path / "out"
    result = CliRunner().invoke(clips, ["import", "--map", str(write_map(filmed, rows)),
                                        "--out", str(out), "--width", "96", "--height", "54",
                                        "--fps", "10"])
    assert result.exit_code != 0, result.output
    assert not (out / "manifest.json").exists() and not list(out.glob("*.mp4"))
    return result.output


def test_a_missing_video_is_refused_by_name(filmed: Path, tmp_path: Path) -> None:
    text = refusal(filmed, tmp_path, [{**RATING, "file": "gone.mp4"}])
    assert "gone.mp4" in text and "no such video" in text


def test_an_unreadable_video_is_refused_by_name(filmed: Path, tmp_path: Path) -> None:
    (filmed / "notes.mp4").write_text("not a video")
    text = refusal(filmed, tmp_path, [{**RATING, "file": "notes.mp4"}])
    assert "notes.mp4" in text and "not a readable video" in text


def test_a_video_more_than_15_percent_off_the_plan_is_refused(filmed: Path,
                                                               tmp_path: Path) -> None:
    film(filmed / "short.mp4", planned_s("rating", "light", "rotate", 1) * 0.8)
    text = refusal(filmed, tmp_path, [{**RATING, "file": "short.mp4"}])
    assert "short.mp4" in text and "20% off" in text and "pick-and-move" in text
    text = refusal(filmed, tmp_path, [{**RECOG, "file": "short.mp4", "time_ratio": 3}])
    assert "short.mp4" in text and "off the plan" in text


def test_unknown_property_or_element_is_refused_naming_the_file(filmed: Path,
                                                                 tmp_path: Path) -> None:
    text = refusal(filmed, tmp_path, [{**RATING, "file": "rotate.mov", "property": "warm"}])
    assert "rotate.mov" in text and "unknown property 'warm'" in text
    text = refusal(filmed, tmp_path, [{**RATING, "file": "rotate.mov", "element": "spin"}])
    assert "rotate.mov" in text and "'spin'" in text
    # A later bad row stops the import before the good first row is transcoded.
    text = refusal(filmed, tmp_path, [{**RATING, "file": "rotate.mov"},
                                      {**RECOG, "file": "heavy.mp4", "kind": "trailer"}])
    assert "heavy.mp4" in text and "kind" in text


def test_a_plan_column_names_the_plan_a_recognition_clip_shows(filmed: Path,
                                                               tmp_path: Path) -> None:
    from planner.generator import plan_sequence

    plan = plan_sequence("heavy", 1.0).to_dict()
    (filmed / "heavy-plan.json").write_text(json.dumps(plan))
    rows = read_map(write_map(filmed, [{**RECOG, "file": "heavy.mp4",
                                        "plan": "heavy-plan.json"}]))
    assert rows[0].job.plan == plan
    (filmed / "other-plan.json").write_text(json.dumps(plan_sequence("hot", 1.0).to_dict()))
    with pytest.raises(FilmImportError, match="heavy.mp4.*plan other-plan.json is for hot"):
        read_map(write_map(filmed, [{**RECOG, "file": "heavy.mp4", "plan": "other-plan.json"}]))
