"""The arm in a recording's 3D view (console.recording_scene): meshes simplified by vertex
clustering keep their shape within a cell and stay renderable (no degenerate or repeated
triangles, unit normals pointing out), Baxter's 31 MB of Collada meshes become a few MB in the
file with no Asset3D blob left, and the goal ghost is the arm's moving links only, in the
ghost's translucent blue."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from conftest import rrd_entities

from console.recording_layout import (
    GOAL_GHOST,
    GOAL_GHOST_FRAME_PREFIX,
    GOAL_GHOST_RGBA,
)
from console.recording_scene import (
    GHOST_CELL_M,
    MESH_CELL_M,
    robot_scene,
    simplify_mesh,
)

KING_LOUIE_JOINTS = ("kl_shoulder_abduction", "kl_shoulder_flexion", "kl_elbow", "kl_wrist")
GHOST_U32 = (GOAL_GHOST_RGBA[0] << 24) | (GOAL_GHOST_RGBA[1] << 16) | (GOAL_GHOST_RGBA[2] << 8) | GOAL_GHOST_RGBA[3]


# -- simplify_mesh on its own --------------------------------------------------------


def _random_rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _sphere(subdivisions: int = 5, radius: float = 0.1, seed: int | None = None):
    """An icosphere (10242 vertices at 5 subdivisions), optionally turned and moved off the
    origin so that the cells do not line up with it."""
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    v, center = np.asarray(s.vertices), np.zeros(3)
    if seed is not None:
        center = np.array([1.23, -0.45, 0.87])
        v = v @ _random_rotation(seed).T + center
    return v, np.asarray(s.faces), center


def _check_renderable(positions: np.ndarray, triangles: np.ndarray, normals: np.ndarray) -> None:
    """What rerun needs to draw a mesh right: the dtypes and shapes Mesh3D stores, indices in
    range, every vertex used, no triangle with a repeated corner or of zero area, no triangle
    twice (in either winding), unit normals."""
    assert positions.dtype == np.float32 and normals.dtype == np.float32 and triangles.dtype == np.uint32
    assert positions.ndim == 2 and positions.shape[1] == 3 and normals.shape == positions.shape
    assert triangles.ndim == 2 and triangles.shape[1] == 3
    assert len(triangles) > 0
    assert int(triangles.max()) < len(positions)
    assert len(np.unique(triangles)) == len(positions), "a vertex no triangle uses"
    t = triangles.astype(np.int64)
    assert np.all((t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 0] != t[:, 2])), "a degenerate triangle"
    p = positions.astype(np.float64)[t]
    areas = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    assert areas.min() > 0.0, "a triangle of zero area"
    assert len(np.unique(np.sort(t, axis=1), axis=0)) == len(t), "a triangle twice"
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)


@pytest.mark.parametrize("seed", [None, 7], ids=["at-origin", "turned-and-moved"])
def test_a_fine_sphere_gets_fewer_vertices_and_keeps_its_shape_within_a_cell(seed) -> None:
    vertices, faces, center = _sphere(seed=seed)
    cell = MESH_CELL_M
    positions, triangles, normals = simplify_mesh(vertices, faces, cell)
    print(f"sphere: {len(vertices)} vertices, {len(faces)} triangles -> {len(positions)}, {len(triangles)}")
    assert len(positions) < 0.6 * len(vertices)  # 10242 -> about 4100 at a 6 mm cell
    assert len(triangles) < 0.6 * len(faces)
    _check_renderable(positions, triangles, normals)
    p = positions.astype(np.float64)
    within = cell * np.sqrt(3.0)  # a merged vertex is the mean of its cell's: within the cell's diagonal
    # every new vertex near the original points and on the original surface (the sphere)
    assert cKDTree(vertices).query(p)[0].max() <= within
    assert np.abs(np.linalg.norm(p - center, axis=1) - 0.1).max() <= within
    # and nothing of the surface lost: every original vertex near a new one
    assert cKDTree(p).query(vertices)[0].max() <= within
    # the bounding box within a cell
    assert np.abs(p.min(axis=0) - vertices.min(axis=0)).max() <= cell
    assert np.abs(p.max(axis=0) - vertices.max(axis=0)).max() <= cell
    # (almost) closed: vertex clustering does not keep the topology, but a hole where a cell's
    # triangles fold over is rare (measured: 0 to 4 edges of one triangle only, of 12 400)
    edges = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]).astype(np.int64),
                    axis=1)
    _edges, uses = np.unique(edges, axis=0, return_counts=True)
    assert (uses == 1).sum() <= 1e-3 * len(uses)
    # the same area within 2%
    mesh = trimesh.Trimesh(p, triangles.astype(np.int64), process=False)
    assert mesh.area == pytest.approx(4 * np.pi * 0.1 ** 2, rel=0.02)
    # the winding is kept: the normals point out of the sphere, so it is lit from outside
    outward = (p - center) / np.linalg.norm(p - center, axis=1, keepdims=True)
    assert np.einsum("ij,ij->i", normals.astype(np.float64), outward).min() > 0.95


def test_a_finely_tessellated_box_keeps_its_corners_within_a_cell() -> None:
    box = trimesh.creation.box(extents=(0.30, 0.20, 0.10))
    for _ in range(5):
        box = box.subdivide()  # 6146 vertices, on the faces of the box
    vertices, faces = np.asarray(box.vertices), np.asarray(box.faces)
    positions, triangles, normals = simplify_mesh(vertices, faces, MESH_CELL_M)
    assert len(positions) < len(vertices)
    _check_renderable(positions, triangles, normals)
    p = positions.astype(np.float64)
    assert cKDTree(vertices).query(p)[0].max() <= MESH_CELL_M * np.sqrt(3.0)
    assert np.abs(p.min(axis=0) - vertices.min(axis=0)).max() <= MESH_CELL_M
    assert np.abs(p.max(axis=0) - vertices.max(axis=0)).max() <= MESH_CELL_M
    for corner in trimesh.creation.box(extents=(0.30, 0.20, 0.10)).vertices:  # the corners stay
        assert np.linalg.norm(p - corner, axis=1).min() <= MESH_CELL_M * np.sqrt(3.0)


def test_a_mesh_coarser_than_a_cell_is_kept_as_it_is() -> None:
    box = trimesh.creation.box(extents=(0.30, 0.20, 0.10))  # 8 corners, 12 triangles, 10 cm apart
    positions, triangles, normals = simplify_mesh(box.vertices, box.faces, 0.001)
    _check_renderable(positions, triangles, normals)
    assert len(positions) == 8 and len(triangles) == 12
    got = {tuple(np.round(x, 6)) for x in positions[triangles.astype(np.int64)].reshape(-1, 3)}
    assert got == {tuple(np.round(x, 6)) for x in np.asarray(box.vertices, dtype=np.float32)}
    # the same triangles with the same winding, corner for corner
    want = {tuple(map(tuple, np.round(np.roll(tri, -int(np.argmin([tuple(c) for c in tri])), axis=0), 6)))
            for tri in np.asarray(box.vertices)[np.asarray(box.faces)]}
    have = {tuple(map(tuple, np.round(np.roll(tri, -int(np.argmin([tuple(c) for c in tri])), axis=0), 6)))
            for tri in positions.astype(np.float64)[triangles.astype(np.int64)]}
    assert len(want) == 12 and have == want


def test_repeated_triangles_and_unused_vertices_go() -> None:
    """A triangle listed twice (either winding) is drawn once, vertices no triangle uses are
    dropped, also with two million and more cells (simplify_mesh's other way of finding
    repeated triangles)."""
    vertices, faces, _c = _sphere(subdivisions=3)
    once = simplify_mesh(vertices, faces, 0.004)
    doubled = simplify_mesh(vertices, np.concatenate([faces, faces[:, ::-1], faces[::3]]), 0.004)
    for a, b in zip(once, doubled):
        np.testing.assert_array_equal(a, b)
    # 2.1 million stray points, 1 cm apart, far from the sphere: every one its own cell
    grid = np.stack(np.unravel_index(np.arange(2_100_000), (150, 150, 94)), axis=1) * 0.01 + 5.0
    many = simplify_mesh(np.concatenate([vertices, grid]), np.concatenate([faces, faces[:, ::-1]]), 0.004)
    for a, b in zip(once, many):
        np.testing.assert_allclose(a, b, atol=1e-6)
    assert many[1].dtype == np.uint32 and len(many[0]) == len(once[0])


def test_an_empty_mesh_gives_empty_arrays() -> None:
    for vertices, faces in ((np.zeros((0, 3)), np.zeros((0, 3), dtype=int)),
                            (np.zeros((5, 3)), np.zeros((0, 3), dtype=int)),
                            (np.zeros((0, 3)), np.array([[0, 1, 2]]))):
        positions, triangles, normals = simplify_mesh(vertices, faces, MESH_CELL_M)
        assert positions.shape == (0, 3) and positions.dtype == np.float32
        assert triangles.shape == (0, 3) and triangles.dtype == np.uint32
        assert normals.shape == (0, 3) and normals.dtype == np.float32


def test_a_mesh_smaller_than_a_cell_vanishes_without_error() -> None:
    vertices, faces, _c = _sphere(subdivisions=2, radius=0.001)  # 2 mm across, one or a few cells of 6 mm
    positions, triangles, normals = simplify_mesh(vertices + 0.525, faces, 0.05)
    assert positions.shape == (0, 3) and triangles.shape == (0, 3) and normals.shape == (0, 3)


# -- the robots' scenes ----------------------------------------------------------------




def _column(batches: list, name: str):
    """The last value of column ``name`` among ``batches`` (None when none has it)."""
    for batch in reversed(batches):
        if name in batch.schema.names:
            return batch.column(name).to_pylist()[-1]
    return None


def _write_scene(scene, path: Path) -> Path:
    import rerun as rr

    rec = rr.RecordingStream(application_id="softarm-test", recording_id=path.stem)
    rec.save(str(path))
    scene.log(rec)
    rec.flush()
    rec.disconnect()
    return path


@pytest.fixture(scope="module")
def baxter(tmp_path_factory):
    """Baxter's scene (built once: its meshes take about 2 s), logged into a file, and the
    entities rerun's own URDF loader gives for it."""
    from rerun.urdf import UrdfTree

    from plant.catalog import BAXTER_RIGHT_ARM, baxter_urdf_path

    urdf = baxter_urdf_path()
    scene = robot_scene(urdf, BAXTER_RIGHT_ARM)
    path = _write_scene(scene, tmp_path_factory.mktemp("scene") / "baxter.rrd")
    loader = {c.entity_path for c in UrdfTree.from_file_path(urdf).stream()}  # robot_scene set ROS_PACKAGE_PATH
    return scene, path, rrd_entities(path), loader


