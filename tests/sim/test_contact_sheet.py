"""A contact sheet has one labelled row of sampled frames per clip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sim.clips import ClipJob
from sim.clipset import build_set
from sim.contact_sheet import BACKGROUND, LABEL_WIDTH, contact_sheet
from sim.segments import RenderSettings, SegmentCache, SegmentSpec

ROTATE = SegmentSpec("rotate", 1, "left", "left")
TAP_END = SegmentSpec("tap", 1, "left", "left", terminal=True)
ROTATE_END = SegmentSpec("rotate", 1, "left", "left", terminal=True)


def _runs(column: np.ndarray) -> list[tuple[int, int]]:
    """Return the (start, end) rows of runs of non-background pixels down one column."""
    filled = np.any(column != np.array(BACKGROUND, np.uint8), axis=-1)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], filled.astype(int), [0]])))
    return list(zip(edges[::2], edges[1::2], strict=True))


@pytest.mark.slow
@pytest.mark.render
def test_one_row_per_clip_with_sampled_frames(tmp_path: Path) -> None:
    jobs = [
        ClipJob("familiarisation-a", "familiarisation", (ROTATE, TAP_END)),
        ClipJob("rating-light-rotate-r1", "rating", (ROTATE_END,), property="light",
                element="rotate", repetitions=1),
        ClipJob("rating-light-tap-r1", "rating", (TAP_END,), property="light", element="tap",
                repetitions=1),
    ]
    result = build_set(jobs, tmp_path / "set", "rating", RenderSettings(96, 54, 4), workers=1,
                       cache=SegmentCache(tmp_path / "segments"), progress=False)
    sheet_path = tmp_path / "sheet.png"
    assert contact_sheet(result.manifest, sheet_path, frames=4, thumb_width=80) == 3
    sheet = np.asarray(Image.open(sheet_path).convert("RGB"))
    # Each frame column shows exactly one thumbnail per clip row.
    for i in range(4):
        x = LABEL_WIDTH + i * (80 + 4) + 40
        assert len(_runs(sheet[:, x])) == 3
    assert sheet.shape[1] == LABEL_WIDTH + 4 * (80 + 4) + 4
    # The label area beside every row carries text.
    for start, end in _runs(sheet[:, LABEL_WIDTH + 40]):
        label = sheet[start:end, :LABEL_WIDTH]
        assert np.any(label != np.array(BACKGROUND, np.uint8))
    # Frames are sampled across the clip: first and last thumbnails of a row differ.
    row = sheet[4:4 + 45, LABEL_WIDTH:]
    first, last = row[:, :80], row[:, 3 * 84:3 * 84 + 80]
    assert np.abs(first.astype(int) - last.astype(int)).mean() > 0.5


def test_missing_manifest_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no such clip manifest"):
        contact_sheet(tmp_path / "manifest.json", tmp_path / "sheet.png")
    assert not (tmp_path / "sheet.png").exists()


@pytest.mark.slow
@pytest.mark.render
def test_a_compare_sheet_puts_two_looks_of_each_clip_side_by_side(tmp_path: Path) -> None:
    from sim.contact_sheet import compare_sheet

    jobs = [ClipJob("rating-light-rotate-r1", "rating", (ROTATE_END,), property="light",
                    element="rotate", repetitions=1),
            ClipJob("rating-light-tap-r1", "rating", (TAP_END,), property="light",
                    element="tap", repetitions=1)]
    cache = SegmentCache(tmp_path / "segments")
    sets = {look: build_set(jobs[: 2 if look == "room" else 1], tmp_path / look, "rating",
                            RenderSettings(96, 54, 4, look=look), workers=1, cache=cache,
                            progress=False).manifest for look in ("plain", "room")}
    out = tmp_path / "compare.png"
    # Only the clips both sets hold get a row.
    assert compare_sheet(sets["plain"], sets["room"], out, frames=2, thumb_width=64) == 1
    sheet = np.asarray(Image.open(out).convert("RGB")).astype(int)
    y = 14 + 8 + 18  # below the header line, inside the first row's thumbnails
    half = 2 * (64 + 4)
    plain = sheet[y, LABEL_WIDTH:LABEL_WIDTH + 64]
    room = sheet[y, LABEL_WIDTH + half + 12:LABEL_WIDTH + half + 12 + 64]
    # Both halves show a frame, and the looks differ (walls behind the robot in the room).
    assert np.any(plain != BACKGROUND) and np.any(room != BACKGROUND)
    assert np.abs(plain - room).mean() > 5
    with pytest.raises(ValueError, match="share no clip id"):
        other = build_set([ClipJob("familiarisation-a", "familiarisation", (TAP_END,))],
                          tmp_path / "other", "x", RenderSettings(96, 54, 4), workers=1,
                          cache=cache, progress=False).manifest
        compare_sheet(sets["plain"], other, tmp_path / "none.png")
