"""Run Coupling-Torque MPC on a Baxter sub-arm against the simulator.

The thesis's Baxter simulation (Sec 3.3): the first three joints of the right arm (the others
locked at zero), 300 Hz, horizon T_c = 30, the thesis's weights (Table 3.1); a 20 deg step on
every joint. The controller has its own nominal model; the simulator integrates the true one.

    python examples/ct_mpc_baxter.py [--duration 3] [--method ct|fs|ts]
"""

from __future__ import annotations

import argparse

import numpy as np

import plant
from controllers.metrics import step_metrics
from controllers.mpc import LinearizedMPC
from plant import Command
from plant.simulator import SimulatedPlant

JOINTS = ("right_s0", "right_s1", "right_e0")
RATE_HZ, HORIZON = 300.0, 30


def main(argv: list[str] | None = None) -> int:
    """Step the sub-arm by 20 deg under the chosen MPC and print its step metrics."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=3.0, help="simulated seconds (default %(default)s)")
    parser.add_argument("--method", choices=("ct", "fs", "ts"), default="ct", help="the linearization")
    args = parser.parse_args(argv)

    sim = SimulatedPlant.create("baxter", joints=JOINTS)
    model = plant.load_model("baxter", joints=JOINTS)  # the controller's own nominal model
    ctl = LinearizedMPC(model, args.method, dt_s=1 / RATE_HZ, horizon=HORIZON)
    ctl.reset(sim.u)
    goal = np.deg2rad([20.0, 20.0, 20.0])

    n = int(round(args.duration * RATE_HZ))
    t, q, q_goal = np.empty(n), np.empty((n, 3)), np.empty((n, 3))
    for k in range(n):
        sim.advance_to(k / RATE_HZ)
        m = sim.read()
        t[k], q[k], q_goal[k] = m.t_s, m.q_rad, goal if k else m.q_rad  # the step at t = 0
        sim.write(Command(ctl.step(m.x, goal).u))

    for link, metrics in step_metrics(t, q, q_goal).items():
        print(f"{args.method.upper()}-MPC link {link} ({JOINTS[link - 1]}): RMS {metrics.rms_error_deg:.2f} deg, "
              f"rise 95% {metrics.rise_time_95_s:.3f} s, overshoot {metrics.overshoot_pct:.1f} %, "
              f"q_goal error {metrics.goal_error_deg:.2f} deg")
    print(f"final q: {np.rad2deg(q[-1]).round(2)} deg (goal 20 deg each)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
