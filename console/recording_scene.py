"""The arm in a recording's 3D view: its URDF, logged compactly once per file, and the goal ghost.

rerun's URDF loader (:class:`rerun.urdf.UrdfTree`) turns a URDF into entities: one per visual
and collision geometry (``/<robot>/visual_geometries/<link>/visual_<k>``), each placed in its
link's named frame, and the static joint transforms (``/tf_static``). It logs a mesh file as an
``Asset3D`` holding the file's bytes: Baxter's Collada meshes are text, 26 MB of them, and every
recording of Baxter began with about 17 MB of them (compressed). :class:`RobotScene` keeps the
loader's entities, frames and transforms as they are and replaces each ``Asset3D`` by a
``Mesh3D`` of the same geometry, simplified by vertex clustering (:func:`simplify_mesh`: one
vertex per cell of :data:`MESH_CELL_M`, a few millimetres, far below what a 3D view of a
metre-sized arm shows) and stored in binary (float32 positions and normals, uint32 triangles,
one colour), so a file holds the arm's meshes once and compactly.

The goal ghost (:data:`console.recording_layout.GOAL_GHOST`) is the arm's moving links again
(those below a controlled joint; the rest of the robot would only cover itself), loaded with a
frame prefix so its joints move apart from the arm's, coarser (:data:`GHOST_CELL_M`) and in the
translucent blue of the live 3D view. Its root frame is tied to the arm's, so it stands where
the arm stands; the recorder moves its joints to q_goal.

Building a scene takes a while for Baxter (its meshes are parsed and simplified, about 2 s), so
:func:`robot_scene` keeps one per URDF and joint list for the life of the process; the
recorder's writer thread builds it, never the loop.
"""

from __future__ import annotations

import functools
import io
import logging
import os
import threading
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from console.recording_layout import (
    GOAL_GHOST,
    GOAL_GHOST_FRAME_PREFIX,
    GOAL_GHOST_RGBA,
)

__all__ = ["MESH_CELL_M", "GHOST_CELL_M", "simplify_mesh", "RobotScene", "robot_scene"]

logger = logging.getLogger(__name__)

MESH_CELL_M = 0.006
"""Cell of the vertex clustering of the arm's meshes, m (Baxter is 1.9 m tall)."""
GHOST_CELL_M = 0.010
"""Cell of the goal ghost's meshes (and of the collision meshes, which the blueprint hides), m."""

_ASSET_BLOB = "Asset3D:blob"
_ASSET_MEDIA = "Asset3D:media_type"
_ASSET_ALBEDO = "Asset3D:albedo_factor"
_FRAME = "CoordinateFrame:frame"
_MEDIA_TYPES = {"model/vnd.collada+xml": "dae", "model/stl": "stl", "model/obj": "obj", "model/gltf+json": "gltf",
                "model/gltf-binary": "glb"}


