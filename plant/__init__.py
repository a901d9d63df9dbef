"""softarm's plants: what is controlled.

Models (Pinocchio rigid-body dynamics plus actuation) for the three plants,
the simulator that integrates their true nonlinear dynamics, and the plant
interface that the simulator and the hardware bridge share. Knows physics and
I/O; knows nothing of controllers.

    >>> import plant
    >>> kl = plant.load_model("king-louie", payload_kg=3 * plant.LB_KG)
    >>> kl.n_joints, kl.n_states
    (4, 16)
"""

from plant.catalog import (
    LB_KG,
    PLANT_NAMES,
    UnknownPlantError,
    baxter_urdf_path,
    load_model,
    urdf_package_root,
)
from plant.impedance import ImpedanceArm, ImpedanceParams
from plant.interface import Command, Fault, InputKind, Measurement, Plant, PlantInfo, WriteStatus
from plant.model import ArmModel
from plant.pneumatic import PneumaticArm, PneumaticParams

__all__ = [
    "LB_KG",
    "PLANT_NAMES",
    "UnknownPlantError",
    "load_model",
    "baxter_urdf_path",
    "urdf_package_root",
    "ArmModel",
    "PneumaticArm",
    "PneumaticParams",
    "ImpedanceArm",
    "ImpedanceParams",
    "Command",
    "Fault",
    "InputKind",
    "Measurement",
    "Plant",
    "PlantInfo",
    "WriteStatus",
]
