"""What every arm model offers: the base of the pneumatic and impedance arms.

An :class:`ArmModel` is the nonlinear continuous-time model ``xdot(x, u)`` of
one plant, built on a :class:`~plant.rigid_body.RigidBody`. The same class
serves as the ground truth inside the simulator and as the nominal model a
controller linearizes; the two are always separate instances (see
:meth:`ArmModel.copy`, :meth:`with_payload`, :meth:`perturbed`).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from plant.interface import InputKind
from plant.rigid_body import PayloadMount, RigidBody
from plant.units import LB_KG

__all__ = ["ArmModel", "validate_payload", "payload_limit_text", "PAYLOAD_TOLERANCE_KG"]

PAYLOAD_TOLERANCE_KG = 0.0005
"""How far above a plant's maximum payload a value is still taken (as the maximum), kg: half a
gram, the rounding of a figure given to three decimals, so that the thesis's "1.361 kg" for
its 3 lb (1.36077711 kg) is accepted."""


def payload_limit_text(max_payload_kg: float, first: str = "kg") -> str:
    """A maximum payload in words, exact to the display: ``"1.36078 kg (3.00 lb)"`` (``first``
    "kg") or ``"3.00 lb (1.36078 kg)"`` ("lb"). Six significant digits: the value printed is
    never below what is refused (the tolerance is far wider than the rounding)."""

    lb = max_payload_kg / LB_KG
    lb_text = f"{lb:.2f}" if abs(lb - round(lb, 2)) < 1e-9 else f"{lb:.6g}"
    kg_text = f"{max_payload_kg:.6g} kg"
    return f"{kg_text} ({lb_text} lb)" if first == "kg" else f"{lb_text} lb ({kg_text})"


def validate_payload(payload_kg: Any, max_payload_kg: float, plant: str) -> float:
    """``payload_kg`` as a float in ``0 .. max_payload_kg``, or a ValueError saying what is wrong.

    A number only (a bool, a string or None is refused, though Python's ``float`` would take
    them), finite and >= 0; a value at most :data:`PAYLOAD_TOLERANCE_KG` above the maximum is
    clipped to it, one further above is refused with the limit in kg and lb."""
    if isinstance(payload_kg, bool) or not isinstance(payload_kg, (int, float, np.integer, np.floating)):
        raise ValueError(f"payload_kg must be a number, got {payload_kg!r}")
    kg = float(payload_kg)
    if not math.isfinite(kg):
        raise ValueError(f"payload_kg must be finite, got {kg}")
    if kg < 0.0:
        raise ValueError(f"payload_kg must be >= 0, got {kg}")
    if kg > max_payload_kg + PAYLOAD_TOLERANCE_KG:
        raise ValueError(f"payload_kg {kg:.6g} exceeds {plant}'s maximum of {payload_limit_text(max_payload_kg)}")
    return min(kg, float(max_payload_kg))


class ArmModel(ABC):
    """Nonlinear model of one arm.

    Attributes:
        name: plant name.
        body: the rigid-body model (Pinocchio) of the controlled joints.
        params: the actuation parameters (a frozen dataclass).
        urdf_path: URDF used for the dynamics and the viewer.
        viewer_urdf_path: URDF for the 3D view (may contain more joints).
        payload_mount: where a payload attaches.
        max_payload_kg: the largest payload accepted.
        end_effector_frame: the URDF frame at the tip of the arm.
    """

    input_kind: ClassVar[InputKind]

    def __init__(
        self,
        name: str,
        body: RigidBody,
        params: Any,
        urdf_path: Path,
        payload_mount: PayloadMount,
        max_payload_kg: float,
        end_effector_frame: str,
        viewer_urdf_path: Path | None = None,
    ) -> None:
        self.name = name
        self.body = body
        self.params = params
        self.urdf_path = urdf_path
        self.viewer_urdf_path = viewer_urdf_path or urdf_path
        self.payload_mount = payload_mount
        self.max_payload_kg = max_payload_kg
        self.end_effector_frame = end_effector_frame

    # -- sizes and names ----------------------------------------------------
    @property
    def n_joints(self) -> int:
        return self.body.n_joints

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.body.joint_names

    @property
    @abstractmethod
    def n_states(self) -> int: ...

    @property
    @abstractmethod
    def n_inputs(self) -> int: ...

    @property
    @abstractmethod
    def input_names(self) -> tuple[str, ...]: ...

    @property
    def q_min_rad(self) -> np.ndarray:
        return self.body.q_min_rad

    @property
    def q_max_rad(self) -> np.ndarray:
        return self.body.q_max_rad

    @property
    @abstractmethod
    def u_min(self) -> np.ndarray: ...

    @property
    @abstractmethod
    def u_max(self) -> np.ndarray: ...

    @property
    def payload_kg(self) -> float:
        return self.body.payload_kg

    # -- rigid-body terms (Eq 3.1) ------------------------------------------
    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q), shape (n, n), kg m^2."""
        return self.body.mass_matrix(q)

    def coriolis_matrix(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """C(q, qd), shape (n, n), kg m^2 / s."""
        return self.body.coriolis_matrix(q, qd)

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """G(q), shape (n,), N m: joint torques that hold the links against gravity."""
        return self.body.gravity(q)

    def end_effector_position(self, q: np.ndarray) -> np.ndarray:
        """World position of :attr:`end_effector_frame`, m."""
        return self.body.frame_position(q, self.end_effector_frame)

    # -- dynamics -----------------------------------------------------------
    @abstractmethod
    def xdot(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Continuous nonlinear dynamics, ``xdot = f(x, u)``."""

    @abstractmethod
    def state_matrices(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The state-dependent coefficient form ``xdot = A(x) x + B(x) u + c(x)``
        (Eq 3.5 / 3.13): A (nx, nx), B (nx, nu), c (nx,). Evaluated at x and
        held, it is the Fixed-State model; ``A(x) x + B(x) u + c(x)`` equals
        :meth:`xdot` at that x exactly."""

    @abstractmethod
    def xdot_jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Analytic ``df/dx`` (nx, nx) and ``df/du`` (nx, nu) of :meth:`xdot`
        (Pinocchio's ABA derivatives), for the Taylor-Series linearization (Eq 3.19)."""

    @abstractmethod
    def rest_input(self) -> np.ndarray:
        """The input that holds the arm still at q = 0."""

    @abstractmethod
    def rest_state(self) -> np.ndarray:
        """The equilibrium state at q = 0 under :meth:`rest_input`."""

    @abstractmethod
    def mechanical_energy(self, x: np.ndarray, u: np.ndarray) -> float:
        """Stored mechanical energy, J, conserved by ``xdot`` without damping
        and with a constant input (kinetic + gravity + spring potential)."""

    def split_state(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(qd, q) views of a state vector ordered as in Eq 3.6 / 3.14."""
        n = self.n_joints
        return x[:n], x[n : 2 * n]

    # -- variants -----------------------------------------------------------
    def copy(self) -> "ArmModel":
        """An independent copy (own Pinocchio data; safe for another thread)."""
        new = copy.copy(self)
        new.body = self.body.copy()
        return new

    def with_payload(self, payload_kg: float) -> "ArmModel":
        """A copy carrying ``payload_kg`` at :attr:`payload_mount`."""
        kg = validate_payload(payload_kg, self.max_payload_kg, self.name)
        new = self.copy()
        new.body.set_payload(kg, self.payload_mount)
        return new

    def with_params(self, **changes: Any) -> "ArmModel":
        """A copy with some actuation parameters replaced (arrays broadcast to
        one value per joint), e.g. ``with_params(damping_nms_rad=0.0)``."""
        fields = {f.name for f in dataclasses.fields(self.params)}
        unknown = set(changes) - fields
        if unknown:
            raise ValueError(f"unknown {self.name} parameters {sorted(unknown)}; known: {sorted(fields)}")
        new = self.copy()
        new.params = self.params.replace(**changes)
        return new

    def with_joints(self, joints: tuple[str, ...]) -> "ArmModel":
        """A copy that keeps only ``joints`` (in the original order); every
        other joint is locked at 0 and its bodies merge into their parents.
        Built afresh from the URDF (apply :meth:`perturbed` or
        :meth:`with_mass_matrix_scale` afterwards: neither is kept)."""
        unknown = [j for j in joints if j not in self.joint_names]
        if unknown or not joints:
            raise ValueError(f"{self.name} has no joints {unknown}; its joints: {', '.join(self.joint_names)}")
        keep = [self.joint_names.index(j) for j in joints]
        if keep != sorted(keep):
            raise ValueError(f"list joints in kinematic order: {', '.join(self.joint_names)}")
        new = copy.copy(self)
        new.body = RigidBody(self.urdf_path, tuple(joints))
        new.params = self.params.subset(keep)
        new.body.set_payload(self.payload_kg, self.payload_mount)
        return new

    def perturbed(
        self, mass_scale: np.ndarray | float = 1.0, inertia_scale: np.ndarray | float = 1.0
    ) -> "ArmModel":
        """A copy whose link masses and inertias are scaled per link (Fig 3.4)."""
        new = self.copy()
        new.body.scale_links(np.asarray(mass_scale, float), np.asarray(inertia_scale, float))
        return new

    def with_mass_matrix_scale(self, scale: float) -> "ArmModel":
        """A copy whose joint-space mass matrix (and Coriolis matrix) is
        ``scale`` times this model's unscaled one, its gravity unchanged.

        The thesis gives its MPC model inertia values no rigid body has (Table
        4.1: 1 down to 0.001 kg m^2 for the Grub, whose link alone has 0.047)
        while the model keeps the links' gravity; see
        :meth:`RigidBody.set_mass_matrix_scale`. Raises ValueError for a
        non-finite or non-positive ``scale``.
        """
        new = self.copy()
        new.body.set_mass_matrix_scale(scale)
        return new

    def joint_inertia_scale(self, inertia_kg_m2: float) -> float:
        """The mass-matrix scale that gives this 1-DoF model the joint inertia
        ``inertia_kg_m2`` (M of a single revolute joint does not depend on q).

        Raises:
            ValueError: the model has more than one joint, or the inertia is
                not finite and > 0.
        """
        if self.n_joints != 1:
            raise ValueError(
                f"a joint inertia sets M of a 1-DoF model only; {self.name} has {self.n_joints} joints "
                "(use with_mass_matrix_scale)"
            )
        inertia = float(inertia_kg_m2)
        if not (math.isfinite(inertia) and inertia > 0.0):
            raise ValueError(f"inertia_kg_m2 must be finite and > 0, got {inertia_kg_m2!r}")
        scaled = float(self.body.mass_matrix(np.zeros(1))[0, 0])
        return inertia / (scaled / self.body.mass_matrix_scale)

    def with_joint_inertia(self, inertia_kg_m2: float) -> "ArmModel":
        """A copy of this 1-DoF model whose M equals ``inertia_kg_m2``, kg m^2,
        its gravity unchanged (thesis Table 4.1's 0.01 kg m^2 for the Grub, say).
        Raises ValueError as :meth:`joint_inertia_scale`."""
        return self.with_mass_matrix_scale(self.joint_inertia_scale(inertia_kg_m2))

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, n_joints={self.n_joints}, payload_kg={self.payload_kg:g})"
