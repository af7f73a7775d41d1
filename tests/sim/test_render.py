"""Tiny renders decode as H.264 yuv420p with the expected frame count and size."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pybullet as p
import pytest

from sim.render import macro_block, probe, write_mp4
from sim.scene import Scene, load_scene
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


def test_simplified_meshes_keep_their_shape(tmp_path: Path) -> None:
    from sim.render_model import read_stl, simplify, write_stl
    from sim.robot import _find_robots_dir

    src = _find_robots_dir() / "tiago_description/meshes/arm/arm_2.stl"
    tris = read_stl(src)
    small = simplify(tris, 0.003)
    assert 0 < len(small) < len(tris) / 2
    lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
    assert np.allclose(small.reshape(-1, 3).min(0), lo, atol=0.003)
    assert np.allclose(small.reshape(-1, 3).max(0), hi, atol=0.003)
    write_stl(tmp_path / "s.stl", small)
    assert np.allclose(read_stl(tmp_path / "s.stl"), small, atol=1e-5)


def _plain_without_shadow() -> Scene:
    """Return the scene whose plain look has TinyRenderer's own shadows switched off."""
    scene = load_scene()
    plain = scene.data["looks"]["plain"]
    key = {**plain["lights"]["key"], "shadow": False}
    looks = {**scene.data["looks"], "plain": {**plain, "lights": {**plain["lights"], "key": key}}}
    return Scene({**scene.data, "looks": looks}, scene.path)


@pytest.mark.slow
@pytest.mark.render
def test_fast_view_matches_tinyrenderer_drawing_everything(tmp_path: Path) -> None:
    from sim.view import open_view

    plain = _plain_without_shadow()
    renderer = SegmentRenderer(RenderSettings(160, 90, 4, look="plain"))
    try:
        state = renderer.executor.canonical("both_middle")
        fast = renderer.view.show(state.q, state.obj)
        tiny = open_view(plain, 160, 90, "tiny", tmp_path, "plain")
        try:
            full = tiny.show(state.q, state.obj)
        finally:
            tiny.close()
    finally:
        renderer.close()
    assert renderer.renderer_name == "fast" and fast.shape == full.shape == (90, 160, 3)
    # Depth merging gives the same picture as drawing all bodies in one pass.
    same = np.all(np.abs(fast.astype(int) - full.astype(int)) <= 3, axis=-1)
    assert same.mean() > 0.99


@pytest.mark.slow
@pytest.mark.render
@pytest.mark.parametrize("motion", ["raise_and_lower", "turn_over_while_move", "fan",
                                    "switch_while_move"])
def test_fast_view_crop_never_cuts_off_a_moving_part(tmp_path: Path, motion: str) -> None:
    from sim.view import CompositeCamera, open_view

    plain = _plain_without_shadow()
    renderer = SegmentRenderer(RenderSettings(160, 90, 4, look="plain"))
    tiny = open_view(plain, 160, 90, "tiny", tmp_path, "plain")
    try:
        camera = renderer.view.camera
        assert isinstance(camera, CompositeCamera) and camera.bounds
        ex = renderer.executor.run_motion(motion, 1)
        steps = len(ex.trajectory.times)
        for i in np.linspace(0, steps - 1, 5).astype(int):
            q, obj = ex.sample(int(i))
            fast = renderer.view.show(q, obj)
            full = tiny.show(q, obj)
            rect = camera.crop()
            assert rect is not None
            x0, y0, x1, y1 = rect
            # Every pixel where the robot or box covers the background lies in the crop.
            drawn = np.any(full.astype(int) != camera.background.astype(int), axis=-1)
            outside = drawn.copy()
            outside[y0:y1, x0:x1] = False
            assert not outside.any(), f"{motion} sample {i}: robot drawn outside {rect}"
            same = np.all(np.abs(fast.astype(int) - full.astype(int)) <= 3, axis=-1)
            assert same.mean() > 0.995, f"{motion} sample {i}: {1 - same.mean():.2%} differ"
    finally:
        tiny.close()
        renderer.close()


