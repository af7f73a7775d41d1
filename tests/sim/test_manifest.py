"""The clip manifest round-trips and a corrupted one fails naming the file, clip and field."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from planner.common.files import sha256_file
from planner.generator import plan_sequence
from sim.manifest import ClipRecord, ManifestError, load_manifest, write_manifest


def _clips(folder: Path) -> list[ClipRecord]:
    """Write two stand-in clip files and return their records."""
    out = []
    plan = plan_sequence("light", 1.0).to_dict()
    for cid, kind in (("rating-hot-fan-r2", "rating"), ("recognition-light-ratio1", "recognition")):
        (folder / f"{cid}.mp4").write_bytes(cid.encode() * 10)
        (folder / f"{cid}.png").write_bytes(b"png")
        rating = kind == "rating"
        out.append(ClipRecord(
            id=cid, kind=kind, property="hot" if rating else "light",
            element="fan" if rating else None, repetitions=2 if rating else None,
            time_ratio=None if rating else 1.0, plan=None if rating else plan,
            duration_s=9.4, width=640, height=360, fps=30,
            sha256=sha256_file(folder / f"{cid}.mp4"), path=f"{cid}.mp4",
            poster=f"{cid}.png", segments=("a" * 64,), frames=282))
    return out


def test_round_trip(tmp_path: Path) -> None:
    clips = _clips(tmp_path)
    path = write_manifest(tmp_path / "manifest.json", "rating", clips)
    m = load_manifest(path)
    assert m.set == "rating" and [c.id for c in m.clips] == [c.id for c in clips]
    assert m.clips == tuple(clips)
    raw = json.loads(path.read_text())
    assert raw["schema_version"] == 1 and raw["kind"] == "propcomm.clip-manifest"
    assert raw["clips"][1]["plan"]["kind"] == "propcomm.plan"


def _corrupt(tmp_path: Path, change: Any) -> str:
    """Write a valid manifest, apply `change` to its JSON and return the load error."""
    path = write_manifest(tmp_path / "manifest.json", "rating", _clips(tmp_path))
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))
    with pytest.raises(ManifestError) as err:
        load_manifest(path)
    return str(err.value)


@pytest.mark.parametrize(("change", "words"), [
    (lambda d: d.update(schema_version=2), ["'schema_version'"]),
    (lambda d: d.update(kind="propcomm.plan"), ["'kind'"]),
    (lambda d: d["clips"][0].update(source="filmd"), ["'source'", "Did you mean 'filmed'"]),
    (lambda d: d["clips"][0].update(source=None), ["'source'", "must be str"]),
    (lambda d: d["clips"][0].pop("fps"), ["clips[0]", "rating-hot-fan-r2", "'fps'", "missing"]),
    (lambda d: d["clips"][0].update(repetitions=5), ["'repetitions'", "1..4"]),
    (lambda d: d["clips"][0].update(repetitions=True), ["'repetitions'"]),
    (lambda d: d["clips"][0].update(kind="trailer"), ["'kind'", "trailer"]),
    (lambda d: d["clips"][0].update(element=None), ["'element'"]),
    (lambda d: d["clips"][1].update(time_ratio=None), ["recognition-light-ratio1", "'time_ratio'"]),
    (lambda d: d["clips"][1].update(plan=None), ["'plan'"]),
    (lambda d: d["clips"][0].update(time_ratio=2.0), ["'time_ratio'", "null"]),
    (lambda d: d["clips"][0].update(duration_s=-1), ["'duration_s'"]),
    (lambda d: d["clips"][0].update(sha256="0" * 64), ["'sha256'", "rating-hot-fan-r2.mp4"]),
    (lambda d: d["clips"][0].update(path="../x.mp4"), ["'path'"]),
    (lambda d: d["clips"][0].update(path="gone.mp4"), ["'path'", "does not exist"]),
    (lambda d: d["clips"][0].update(poster="gone.png"), ["'poster'", "does not exist"]),
    (lambda d: d["clips"][1].update(id=d["clips"][0]["id"]), ["more than once"]),
    (lambda d: d["clips"][0].update(id="bad id"), ["'id'"]),
    (lambda d: d.update(clips=[]), ["'clips'"]),
    (lambda d: d["clips"][1].update(element_span=[0, 2]), ["recognition-light-ratio1",
                                                           "'element_span'"]),
    (lambda d: d["clips"][0].update(element_span=[4, 2]), ["'element_span'", "[4, 2]"]),
    (lambda d: d["clips"][0].update(element_span=[0]), ["'element_span'"]),
    (lambda d: d["clips"][0].update(playback_speed=0), ["'playback_speed'", "positive"]),
    (lambda d: d["clips"][1].update(playback_speed="fast"), ["recognition-light-ratio1",
                                                             "'playback_speed'"]),
])
def test_corrupted_manifest_names_the_field(tmp_path: Path, change: Any,
                                            words: list[str]) -> None:
    message = _corrupt(tmp_path, change)
    assert str(tmp_path / "manifest.json") in message
    for w in words:
        assert w in message


def test_tampered_clip_file_fails_checksum(tmp_path: Path) -> None:
    path = write_manifest(tmp_path / "manifest.json", "rating", _clips(tmp_path))
    (tmp_path / "rating-hot-fan-r2.mp4").write_bytes(b"changed")
    with pytest.raises(ManifestError, match="sha256"):
        load_manifest(path)


def test_write_refuses_a_bad_record_and_leaves_no_file(tmp_path: Path) -> None:
    clips = _clips(tmp_path)
    bad = ClipRecord(**{**clips[0].__dict__, "sha256": "f" * 64})
    with pytest.raises(ManifestError, match="sha256"):
        write_manifest(tmp_path / "manifest.json", "rating", [bad])
    assert not (tmp_path / "manifest.json").exists()
    assert not list(tmp_path.glob(".manifest*"))


def test_study_reader_accepts_what_sim_writes(tmp_path: Path) -> None:
    from study.manifest import load_manifest as study_load

    path = write_manifest(tmp_path / "manifest.json", "rating", _clips(tmp_path))
    assert [c.id for c in study_load(path).clips] == [c.id for c in load_manifest(path).clips]


def test_playback_speed_is_recorded_and_defaults_to_real_time(tmp_path: Path) -> None:
    clips = _clips(tmp_path)
    fast = ClipRecord(**{**clips[1].__dict__, "playback_speed": 8.0})
    path = write_manifest(tmp_path / "manifest.json", "recognition", [clips[0], fast])
    raw = json.loads(path.read_text())
    assert [c["playback_speed"] for c in raw["clips"]] == [1.0, 8.0]
    assert [c.playback_speed for c in load_manifest(path).clips] == [1.0, 8.0]
    # Manifests written before the field existed read as real time.
    for c in raw["clips"]:
        del c["playback_speed"]
    path.write_text(json.dumps(raw))
    assert {c.playback_speed for c in load_manifest(path).clips} == {1.0}


def test_source_is_written_and_a_manifest_without_it_is_all_rendered(tmp_path: Path) -> None:
    clips = _clips(tmp_path)
    clips[0] = ClipRecord(**{**clips[0].__dict__, "source": "filmed"})
    path = write_manifest(tmp_path / "manifest.json", "rating", clips)
    raw = json.loads(path.read_text())
    assert [c["source"] for c in raw["clips"]] == ["filmed", "rendered"]
    assert [c.source for c in load_manifest(path).clips] == ["filmed", "rendered"]
    for clip in raw["clips"]:
        del clip["source"]
    path.write_text(json.dumps(raw))
    assert {c.source for c in load_manifest(path).clips} == {"rendered"}
