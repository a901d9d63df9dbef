"""The one list of softarm's controllers: names, what each is, where it runs.

Every list of controller names derives from :data:`CONTROLLERS`: the builders of
:mod:`controllers.registry`, the console's modes (:mod:`console.control`), the CLI's
``--controller`` choices, the enums of the HTTP API's OpenAPI document and the docs' table.
Adding a controller means one entry here and its case in :func:`controllers.registry.make_controller`.

Names are a contract (docs/architecture.md, "Contracts"). This module imports nothing but the
standard library, so that ``softarm --help`` lists the choices without loading numpy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = [
    "ADAPTIVE_NAMES",
    "CONTROLLERS",
    "CONTROLLER_NAMES",
    "ControllerEntry",
    "ESTIMATOR_NAMES",
    "Family",
    "LIVE_MODES",
    "OPEN_LOOP",
    "entry",
    "modes_for",
]

Family = Literal["linearized", "integrator", "nonlinear", "adaptive", "estimator"]
"""What a controller is built from: an MPC on one linearization (``linearized``), CT-MPC with
an integral shift of its goal (``integrator``), the nonlinear MPC (``nonlinear``), CT-MPC with an
adaptive law (``adaptive``; the name is also the law's), CT-MPC with the inertia estimated
online (``estimator``)."""


@dataclass(frozen=True)
class ControllerEntry:
    """One controller.

    Attributes:
        name: what the CLI, the API, experiment files and recordings call it.
        summary: one line for people (the docs, the CLI's help).
        family: what it is built from (:data:`Family`).
        thesis: where the thesis defines it ("ours" where it does not).
        plants: the plants it runs on (None: every plant).
        live: the console offers it as a mode (``nl-ctl`` is for experiments only: its step
            takes longer than a control period).
    """

    name: str
    summary: str
    family: Family
    thesis: str
    plants: tuple[str, ...] | None = None
    live: bool = True


CONTROLLERS: tuple[ControllerEntry, ...] = (
    ControllerEntry("ct-mpc", "MPC on the Coupling-Torque linearization", "linearized", "Sec 3.2, Eq 3.21-3.38"),
    ControllerEntry("fs-mpc", "MPC on the Fixed-State linearization", "linearized",
                    "Sec 3.2.2, Eq 3.8-3.9 / 3.16-3.17"),
    ControllerEntry("ts-mpc", "MPC on the Taylor-Series linearization", "linearized", "Sec 3.2, Eq 3.19"),
    ControllerEntry("integrator", "CT-MPC with an integral shift of its goal", "integrator",
                    "Sec 4.2.3 (the lab's baseline)"),
    ControllerEntry("lqr", "receding-horizon LQR on the CT linearization: CT-MPC's cost without its bounds, "
                    "the command clipped", "linearized", "ours (a baseline: what the constraints are worth)"),
    ControllerEntry("nl-ctl", "nonlinear MPC over the true model (Gauss-Newton SQP)", "nonlinear",
                    "Sec 3.4.3 (NL-CTL)", live=False),
    ControllerEntry("mrac-mpc", "CT-MPC with the thesis's MRAC law on a reference model", "adaptive",
                    "Sec 4.2, Eq 4.8-4.12"),
    ControllerEntry("mrac-direct", "CT-MPC with direct MRAC on the tracking error", "adaptive", "Eq 4.13"),
    ControllerEntry("composite-mpc", "CT-MPC with MRAC and recursive least squares combined", "adaptive", "ours"),
    ControllerEntry("ls-mpc", "CT-MPC with the Grub's inertia by least squares", "estimator", "Sec 4.1.1, Eq 4.2",
                    plants=("grub",)),
    ControllerEntry("rls-mpc", "CT-MPC with the Grub's inertia by recursive least squares", "estimator",
                    "Sec 4.1.1, Eq 4.4-4.7", plants=("grub",)),
    ControllerEntry("mhe-mpc", "CT-MPC with the Grub's inertia by moving-horizon estimation", "estimator",
                    "Sec 4.1.1, Eq 4.3", plants=("grub",)),
)

CONTROLLER_NAMES: tuple[str, ...] = tuple(c.name for c in CONTROLLERS)
ADAPTIVE_NAMES: tuple[str, ...] = tuple(c.name for c in CONTROLLERS if c.family == "adaptive")
ESTIMATOR_NAMES: tuple[str, ...] = tuple(c.name for c in CONTROLLERS if c.family == "estimator")

OPEN_LOOP = "open-loop"
"""The console's mode without a controller: the operator's slider pressures or q_des are held."""
LIVE_MODES: tuple[str, ...] = (OPEN_LOOP,) + tuple(c.name for c in CONTROLLERS if c.live)
"""Every mode the live console knows; a plant offers :func:`modes_for` of them."""


def entry(name: str) -> ControllerEntry:
    """The entry of controller ``name`` (ValueError naming the known ones)."""
    for c in CONTROLLERS:
        if c.name == name:
            return c
    raise ValueError(f"unknown controller {name!r}; known controllers: {', '.join(CONTROLLER_NAMES)}")


def modes_for(plant: str | None) -> tuple[str, ...]:
    """The console's modes on ``plant`` (None: every mode of every plant)."""
    return (OPEN_LOOP,) + tuple(c.name for c in CONTROLLERS
                                if c.live and (plant is None or c.plants is None or plant in c.plants))