def test_baxter_s_meshes_are_logged_compactly(baxter) -> None:
    scene, path, entities, _loader = baxter
    size = path.stat().st_size
    print(f"Baxter: meshes {scene.mesh_bytes_before / 1e6:.2f} MB -> {scene.mesh_bytes_after / 1e6:.2f} MB "
          f"({scene.mesh_bytes_before / scene.mesh_bytes_after:.1f}x), file {size / 1e6:.2f} MB")
    assert scene.mesh_bytes_before > 20e6  # the Collada files rerun's loader would log (31 MB)
    assert scene.mesh_bytes_after * 5 < scene.mesh_bytes_before  # measured: about 10x smaller
    assert size < 6e6  # measured: 3.2 MB (it was about 17 MB with the loader's Asset3D)
    assert size < 2 * scene.mesh_bytes_after  # the file holds the meshes once
    columns = {name for batches in entities.values() for batch in batches for name in batch.schema.names}
    assert not any(name.startswith("Asset3D:") for name in columns)
    assert "Mesh3D:vertex_positions" in columns


def test_baxter_s_scene_keeps_every_geometry_of_the_urdf(baxter) -> None:
    scene, _path, entities, loader = baxter
    assert scene.robot_entity == "/baxter" and scene.root_frame == "base"
    mine = {e for e in entities if e == scene.robot_entity or e.startswith(scene.robot_entity + "/")}
    assert mine == {e for e in loader if e == scene.robot_entity or e.startswith(scene.robot_entity + "/")}
    assert "/tf_static" in entities  # the URDF's fixed transforms, as the loader logs them
    meshes = {e: b for e, b in entities.items() if _column(b, "Mesh3D:vertex_positions") is not None}
    assert len(meshes) > 30
    for entity, batches in meshes.items():
        positions = np.array(_column(batches, "Mesh3D:vertex_positions"), dtype=np.float64)
        triangles = np.array(_column(batches, "Mesh3D:triangle_indices"), dtype=np.int64)
        normals = np.array(_column(batches, "Mesh3D:vertex_normals"), dtype=np.float64)
        assert len(positions) and len(triangles) and int(triangles.max()) < len(positions), entity
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-4, err_msg=entity)
        extent = float(np.max(positions.max(axis=0) - positions.min(axis=0)))
        assert 0.005 < extent < 1.5, (entity, extent)  # in metres, a part of a 1.9 m robot
        assert _column(batches, "CoordinateFrame:frame") is not None, entity  # placed in its link
    print(f"Baxter: {len(meshes)} meshes, {sum(len(_column(b, 'Mesh3D:vertex_positions')) for b in meshes.values())} "
          "vertices")