def test_static_and_moving_parts_split_the_visuals(tmp_path: Path) -> None:
    import xml.etree.ElementTree as ET

    from sim.render_model import render_urdf, static_links
    from sim.robot import reduced_urdf_text

    fixed = static_links(ET.fromstring(reduced_urdf_text()))
    assert {"base_link", "wheel_left_link", "torso_fixed_link"} <= fixed
    assert not {"torso_lift_link", "arm_left_1_link", "head_1_link"} & fixed

    def shaped(part: str, tag: str) -> set[str]:
        root = ET.parse(render_urdf(tmp_path, part=part)).getroot()
        return {link.get("name", "") for link in root.findall("link")
                if link.find(tag) is not None}

    everything = shaped("all", "visual")
    assert shaped("static", "visual") == everything & fixed
    assert shaped("moving", "visual") == everything - fixed
    # PyBullet draws a link's collision shape when it has no visual: none may be left.
    assert not shaped("static", "collision") - fixed
    assert not shaped("moving", "collision") & fixed
    with pytest.raises(ValueError, match="unknown render part 'top'"):
        render_urdf(tmp_path, part="top")


def _scene_with(tmp_path: Path, change) -> Path:  # type: ignore[no-untyped-def]
    """Write the shipped scene with a change applied and return its path."""
    import json

    data = json.loads(load_scene().path.read_text())
    change(data)
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize(("change", "words"), [
    (lambda d: d.update(schema_version=1), "schema_version 2, got schema_version 1"),
    (lambda d: d["render"].update(look="studio"), "render.look must name one of plain, room"),
    (lambda d: d["looks"]["room"].pop("camera"), "looks.room: missing camera"),
    (lambda d: d["looks"]["room"].update(fog=1), "looks.room: unknown fog"),
    (lambda d: d["looks"]["room"]["shadows"].update(receivers=["wall"]), "receivers"),
])
def test_the_scene_file_is_read_strictly(tmp_path: Path, change, words: str) -> None:  # type: ignore[no-untyped-def]
    from sim.scene import SceneError

    with pytest.raises(SceneError, match=words):
        load_scene(_scene_with(tmp_path, change))


def test_looks_are_named_and_the_motion_digest_ignores_them(tmp_path: Path) -> None:
    from sim.scene import SceneError

    scene = load_scene()
    assert scene.looks == ("room", "plain") and scene.look().name == "room"
    with pytest.raises(SceneError, match="unknown look 'studio'; valid: room, plain"):
        scene.look("studio")
    moved = load_scene(_scene_with(tmp_path, lambda d: d["looks"]["room"]["camera"].update(
        fov_deg=50.0)))
    # A look decides pixels, not motions: measured timings stay valid when it changes.
    assert moved.digest() == scene.digest()
    assert moved.look().digest() != scene.look().digest()


def test_edge_blend_softens_a_hard_step() -> None:
    from sim.view import _edge_blend

    img = np.zeros((6, 8, 3), np.uint8)
    img[:, 4:] = 200
    _edge_blend(img)
    row = img[3, :, 0]
    assert row[0] == 0 and row[-1] == 200 and 0 < row[3] < row[4] < 200


def _robot_pixels(view: Any) -> np.ndarray:
    """Return where the robot (base included) or the box is drawn, from body ids."""
    cam = view.camera
    img = p.getCameraImage(cam.width, cam.height, cam.view, cam.projection,
                           renderer=p.ER_TINY_RENDERER, physicsClientId=cam.client)
    ids = np.reshape(np.asarray(img[4], np.int32), (cam.height, cam.width)) & ((1 << 24) - 1)
    return np.asarray((ids == view.kin.robot.body) | (ids == view.kin.world.obj))


@pytest.mark.slow
@pytest.mark.render
def test_the_room_frames_robot_and_box_without_cutting_them(tmp_path: Path) -> None:
    from sim.view import open_view

    renderer = SegmentRenderer(RenderSettings(64, 36, 4))
    view = open_view(load_scene(), 320, 180, "tiny", tmp_path)
    try:
        assert renderer.ctx.scene.look().name == "room"

        def drawn(q: np.ndarray, obj: np.ndarray) -> np.ndarray:
            view.kin.set_state(q)
            view.kin.set_object(obj)
            return _robot_pixels(view)

        def height(mask: np.ndarray) -> float:
            rows = np.where(mask.any(axis=1))[0]
            return float(rows.max() - rows.min() + 1) / 180

        # The poster's frame: the robot beside the table, the box on it; then the box held
        # at the chest with both hands.
        assert height(drawn(*_canonical(renderer, "none"))) >= 0.66
        assert height(drawn(*_canonical(renderer, "both_middle"))) >= 0.66
        # No motion, from any hold it starts in, brings the robot or the box to the edge.
        catalogue = renderer.executor.catalogue
        for motion in catalogue.names:
            for hold in catalogue.motion(motion).hold_in:
                ex = renderer.executor.run_motion(motion, 1, hold)
                for i in np.linspace(0, len(ex.trajectory.times) - 1, 13).astype(int):
                    mask = drawn(*ex.sample(int(i)))
                    rows, cols = np.where(mask.any(axis=1))[0], np.where(mask.any(axis=0))[0]
                    assert rows.min() > 0 and rows.max() < 179, f"{motion} ({hold}) {i}: cut"
                    assert cols.min() > 0 and cols.max() < 319, f"{motion} ({hold}) {i}: cut"
    finally:
        view.close()
        renderer.close()


