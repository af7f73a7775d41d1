"""Tiny renders decode as H.264 yuv420p with the expected frame count and size."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sim.render import macro_block, probe, write_mp4
from sim.scene import load_scene
from sim.segments import RenderSettings, SegmentCache, SegmentRenderer, SegmentSpec

TAP = SegmentSpec("tap", 1, "left", "left", terminal=True)


def test_macro_block_never_resizes_sizes_off_the_grid() -> None:
    assert macro_block(640, 360, 8) == 8
    assert macro_block(96, 54, 8) == 2
    assert macro_block(320, 180, 8) == 2


def test_odd_size_is_refused(tmp_path: Path) -> None:
    frames = [np.zeros((9, 16, 3), np.uint8)]
    with pytest.raises(ValueError, match="even width and height"):
        write_mp4(tmp_path / "x.mp4", frames, 16, 9, 4, load_scene())
    assert not list(tmp_path.iterdir())


def test_no_frames_writes_nothing(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no frames"):
        write_mp4(tmp_path / "x.mp4", [], 16, 8, 4, load_scene())
    assert not (tmp_path / "x.mp4").exists()


@pytest.mark.slow
@pytest.mark.render
def test_encoded_frames_decode_unchanged_in_size(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 255, (54, 96, 3), dtype=np.uint8) for _ in range(7)]
    n = write_mp4(tmp_path / "noise.mp4", frames, 96, 54, 6, load_scene())
    info = probe(tmp_path / "noise.mp4")
    assert n == 7 and info["frames"] == 7
    assert info["size"] == (96, 54)
    assert info["codec"] == "h264" and "yuv420p" in str(info["stream"])


@pytest.mark.slow
@pytest.mark.render
def test_segment_render_has_expected_frames_size_and_codec(tmp_path: Path) -> None:
    settings = RenderSettings(96, 54, 4)
    renderer = SegmentRenderer(settings)
    try:
        seg = renderer.render_into(SegmentCache(tmp_path), TAP, renderer.ctx.key(TAP))
        ex = renderer.execute(TAP)
    finally:
        renderer.close()
    info = probe(seg.path)
    # [0, duration) at 4 fps, then the final state plus a 0.5 s hold.
    expected = int(np.ceil(ex.duration_s * 4 - 1e-9)) + 1 + 2
    assert seg.frames == expected == info["frames"]
    assert info["size"] == (96, 54)
    assert info["codec"] == "h264" and "yuv420p" in str(info["stream"])
    assert seg.poster.stat().st_size > 0
    # The renderer draws the scene, not a blank image.
    from matplotlib.image import imread

    poster = imread(seg.poster)
    assert poster.shape[:2] == (54, 96) and float(poster[..., :3].std()) > 0.02