def test_baxter_s_arm_joints_and_goal_ghost(baxter) -> None:
    from plant.catalog import BAXTER_RIGHT_ARM

    scene, _path, entities, _loader = baxter
    assert [j for j, _joint in scene.arm_joints] == list(range(len(BAXTER_RIGHT_ARM)))
    assert [joint.name for _j, joint in scene.arm_joints] == list(BAXTER_RIGHT_ARM)
    assert [joint.name for _j, joint in scene.ghost_joints] == list(BAXTER_RIGHT_ARM)
    assert scene.has_ghost
    ghost = {e: b for e, b in entities.items() if e.startswith(f"/{GOAL_GHOST}/")}
    visuals = {e: b for e, b in ghost.items() if e.startswith(f"/{GOAL_GHOST}/baxter/visual_geometries/")}
    links = {e.split("/")[4] for e in visuals}
    print(f"ghost links: {sorted(links)}")
    # the right arm below right_s0 only: not the torso, head, pedestal or the left arm
    assert {"right_upper_shoulder", "right_lower_elbow", "right_wrist", "r_gripper_l_finger"} <= links
    assert all(link.startswith(("right_", "r_gripper")) for link in links), links
    assert not any("/collision_geometries/" in e for e in ghost)
    for entity, batches in visuals.items():
        frame = _column(batches, "CoordinateFrame:frame")
        frame = frame[0] if isinstance(frame, list) else frame
        assert frame.startswith(GOAL_GHOST_FRAME_PREFIX), (entity, frame)  # moves with the ghost's joints
        colors = [v for b in batches for name in b.schema.names
                  if name.endswith((":colors", ":albedo_factor")) for v in b.column(name).to_pylist()]
        assert colors and all(c == [GHOST_U32] for c in colors), (entity, colors)  # translucent blue
    root = ghost[f"/{GOAL_GHOST}/root"]  # the ghost stands where the arm stands
    assert _column(root, "Transform3D:parent_frame") in ("base", ["base"])
    assert _column(root, "Transform3D:child_frame") in (GOAL_GHOST_FRAME_PREFIX + "base",
                                                        [GOAL_GHOST_FRAME_PREFIX + "base"])
    # the arm keeps its own colours; the ghost's meshes are coarser than the arm's
    arm_wrist = _column(entities["/baxter/visual_geometries/right_wrist/visual_0"], "Mesh3D:albedo_factor")
    assert arm_wrist != [GHOST_U32]
    ghost_wrist = entities[f"/{GOAL_GHOST}/baxter/visual_geometries/right_wrist/visual_0"]
    assert (len(_column(ghost_wrist, "Mesh3D:vertex_positions"))
            < len(_column(entities["/baxter/visual_geometries/right_wrist/visual_0"], "Mesh3D:vertex_positions")))
    assert GHOST_CELL_M > MESH_CELL_M