def simplify_mesh(vertices: np.ndarray, faces: np.ndarray, cell_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A triangle mesh simplified by vertex clustering (Rossignac and Borrel): the vertices in each
    cube of side ``cell_m`` merge into their mean, triangles that collapse (two corners in one
    cell) and duplicates go. Returns (positions float32 (V, 3), triangles uint32 (F, 3), unit
    vertex normals float32 (V, 3), area-weighted from the triangles). Shapes finer than a cell
    are lost; a cell of a few millimetres keeps what a 3D view of an arm shows."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(v) == 0 or len(f) == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32), np.zeros((0, 3), np.float32)
    cell_of, counts = np.unique(_cell_keys(v, cell_m), return_inverse=True, return_counts=True)[1:]
    cell_of = cell_of.ravel()
    merged = np.zeros((len(counts), 3))
    np.add.at(merged, cell_of, v)
    merged /= counts[:, None]
    tri = cell_of[f]
    keep = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
    tri = tri[keep]
    if len(tri):  # the same triangle twice (either winding) once
        corners = np.sort(tri, axis=1)
        n = np.int64(len(merged))  # n**3 < 2**63 for n < 2 million cells
        key = (corners[:, 0] * n + corners[:, 1]) * n + corners[:, 2] if n < 2_000_000 else None
        _u, first = (np.unique(key, return_index=True) if key is not None
                     else np.unique(corners, axis=0, return_index=True))
        tri = tri[np.sort(first)]
    used = np.unique(tri)  # cells whose every triangle collapsed: no vertex
    remap = np.full(len(merged), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    positions, tri = merged[used], remap[tri]
    normals = np.zeros_like(positions)
    if len(tri):
        a, b, c = positions[tri[:, 0]], positions[tri[:, 1]], positions[tri[:, 2]]
        face_n = np.cross(b - a, c - a)  # length: twice the area (area-weighted)
        for k in range(3):
            np.add.at(normals, tri[:, k], face_n)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
    return positions.astype(np.float32), tri.astype(np.uint32), normals.astype(np.float32)


def _cell_keys(v: np.ndarray, cell_m: float) -> np.ndarray:
    """One int64 per vertex naming its cell (a 1-D key: np.unique on rows is ten times slower)."""
    k = np.floor(v / float(cell_m)).astype(np.int64)
    k -= k.min(axis=0)
    dims = k.max(axis=0) + 1
    return (k[:, 0] * dims[1] + k[:, 1]) * dims[2] + k[:, 2]


def _load_mesh(blob: bytes, media_type: str) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int, int] | None]:
    """A mesh file's triangles (vertices, faces) and its main colour (None when it has none)."""
    import trimesh

    file_type = _MEDIA_TYPES.get(media_type, media_type.rsplit("/", 1)[-1])
    mesh = trimesh.load(io.BytesIO(blob), file_type=file_type, force="mesh", process=False)
    color = None
    try:
        visual = mesh.visual
        main = visual.material.main_color if visual.kind == "texture" else visual.main_color
        color = tuple(int(x) for x in main[:4])
    except Exception:  # noqa: BLE001 - no colour: the URDF's or the loader's default
        pass
    return np.asarray(mesh.vertices), np.asarray(mesh.faces), color


def _rgba_u32(rgba: Sequence[int]) -> int:
    r, g, b, a = (int(x) & 0xFF for x in rgba)
    return (r << 24) | (g << 16) | (b << 8) | a


def _u32_rgba(value: int) -> tuple[int, int, int, int]:
    return (value >> 24) & 0xFF, (value >> 16) & 0xFF, (value >> 8) & 0xFF, value & 0xFF


@dataclass
class RobotScene:
    """The arm's URDF as a recording shows it (built by :func:`robot_scene`).

    Attributes:
        robot_entity: the URDF's entity (``/<robot name>``).
        root_frame: the URDF's root link (the frame the arm stands in).
        arm_joints: (column in q, joint) of the controlled joints the URDF has.
        ghost_joints: the same joints of the goal ghost (frames with the ghost's prefix).
        mesh_bytes_before: bytes of the mesh files the loader would have logged.
        mesh_bytes_after: bytes of the meshes logged instead (positions, normals, triangles).
        eye: where a 3D view looks from and at, (position, target), m: from the front right,
            at the middle of the link origins at q = 0, far enough to see them all.
    """

    robot_entity: str
    root_frame: str
    arm_joints: list[tuple[int, Any]]
    ghost_joints: list[tuple[int, Any]]
    mesh_bytes_before: int
    mesh_bytes_after: int
    eye: tuple[tuple[float, float, float], tuple[float, float, float]]
    _items: list[tuple[str, Any, Any]]

    @property
    def has_ghost(self) -> bool:
        """Whether the ghost has joints to move (a URDF without the controlled joints has none)."""
        return bool(self.ghost_joints)

    def log(self, rec: Any) -> None:
        """Log the arm and its ghost into ``rec`` (static; once, at the start of a file)."""
        import rerun as rr

        for kind, a, b in self._items:
            if kind == "chunk":
                rec.send_chunks(a)
            else:
                rec.log(a, b, static=True)
        if self.has_ghost:  # the ghost's root stands where the arm's does
            rec.log(f"/{GOAL_GHOST}/root", rr.Transform3D(parent_frame=self.root_frame,
                                                          child_frame=GOAL_GHOST_FRAME_PREFIX + self.root_frame),
                    static=True)


