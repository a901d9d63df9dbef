"""The three plants and their numbers: ``load_model(name, payload_kg)``.

Every number says where it comes from: "thesis" (Terry 2018), "URDF", or
"assumed (why)". docs/architecture.md ("Parameter sources") lists the ranges used for the assumed pneumatic
values (the same lab's later public models of similar joints): torque per
chamber pressure about 0.15 N m/kPa, pressure time constant 0.2-1.0 s,
stiffness 14-90 N m/rad, damping 1-5 N m s/rad.
"""

from __future__ import annotations

from importlib import metadata, resources
from pathlib import Path

import numpy as np

from plant.impedance import ImpedanceArm, ImpedanceParams
from plant.model import ArmModel, validate_payload
from plant.names import PLANT_NAMES
from plant.pneumatic import PneumaticArm, PneumaticParams
from plant.rigid_body import PayloadMount, RigidBody
from plant.units import LB_KG

__all__ = [
    "LB_KG",
    "PLANT_NAMES",
    "UnknownPlantError",
    "load_model",
    "baxter_urdf_path",
    "urdf_package_root",
]

P_MAX_KPA = 137.9  # thesis: chambers 0-20 psi gauge (20 psi = 137.9 kPa)
BAXTER_RIGHT_ARM = ("right_s0", "right_s1", "right_e0", "right_e1", "right_w0", "right_w1", "right_w2")


class UnknownPlantError(ValueError):
    """A plant name that softarm does not know."""

    def __init__(self, name: object) -> None:
        super().__init__(f"unknown plant {name!r}; known plants: {', '.join(PLANT_NAMES)}")
        self.name = name


def _own_urdf(filename: str) -> Path:
    return Path(str(resources.files("plant") / "urdf" / filename))


def urdf_package_root() -> Path:
    """The directory that ``package://example-robot-data/`` in the installed
    example-robot-data URDFs refers to (it holds ``robots/``)."""
    try:
        files = metadata.files("example-robot-data") or []
    except metadata.PackageNotFoundError:
        files = []
    for f in files:
        if f.name == "baxter.urdf":
            return Path(str(f.locate())).resolve().parents[3]
    raise FileNotFoundError("Baxter's URDF not found: install the 'example-robot-data' package")


def baxter_urdf_path() -> Path:
    """The manufacturer's Baxter URDF as shipped by example-robot-data."""
    return urdf_package_root() / "robots" / "baxter_description" / "urdf" / "baxter.urdf"


def _grub() -> PneumaticArm:
    urdf = _own_urdf("grub.urdf")
    params = PneumaticParams(
        stiffness_nm_rad=14.0,  # assumed (low end of 14-90: a light 1-DoF joint; +-85 deg at full pressure)
        damping_nms_rad=1.0,  # assumed (low end of 1-5: damping ratio ~0.6 bare, ~0.45 with 3 lb)
        gamma_plus_nm_kpa=0.15,  # assumed (docs/architecture.md: about 0.15 N m/kPa)
        gamma_minus_nm_kpa=0.15,  # assumed (symmetric chambers)
        alpha_plus_1_s=-4.0,  # assumed (time constant 0.25 s, within 0.2-1.0 s)
        alpha_minus_1_s=-4.0,  # assumed (as alpha+)
        beta_plus_1_s=4.0,  # assumed (= -alpha: unit steady-state gain, p -> p_des)
        beta_minus_1_s=4.0,  # assumed (as beta+)
        p_min_kpa=0.0,  # thesis (0 psi gauge)
        p_max_kpa=P_MAX_KPA,  # thesis (20 psi gauge)
        rest_pressure_kpa=35.0,  # assumed (a quarter of the range: some co-contraction at rest)
    )
    return PneumaticArm(
        name="grub",
        body=RigidBody(urdf, ("grub_joint",)),
        params=params,
        urdf_path=urdf,
        # thesis simulation: 3 lb at the link's CoM (0.089 kg m^2); the link's end
        # (grub_tip, 0.271 m) is the other useful place (see PAYLOAD_MOUNTS).
        payload_mount=GRUB_PAYLOAD_MOUNTS["com"],
        max_payload_kg=3 * LB_KG,  # thesis (the Grub moved a 3 lb payload)
        end_effector_frame="grub_tip",
    )


GRUB_PAYLOAD_MOUNTS = {
    "com": PayloadMount("grub_link", (0.0, 0.0, 0.17568357)),  # URDF (link CoM)
    "end": PayloadMount("grub_tip"),  # URDF (0.271 m from the joint)
}


