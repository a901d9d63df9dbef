"""Estimate the Grub's inertia online while CT-MPC controls it (thesis Sec 4.1, Fig 4.1).

The Grub carries 3 lb at its link's centre of mass: the true inertia is 0.089 kg m^2, the
controller's model says 0.047. An estimator (least squares, recursive least squares or moving
horizon, Eq 4.1-4.7) fits I from the measured motion each tick and puts the estimate into the
MPC's model as it goes. Eq 4.1's right-hand side needs the gravity of the arm with the payload:
here the true arm's, as the thesis's estimates settling at the true value imply.

    python examples/grub_inertia.py [--estimator rls-mpc] [--duration 8]
"""

from __future__ import annotations

import argparse

import numpy as np

import plant
from controllers.registry import make_controller
from plant import Command
from plant.simulator import SimConfig, SimulatedPlant

RATE_HZ, HORIZON = 100.0, 30  # the thesis's rate for the estimators


def main(argv: list[str] | None = None) -> int:
    """Step the Grub by 30 deg every 2 s and print the inertia estimate as it converges."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--estimator", choices=("ls-mpc", "rls-mpc", "mhe-mpc"), default="rls-mpc")
    parser.add_argument("--duration", type=float, default=8.0, help="simulated seconds (default %(default)s)")
    args = parser.parse_args(argv)

    payload_kg = 3 * plant.LB_KG
    sim = SimulatedPlant.create("grub", payload_kg=payload_kg, config=SimConfig(payload_location="com"))
    truth = plant.load_model("grub", payload_kg=payload_kg, payload_location="com")
    nominal = plant.load_model("grub")  # what the controller is told: no payload
    ctl = make_controller(args.estimator, nominal, 1 / RATE_HZ, HORIZON, regression_model=truth)
    ctl.reset(sim.u)
    true_kg_m2 = float(truth.mass_matrix(np.zeros(1))[0, 0])

    print(f"{args.estimator}: model {ctl.estimate_kg_m2:.4f} kg m^2 at start, true {true_kg_m2:.4f}")
    for k in range(int(round(args.duration * RATE_HZ))):
        t = k / RATE_HZ
        sim.advance_to(t)
        goal = np.deg2rad([30.0 if int(t // 2.0) % 2 else 0.0])  # steps every 2 s
        sim.write(Command(ctl.step(sim.read().x, goal).u))
        if k % int(RATE_HZ) == 0:
            print(f"t = {t:4.1f} s: I = {ctl.estimate_kg_m2:.4f} kg m^2")
    error = abs(ctl.estimate_kg_m2 - true_kg_m2) / true_kg_m2
    print(f"final estimate {ctl.estimate_kg_m2:.4f} kg m^2, {100 * error:.1f} % from the truth")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