def _resolve_packages() -> None:
    """Let rerun's URDF loader find Baxter's ``package://example-robot-data/...`` meshes (it
    looks in ``ROS_PACKAGE_PATH``)."""
    try:
        from plant.catalog import urdf_package_root

        share = str(urdf_package_root().parent)
    except Exception:  # noqa: BLE001 - no example-robot-data: Baxter's meshes are left out
        return
    current = os.environ.get("ROS_PACKAGE_PATH", "")
    if share not in current.split(os.pathsep):
        os.environ["ROS_PACKAGE_PATH"] = os.pathsep.join(p for p in (current, share) if p)


def _chunks_by_entity(tree: Any) -> dict[str, list[Any]]:
    by_entity: dict[str, list[Any]] = defaultdict(list)
    for chunk in tree.stream():
        by_entity[chunk.entity_path].append(chunk)
    return by_entity


def _frame_of(chunks: list[Any]) -> str | None:
    for chunk in chunks:
        batch = chunk.to_record_batch()
        if _FRAME in batch.schema.names:
            value = batch.column(_FRAME).to_pylist()[-1]
            return value[0] if isinstance(value, list) else value
    return None


def _moving_links(tree: Any, joint_names: Sequence[str]) -> set[str]:
    """The links below the controlled joints (they move with q)."""
    children: dict[str, list[str]] = defaultdict(list)
    for joint in tree.joints():
        children[joint.parent_link].append(joint.child_link)
    todo = [j.child_link for j in (tree.get_joint_by_name(n) for n in joint_names) if j is not None]
    moving: set[str] = set()
    while todo:
        link = todo.pop()
        if link not in moving:
            moving.add(link)
            todo.extend(children[link])
    return moving


def _rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _eye(tree: Any) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """A 3D view's eye for the URDF: the link origins at q = 0 (the joints' origins chained from
    the root), seen from the front right (+x, -y, a little above) at 1.3 times their extent."""
    by_parent: dict[str, list[Any]] = defaultdict(list)
    for joint in tree.joints():
        by_parent[joint.parent_link].append(joint)
    points = []
    todo = [(tree.root_link().name, np.eye(3), np.zeros(3))]
    while todo:
        link, rotation, origin = todo.pop()
        points.append(origin)
        for joint in by_parent[link]:
            todo.append((joint.child_link, rotation @ _rpy_matrix(*joint.origin_rpy),
                         origin + rotation @ np.asarray(joint.origin_xyz, dtype=float)))
    pts = np.array(points)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    center = (lo + hi) / 2.0
    extent = max(float(np.max(hi - lo)), 0.3)
    position = center + 1.3 * extent * np.array([0.75, -0.55, 0.35])
    return tuple(float(x) for x in position), tuple(float(x) for x in center)


def _mesh_item(entity: str, batch: Any, cell_m: float, rgba: tuple[int, int, int, int] | None) -> tuple[Any, int, int]:
    """The compact ``Mesh3D`` of an ``Asset3D`` chunk's mesh: (archetype, bytes before, bytes after)."""
    import rerun as rr

    blob = batch.column(_ASSET_BLOB).flatten().flatten().to_numpy(zero_copy_only=False).tobytes()  # one row
    media = batch.column(_ASSET_MEDIA).to_pylist()[-1] if _ASSET_MEDIA in batch.schema.names else None
    media = (media[0] if isinstance(media, list) else media) or "model/vnd.collada+xml"
    vertices, faces, own_color = _load_mesh(blob, media)
    positions, triangles, normals = simplify_mesh(vertices, faces, cell_m)
    if rgba is None:  # the URDF's material colour, else the mesh file's own
        albedo = batch.column(_ASSET_ALBEDO).to_pylist()[-1] if _ASSET_ALBEDO in batch.schema.names else None
        albedo = albedo[0] if isinstance(albedo, list) and albedo else albedo
        rgba = _u32_rgba(int(albedo)) if isinstance(albedo, int) else (own_color or (160, 160, 160, 255))
    mesh = rr.Mesh3D(vertex_positions=positions, triangle_indices=triangles, vertex_normals=normals,
                     albedo_factor=rgba)
    return mesh, len(blob), positions.nbytes + normals.nbytes + triangles.nbytes


