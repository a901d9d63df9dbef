"""The 3D scene of one plant in viser: the arm, its goal ghost, the payload and the end-effector trail.

:class:`ArmScene` owns the scene nodes of the plant the console shows:

- the arm from its URDF (``viser.extras.ViserUrdf``) at the measured joint angles;
- a translucent "goal" ghost of the same URDF at q_goal, so an operator sees
  where the controller is asked to go (and a pick-and-place script's next pose);
- the payload, when one is attached, as a sphere at the plant's payload frame
  (:attr:`plant.interface.PlantInfo.payload_frame`), sized as a steel ball of
  that mass (3 lb: 3.5 cm radius), so its appearance and disappearance show a
  script's grasp and release;
- the end effector's trail over the last few seconds, as line segments.

Cost: ``ViserUrdf.update_cfg`` takes about 6 ms a call, so the arm moves at
most at the viewer's scene rate (30 Hz) and only when q changed, and the ghost
at most at :data:`GHOST_RATE_HZ` and only when q_goal changed. Only the
viewer's own thread calls :meth:`ArmScene.update`.
"""

from __future__ import annotations

import collections
import math

import numpy as np
import viser
import yourdfpy
from viser.extras import ViserUrdf

from plant.interface import PlantInfo

__all__ = ["ArmScene", "GHOST_RATE_HZ", "TRAIL_SEGMENTS", "payload_radius_m"]

GHOST_RATE_HZ = 10.0
"""Most goal-ghost updates per second (each costs an ``update_cfg``)."""
TRAIL_SEGMENTS = 120
"""Segments of the end-effector trail (about 4 s at the 30 Hz scene rate)."""
_TRAIL_MIN_STEP_M = 0.002  # the trail grows only when the end effector moved this far
_GHOST_RGBA = (0.35, 0.65, 1.0, 0.3)
_PAYLOAD_RGB = (200, 60, 40)
_TRAIL_RGB = (255, 140, 0)
_STEEL_DENSITY_KG_M3 = 7850.0
_MOVED_RAD = 1e-5


def payload_radius_m(kg: float) -> float:
    """Radius of a steel sphere of mass ``kg`` (how the scene draws a payload), m."""
    return (3.0 * max(kg, 0.0) / (4.0 * math.pi * _STEEL_DENSITY_KG_M3)) ** (1.0 / 3.0)


