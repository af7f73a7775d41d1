"""A render-only copy of the reduced TIAGo++ whose visual meshes are simplified to pixel size."""

from __future__ import annotations

import hashlib
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from planner.common.files import atomic_write_bytes
from sim.robot import (
    PACKAGE_PREFIX,
    RobotModel,
    _find_robots_dir,
    describe_robot,
    quiet_stdout,
    reduced_urdf_text,
    write_once,
)

#: Vertex-cluster size in metres. At 640x360 from the participant's seat a pixel covers
#: about 4 mm of the robot; against unsimplified meshes, 7 mm clusters change 0.14% of a
#: frame's pixels by more than 32 levels (5 mm: 0.07%) and draw 12% faster.
CELL_M = 0.007
#: Bump when the simplification changes, so old meshes are not reused.
MESH_VERSION = 1


def read_stl(path: Path) -> np.ndarray:
    """Return an STL's triangles as an (n, 3, 3) float array (binary or ASCII)."""
    data = path.read_bytes()
    if len(data) >= 84:
        n = int(np.frombuffer(data, "<u4", 1, 80)[0])
        if 84 + 50 * n == len(data):
            rec = np.dtype([("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
            return np.frombuffer(data, rec, n, 84)["v"].astype(float)
    words = data.decode("ascii", "replace").split()
    coords = [float(words[i + k]) for i, w in enumerate(words) if w == "vertex"
              for k in (1, 2, 3)]
    return np.asarray(coords, float).reshape(-1, 3, 3)


def write_stl(path: Path, tris: np.ndarray) -> None:
    """Write triangles as a binary STL with face normals."""
    normals = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = normals / np.where(length > 0, length, 1.0)
    rec = np.zeros(len(tris), np.dtype([("normal", "<f4", 3), ("v", "<f4", (3, 3)),
                                        ("attr", "<u2")]))
    rec["normal"], rec["v"] = normals, tris
    header = b"propcomm simplified mesh".ljust(80, b" ")
    atomic_write_bytes(path, header + np.uint32(len(tris)).tobytes() + rec.tobytes())


def simplify(tris: np.ndarray, cell: float) -> np.ndarray:
    """Merge vertices within a cell (vertex clustering) and drop collapsed triangles."""
    verts = tris.reshape(-1, 3)
    keys = np.floor(verts / cell).astype(np.int64)
    _, cluster, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    cluster = cluster.ravel()
    centres = np.zeros((len(counts), 3))
    np.add.at(centres, cluster, verts)
    centres /= counts[:, None]
    faces = cluster.reshape(-1, 3)
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (
        faces[:, 0] != faces[:, 2])
    faces = faces[keep]
    # Triangles that collapse onto the same three clusters are drawn once.
    _, first = np.unique(faces, axis=0, return_index=True)
    return centres[faces[np.sort(first)]]


#: Which visuals a render URDF keeps: all of them, only links a joint can move, or only
#: the links fixed to the ground (base, wheels, lower torso), which the fast renderer draws
#: once into its background instead of on every frame.
PARTS = ("all", "moving", "static")


def static_links(root: ET.Element) -> frozenset[str]:
    """Return the links joined to the URDF's root by fixed joints only."""
    children: dict[str, list[tuple[str, str]]] = {}
    child_links = set()
    for joint in root.findall("joint"):
        up, down = joint.find("parent"), joint.find("child")
        if up is None or down is None:
            continue
        children.setdefault(up.get("link", ""), []).append(
            (down.get("link", ""), joint.get("type", "")))
        child_links.add(down.get("link", ""))
    todo = [link.get("name", "") for link in root.findall("link")
            if link.get("name", "") not in child_links]
    found = set(todo)
    while todo:
        for name, kind in children.get(todo.pop(), []):
            if kind == "fixed" and name not in found:
                found.add(name)
                todo.append(name)
    return frozenset(found)


def render_urdf(folder: Path, cell: float = CELL_M, part: str = "all") -> Path:
    """Write the reduced URDF with simplified visual meshes into folder; return its path."""
    if part not in PARTS:
        raise ValueError(f"unknown render part {part!r}; valid: {', '.join(PARTS)}")
    robots = _find_robots_dir()
    root = ET.fromstring(reduced_urdf_text())
    meshes = folder / "meshes"
    meshes.mkdir(parents=True, exist_ok=True)
    fixed = static_links(root)
    for link in root.findall("link"):
        drop = (part == "moving" and link.get("name") in fixed) or (
            part == "static" and link.get("name") not in fixed)
        if drop:
            # Collision shapes go too: PyBullet draws them on links without a visual.
            for shape in link.findall("visual") + link.findall("collision"):
                link.remove(shape)
    for visual in root.iter("visual"):
        mesh = visual.find("geometry/mesh")
        if mesh is None or not mesh.get("filename", "").lower().endswith(".stl"):
            continue
        src = Path(mesh.get("filename", "").replace(PACKAGE_PREFIX, str(robots) + "/"))
        digest = hashlib.sha256(src.read_bytes() + f"{cell}:{MESH_VERSION}".encode())
        dst = meshes / f"{src.stem}_{digest.hexdigest()[:12]}.stl"
        if not dst.exists():
            write_stl(dst, simplify(read_stl(src), cell))
        mesh.set("filename", str(dst))
    text = ET.tostring(root, encoding="unicode").replace(PACKAGE_PREFIX, str(robots) + "/")
    name = hashlib.sha256(text.encode()).hexdigest()[:12]
    return write_once(folder / f"tiago_dual_render_{name}.urdf", text)


def load_render_robot(client: int, folder: Path, cell: float = CELL_M,
                      part: str = "all") -> RobotModel:
    """Load the render-only robot (same joints as the planning model) into a client."""
    import pybullet as p

    urdf = render_urdf(folder, cell, part)
    with quiet_stdout():
        body = p.loadURDF(str(urdf), useFixedBase=True, flags=p.URDF_MERGE_FIXED_LINKS,
                          physicsClientId=client)
    return describe_robot(client, body)