def _recolored(chunk: Any, rgba: tuple[int, int, int, int]) -> Any:
    """``chunk`` with every ``<Archetype>:colors`` column set to ``rgba`` (a ghost's primitives)."""
    import pyarrow as pa
    from rerun.chunk import Chunk

    batch = chunk.to_record_batch()
    columns = [name for name in batch.schema.names if name.endswith(":colors")]
    if not columns:
        return chunk
    arrays = list(batch.columns)
    for name in columns:
        i = batch.schema.get_field_index(name)
        old = batch.column(i).to_pylist()
        arrays[i] = pa.array([[_rgba_u32(rgba)] * max(1, len(v or [])) for v in old], type=batch.schema.field(i).type)
    (new,) = Chunk.from_record_batch(pa.RecordBatch.from_arrays(arrays, schema=batch.schema))
    return new


def _build(urdf_path: Path, joint_names: tuple[str, ...]) -> RobotScene:
    from rerun.urdf import UrdfTree

    _resolve_packages()
    tree = UrdfTree.from_file_path(urdf_path)
    robot_entity = f"/{tree.name}"
    items: list[tuple[str, Any, Any]] = []
    before = after = 0
    for entity, chunks in _chunks_by_entity(tree).items():
        collision = "/collision_geometries/" in entity
        for chunk in chunks:
            batch = chunk.to_record_batch()
            if _ASSET_BLOB in batch.schema.names:
                mesh, b, a = _mesh_item(entity, batch, GHOST_CELL_M if collision else MESH_CELL_M, None)
                items.append(("log", entity, mesh))
                before, after = before + b, after + a
            else:
                items.append(("chunk", chunk, None))
    moving = _moving_links(tree, joint_names)
    ghost = UrdfTree.from_file_path(urdf_path, GOAL_GHOST, frame_prefix=GOAL_GHOST_FRAME_PREFIX,
                                    static_transform_entity_path=f"/{GOAL_GHOST}/tf_static")
    ghost_robot = f"/{GOAL_GHOST}/{tree.name}"
    for entity, chunks in _chunks_by_entity(ghost).items():
        if entity.startswith(f"{ghost_robot}/visual_geometries/"):
            frame = _frame_of(chunks) or ""
            if frame.removeprefix(GOAL_GHOST_FRAME_PREFIX) not in moving:
                continue
        elif entity.startswith(f"{ghost_robot}/"):
            continue  # the ghost's collision geometries: nothing to see
        for chunk in chunks:
            batch = chunk.to_record_batch()
            if _ASSET_BLOB in batch.schema.names:
                mesh, _b, a = _mesh_item(entity, batch, GHOST_CELL_M, GOAL_GHOST_RGBA)
                items.append(("log", entity, mesh))
                after += a
            else:
                items.append(("chunk", _recolored(chunk, GOAL_GHOST_RGBA), None))
    arm_joints, ghost_joints = [], []
    for j, name in enumerate(joint_names):
        joint, ghost_joint = tree.get_joint_by_name(name), ghost.get_joint_by_name(name)
        if joint is not None and joint.joint_type != "fixed":
            arm_joints.append((j, joint))
            if ghost_joint is not None:
                ghost_joints.append((j, ghost_joint))
    logger.info("3D scene of %s: meshes %.1f MB -> %.1f MB", urdf_path.name, before / 1e6, after / 1e6)
    return RobotScene(robot_entity, tree.root_link().name, arm_joints, ghost_joints, before, after, _eye(tree), items)


_lock = threading.Lock()


@functools.lru_cache(maxsize=8)
def _cached(urdf_path: Path, mtime_ns: int, joint_names: tuple[str, ...]) -> RobotScene:
    return _build(urdf_path, joint_names)


def robot_scene(urdf_path: Path | str, joint_names: Sequence[str]) -> RobotScene:
    """The scene of the URDF at ``urdf_path`` whose ``joint_names`` the rows move, built once per
    process (per file version and joint list). Raises what rerun's URDF loader or the mesh
    parser raise for a URDF they cannot read."""
    path = Path(urdf_path).resolve()
    with _lock:  # one build at a time: two writers asking at once share it
        return _cached(path, path.stat().st_mtime_ns, tuple(joint_names))