class ArmScene:
    """The arm, its goal ghost, the payload sphere and the end-effector trail of one plant.

    Args:
        server: the viser server.
        urdf_model: the plant's viewer URDF (shared by the arm and the ghost: the
            end effector is read off it right after the arm's update).
        info: the plant's description (joint names, payload frame).
    """

    def __init__(self, server: viser.ViserServer, urdf_model: yourdfpy.URDF, info: PlantInfo) -> None:
        self._server = server
        self._urdf_model = urdf_model
        self.info = info
        # Own the root frames: removing one removes a whole robot in one go
        # (ViserUrdf.remove() removes children twice and warns).
        self.root = server.scene.add_frame("/robot", show_axes=False)
        self.urdf = ViserUrdf(server, urdf_model, root_node_name="/robot")
        self.ghost_root = server.scene.add_frame("/goal_ghost", show_axes=False)
        self.ghost = ViserUrdf(server, urdf_model, root_node_name="/goal_ghost", mesh_color_override=_GHOST_RGBA)
        actuated = list(self.urdf.get_actuated_joint_names())
        self.missing_joints = tuple(name for name in info.joint_names if name not in actuated)
        self.cfg_index = np.array([actuated.index(n) if n in actuated else -1 for n in info.joint_names])
        self.n_cfg = len(actuated)
        self._ee_link = self._payload_link(urdf_model, info.payload_frame)
        self._ee_offset = np.append(np.asarray(info.payload_offset_m, dtype=float), 1.0)
        self._payload: viser.IcosphereHandle | None = None
        self._payload_kg = 0.0
        self._trail_points: collections.deque[np.ndarray] = collections.deque(maxlen=TRAIL_SEGMENTS + 1)
        self._trail: viser.LineSegmentsHandle | None = None
        self._last_q: np.ndarray | None = None
        self._last_goal: np.ndarray | None = None
        self._next_ghost_s = 0.0
        self.end_effector_m: np.ndarray | None = None  # the payload frame's point, world, after the last update

    @staticmethod
    def _payload_link(urdf_model: yourdfpy.URDF, frame: str | None) -> str | None:
        """The URDF link the payload frame names (a joint's child link when it names a joint)."""
        if frame is None:
            return None
        if frame in urdf_model.link_map:
            return frame
        joint = urdf_model.joint_map.get(frame)
        return None if joint is None else joint.child

    def _cfg(self, q_rad: np.ndarray) -> np.ndarray:
        cfg = np.zeros(self.n_cfg)
        shown = self.cfg_index >= 0
        cfg[self.cfg_index[shown]] = q_rad[shown]
        return cfg

    def update(
        self, q_rad: np.ndarray, q_goal_rad: np.ndarray, payload_kg: float, now_s: float, *, force: bool = False
    ) -> None:
        """Move the arm to ``q_rad``, the ghost to ``q_goal_rad`` (rate-limited), draw the payload of
        ``payload_kg`` (none at 0) and extend the trail. Non-finite angles are not drawn."""
        q_rad = np.asarray(q_rad, dtype=float)
        moved = force or self._last_q is None or np.max(np.abs(q_rad - self._last_q), initial=0.0) >= _MOVED_RAD
        if moved and np.all(np.isfinite(q_rad)):
            self.urdf.update_cfg(self._cfg(q_rad))
            self._last_q = q_rad.copy()
            self.end_effector_m = self._end_effector()  # now, before the ghost moves the shared model
            self._extend_trail()
        self._update_payload(payload_kg)
        if self.end_effector_m is not None and self._payload is not None and moved:
            self._payload.position = tuple(float(v) for v in self.end_effector_m)
        goal = np.asarray(q_goal_rad, dtype=float)
        goal_moved = self._last_goal is None or np.max(np.abs(goal - self._last_goal), initial=0.0) >= _MOVED_RAD
        if (force or (goal_moved and now_s >= self._next_ghost_s)) and np.all(np.isfinite(goal)):
            self.ghost.update_cfg(self._cfg(goal))
            self._last_goal = goal.copy()
            self._next_ghost_s = now_s + 1.0 / GHOST_RATE_HZ

    def _end_effector(self) -> np.ndarray | None:
        """The payload frame's point in the world (the robot's root frame is the world's)."""
        if self._ee_link is None:
            return None
        try:
            T = self._urdf_model.get_transform(frame_to=self._ee_link, frame_from=self._urdf_model.base_link)
        except (KeyError, ValueError):
            return None
        return (np.asarray(T, dtype=float) @ self._ee_offset)[:3]

    def _update_payload(self, payload_kg: float) -> None:
        """Show, resize or hide the payload sphere when the payload changed."""
        kg = float(payload_kg) if math.isfinite(payload_kg) else 0.0
        if abs(kg - self._payload_kg) < 1e-9 and (self._payload is not None) == (kg > 0.0):
            return
        self._payload_kg = kg
        if self._payload is not None:
            self._payload.remove()
            self._payload = None
        if kg > 0.0 and self.end_effector_m is not None:
            self._payload = self._server.scene.add_icosphere(
                "/payload", radius=payload_radius_m(kg), color=_PAYLOAD_RGB,
                position=tuple(float(v) for v in self.end_effector_m), cast_shadow=False,
            )

    def _extend_trail(self) -> None:
        point = self.end_effector_m
        if point is None:
            return
        points = self._trail_points
        if points and np.linalg.norm(point - points[-1]) < _TRAIL_MIN_STEP_M:
            return
        points.append(point.copy())
        if len(points) < 2:
            return
        # A fixed number of segments (the oldest repeated while the trail is short), so the
        # node's colors never change shape: only its points are sent.
        path = np.array(points, dtype=np.float32)
        path = np.vstack([np.repeat(path[:1], TRAIL_SEGMENTS + 1 - len(path), axis=0), path])
        segments = np.stack([path[:-1], path[1:]], axis=1)
        if self._trail is None:
            self._trail = self._server.scene.add_line_segments(
                "/ee_trail", points=segments, colors=np.broadcast_to(
                    np.array(_TRAIL_RGB, dtype=np.uint8), segments.shape).copy(),
                thickness=3.0, thickness_units="screen",
            )
        else:
            self._trail.points = segments

    def clear_trail(self) -> None:
        """Forget the trail (after a reset, so no segment jumps across the scene)."""
        self._trail_points.clear()
        if self._trail is not None:
            self._trail.remove()
            self._trail = None

    def remove(self) -> None:
        """Remove every node of this plant from the scene."""
        self.clear_trail()
        if self._payload is not None:
            self._payload.remove()
            self._payload = None
        self.root.remove()
        self.ghost_root.remove()