def _canonical(renderer: SegmentRenderer, hold: str) -> tuple[np.ndarray, np.ndarray]:
    """Return a hold's canonical configuration and box pose."""
    state = renderer.executor.canonical(hold)
    return state.q, state.obj


@pytest.mark.slow
@pytest.mark.render
def test_the_room_casts_shadows_at_the_demo_size(tmp_path: Path) -> None:
    from sim.view import CompositeCamera

    def no_shadows(d):  # type: ignore[no-untyped-def]
        d["looks"]["room"]["shadows"] = None

    flat = _scene_with(tmp_path, no_shadows)
    shaded = SegmentRenderer(RenderSettings(640, 360, 4))
    unshaded = SegmentRenderer(RenderSettings(640, 360, 4, scene_path=str(flat)))
    try:
        look = shaded.ctx.scene.look().shadows
        assert look is not None and look["scale"] == 0.35
        camera = shaded.view.camera
        assert isinstance(camera, CompositeCamera) and camera.shadows is not None
        receivers = np.logical_or.reduce([seen > 0 for _, seen in camera.shadows.planes])
        ex = shaded.executor.run_motion("raise_and_lower", 1)
        for i in np.linspace(0, len(ex.trajectory.times) - 1, 4).astype(int):
            q, obj = ex.sample(int(i))
            a = shaded.view.show(q, obj)
            b = unshaded.view.show(q, obj)
            assert a.shape == b.shape == (360, 640, 3) and a.dtype == np.uint8
            # The robot and the box darken the floor and the table where they cast.
            darker = (b.astype(int) - a.astype(int)).sum(axis=-1)
            assert (darker[receivers] > 30).sum() > 200, f"sample {i}: no shadow"
    finally:
        shaded.close()
        unshaded.close()


@pytest.mark.slow
@pytest.mark.render
def test_the_room_casts_soft_shadows_of_robot_and_box(tmp_path: Path) -> None:
    from sim.view import CompositeCamera

    def no_shadows(d):  # type: ignore[no-untyped-def]
        d["looks"]["room"]["shadows"] = None

    flat = _scene_with(tmp_path, no_shadows)
    shaded = SegmentRenderer(RenderSettings(320, 180, 4))
    unshaded = SegmentRenderer(RenderSettings(320, 180, 4, scene_path=str(flat)))
    try:
        home = shaded.executor.canonical("both_middle")
        a = shaded.view.show(home.q, home.obj).astype(int)
        b = unshaded.view.show(home.q, home.obj).astype(int)
        camera = shaded.view.camera
        assert isinstance(camera, CompositeCamera)
        assert camera.shadows is not None and camera.static is not None
        seen = {z: mask for z, mask in camera.shadows.planes}
        darker = (b - a).sum(axis=-1)
        table = seen[shaded.ctx.scene.data["table"]["height"]] > 0
        floor = seen[0.0] > 0
        # The box held over the table and the robot darken table and floor.
        assert (darker[table] > 30).sum() > 20 and (darker[floor] > 30).sum() > 20
        # Soft: the shadow fades through intermediate values rather than a hard edge.
        levels = darker[table & (darker > 0)]
        assert ((levels > 3) & (levels < levels.max() * 0.5)).sum() > 10
        # Shadows only darken (bar edge smoothing beside the robot's silhouette).
        plain = unshaded.view.camera
        assert isinstance(plain, CompositeCamera)
        bare = np.all(b == plain.background, axis=-1)
        assert bare.mean() > 0.5 and (darker[bare] < -3).mean() < 0.001
    finally:
        shaded.close()
        unshaded.close()