def test_baxter_s_scene_is_built_once_per_process(baxter) -> None:
    from plant.catalog import BAXTER_RIGHT_ARM, baxter_urdf_path

    scene = baxter[0]
    assert robot_scene(baxter_urdf_path(), BAXTER_RIGHT_ARM) is scene
    assert robot_scene(str(baxter_urdf_path()), list(BAXTER_RIGHT_ARM)) is scene


def test_king_louie_s_primitives_and_ghost(tmp_path: Path) -> None:
    """King Louie's URDF has no meshes, only a box and cylinders: they are logged as they are,
    and its ghost is the four moving links, recoloured."""
    from plant.catalog import _own_urdf

    scene = robot_scene(_own_urdf("king_louie_arm.urdf"), KING_LOUIE_JOINTS)
    assert scene.mesh_bytes_before == 0 and scene.mesh_bytes_after == 0
    assert scene.robot_entity == "/king_louie_arm" and scene.root_frame == "kl_torso"
    assert [joint.name for _j, joint in scene.arm_joints] == list(KING_LOUIE_JOINTS)
    assert scene.has_ghost
    path = _write_scene(scene, tmp_path / "king-louie.rrd")
    assert path.stat().st_size < 1e6
    entities = rrd_entities(path)
    arm = {e.split("/")[3] for e in entities if e.startswith("/king_louie_arm/visual_geometries/")}
    ghost = {e.split("/")[4]: b for e, b in entities.items()
             if e.startswith(f"/{GOAL_GHOST}/king_louie_arm/visual_geometries/")}
    assert arm == {"kl_torso", "kl_shoulder", "kl_upper_arm", "kl_forearm", "kl_hand"}
    assert set(ghost) == arm - {"kl_torso"}  # the torso does not move
    for link, batches in ghost.items():
        assert _column(batches, "Cylinders3D:colors") == [GHOST_U32], link
    torso = _column(entities["/king_louie_arm/visual_geometries/kl_torso/visual_0"], "Boxes3D:colors")
    assert torso and torso != [GHOST_U32]  # the arm's own colours stay
    assert f"/{GOAL_GHOST}/root" in entities and f"/{GOAL_GHOST}/tf_static" in entities


def test_a_urdf_that_cannot_be_read_raises(tmp_path: Path) -> None:
    bad = tmp_path / "broken.urdf"
    bad.write_text("<robot name='x'><link")
    with pytest.raises(Exception):  # noqa: B017 - the recorder logs whatever the loader raises
        robot_scene(bad, ("j",))
    with pytest.raises(FileNotFoundError):
        robot_scene(tmp_path / "missing.urdf", ("j",))
