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

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from plant.names import PLANT_NAMES

if TYPE_CHECKING:  # what the lazy attributes below are, for type checkers and IDEs
    from plant.catalog import UnknownPlantError, baxter_urdf_path, load_model, urdf_package_root
    from plant.impedance import ImpedanceArm, ImpedanceParams
    from plant.interface import Command, Fault, InputKind, Measurement, Plant, PlantInfo, WriteStatus
    from plant.model import ArmModel
    from plant.pneumatic import PneumaticArm, PneumaticParams
    from plant.units import LB_KG

_LAZY = {
    "plant.units": ("LB_KG",),
    "plant.catalog": ("UnknownPlantError", "load_model", "baxter_urdf_path", "urdf_package_root"),
    "plant.model": ("ArmModel",),
    "plant.pneumatic": ("PneumaticArm", "PneumaticParams"),
    "plant.impedance": ("ImpedanceArm", "ImpedanceParams"),
    "plant.interface": ("Command", "Fault", "InputKind", "Measurement", "Plant", "PlantInfo", "WriteStatus"),
}
_HOME = {name: module for module, names in _LAZY.items() for name in names}

__all__ = ["PLANT_NAMES", *_HOME]


def __getattr__(name: str) -> Any:
    """The package's names load their module on first use (PEP 562): ``import plant`` and
    :mod:`plant.names` stay free of numpy and Pinocchio until a model is asked for. A submodule
    (``plant.simulator``) is imported the same way."""
    if name.startswith("__"):  # dunders (doctest's __test__, ...) are never submodules
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module = _HOME.get(name)
    if module is not None:
        value = getattr(importlib.import_module(module), name)
    else:
        try:
            value = importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as err:
            if err.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    globals()[name] = value
    return value