def _king_louie() -> PneumaticArm:
    urdf = _own_urdf("king_louie_arm.urdf")
    joints = ("kl_shoulder_abduction", "kl_shoulder_flexion", "kl_elbow", "kl_wrist")
    params = PneumaticParams(
        # assumed (14-90 range, the shoulder stiffer: it carries the arm)
        stiffness_nm_rad=np.array([20.0, 20.0, 15.0, 14.0]),
        # assumed (1-5 range, low end, so that links 1-3 ring with damping ratios
        # 0.3-0.5; the wrist's 0.3 is below the range because its hand is light:
        # ratio 0.7 bare, 0.2 with 3 lb)
        damping_nms_rad=np.array([2.0, 2.0, 1.0, 0.3]),
        # assumed (about 0.15 N m/kPa; larger shoulder chambers, smaller wrist)
        gamma_plus_nm_kpa=np.array([0.20, 0.20, 0.15, 0.12]),
        gamma_minus_nm_kpa=np.array([0.20, 0.20, 0.15, 0.12]),
        alpha_plus_1_s=-4.0,  # assumed (time constant 0.25 s, within 0.2-1.0 s)
        alpha_minus_1_s=-4.0,
        beta_plus_1_s=4.0,  # assumed (= -alpha: unit steady-state gain)
        beta_minus_1_s=4.0,
        p_min_kpa=0.0,  # thesis (0 psi gauge)
        p_max_kpa=P_MAX_KPA,  # thesis (20 psi gauge)
        rest_pressure_kpa=35.0,  # assumed (a quarter of the range)
    )
    return PneumaticArm(
        name="king-louie",
        body=RigidBody(urdf, joints),
        params=params,
        urdf_path=urdf,
        payload_mount=PayloadMount("kl_hand_tip"),  # URDF (0.16 m past the wrist)
        max_payload_kg=3 * LB_KG,  # thesis ("three pounds is approximately the max payload")
        end_effector_frame="kl_hand_tip",
    )


def _baxter() -> ImpedanceArm:
    urdf = baxter_urdf_path()
    params = ImpedanceParams(
        # assumed: the thesis gives no values. Stiffness for open-loop natural
        # frequencies of about 10 rad/s (1.6 Hz) at q = 0, the speed its Fig 3.2
        # and Table 3.2 imply (rise times near 0.1 s under MPC with a 0.1 s
        # horizon), far below Baxter's own position-control stiffness.
        kp_nm_rad=np.array([400.0, 350.0, 15.0, 80.0, 5.0, 10.0, 4.0]),
        # assumed: damping ratios about 0.1 at q = 0 ("very low, causing the arm
        # to be intentionally underdamped", Sec 3.1.1).
        kd_nms_rad=np.array([8.4, 7.0, 0.25, 1.6, 0.1, 0.19, 0.08]),
    )
    return ImpedanceArm(
        name="baxter",
        body=RigidBody(urdf, BAXTER_RIGHT_ARM),
        params=params,
        urdf_path=urdf,
        payload_mount=PayloadMount("right_endpoint"),  # URDF (the gripper's end point)
        max_payload_kg=2.2,  # assumed (Rethink Robotics' published payload for Baxter)
        end_effector_frame="right_endpoint",
    )


_BUILDERS = {"grub": _grub, "king-louie": _king_louie, "baxter": _baxter}
_CACHE: dict[str, ArmModel] = {}


def load_model(
    name: str,
    payload_kg: float = 0.0,
    payload_location: str | None = None,
    joints: tuple[str, ...] | None = None,
) -> ArmModel:
    """The nominal model of plant ``name`` with a payload of ``payload_kg``.

    Args:
        name: "grub", "king-louie" or "baxter".
        payload_kg: a point-mass payload at the end effector (for the Grub, at
            the link's CoM by default, as in the thesis's simulation).
        payload_location: the Grub only: "com" (default) or "end" of the link.
        joints: keep only these joints (URDF names, e.g. Baxter's first three
            for the thesis's 3-link simulations); the others are locked at 0.

    Returns a fresh, independent model each call (own Pinocchio data).

    Raises:
        UnknownPlantError: for an unknown name (a ValueError).
        ValueError: for a negative, non-finite or too large payload, or an
            unknown payload location.
    """
    if not isinstance(name, str) or name not in _BUILDERS:
        raise UnknownPlantError(name)
    if name not in _CACHE:  # parse each URDF once; hand out copies
        _CACHE[name] = _BUILDERS[name]()
    model = _CACHE[name].copy() if joints is None else _CACHE[name].with_joints(tuple(joints))
    if payload_location is not None:
        if name != "grub":
            raise ValueError(f"payload_location applies to the grub only, not {name}")
        if payload_location not in GRUB_PAYLOAD_MOUNTS:
            raise ValueError(f"payload_location must be one of {sorted(GRUB_PAYLOAD_MOUNTS)}, got {payload_location!r}")
        model.payload_mount = GRUB_PAYLOAD_MOUNTS[payload_location]
    kg = validate_payload(payload_kg, model.max_payload_kg, name)
    return model.with_payload(kg) if kg > 0 else model
