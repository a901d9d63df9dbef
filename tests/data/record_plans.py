"""Record closed loops of the MPC controllers as a replay fixture (tests/test_lean_step.py).

Each scenario runs a controller against the reference simulator and stores, per
tick, the measured state, the goal and the input the controller applied, and
every ``PLAN_EVERY``-th tick (and every ``BINDING_EVERY``-th tick on which a bound
binds) its whole plan. The committed ``recorded_plans.npz`` was made by running
this file at commit bf85f80, *before* the lean CT step replaced the general one
(the general path: ``model.state_matrices`` + a full augmented exponential +
``decouple`` + ``lq_unconstrained`` + ``condense`` + ``daqp.solve``), so the
replay test holds today's step to the plans of that one. Re-running it records
the current implementation: do so only on purpose.

    .venv/bin/python tests/data/record_plans.py tests/data/recorded_plans.npz
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

import plant
from controllers.registry import make_controller
from plant import Command
from plant.catalog import BAXTER_RIGHT_ARM
from plant.simulator import SimulatedPlant

PLAN_EVERY = 15  # a whole plan is kept every PLAN_EVERY-th tick, and every BINDING_EVERY-th tick that binds
BINDING_EVERY = 5

# name: (plant, sub-arm joints, controller, rate_hz, horizon, controlled joints, true payload kg,
#        goal amplitude deg, goal links (0-based), hold_s, ticks)
SCENARIOS = {
    "baxter-ct": ("baxter", None, "ct-mpc", 200.0, 20, None, 0.0, 30.0, tuple(range(7)), 0.75, 300),
    "baxter4-fs": ("baxter", BAXTER_RIGHT_ARM[:4], "fs-mpc", 200.0, 20, None, 0.0, 30.0, (0, 1, 2, 3), 0.25, 100),
    "baxter4-ts": ("baxter", BAXTER_RIGHT_ARM[:4], "ts-mpc", 200.0, 20, None, 0.0, 30.0, (0, 1, 2, 3), 0.25, 100),
    "grub-ct": ("grub", None, "ct-mpc", 100.0, 20, None, 0.0, 120.0, (0,), 0.5, 150),
    "king-louie-ct": ("king-louie", None, "ct-mpc", 300.0, 35, None, 0.0, 60.0, (1, 2, 3), 0.5, 240),
    "king-louie-composite": ("king-louie", None, "composite-mpc", 300.0, 35, (1, 2, 3), 3 * plant.LB_KG, 60.0,
                             (1, 2, 3), 0.5, 240),
    "king-louie-mrac": ("king-louie", None, "mrac-mpc", 300.0, 35, (1, 2, 3), 3 * plant.LB_KG, 60.0, (1, 2, 3), 0.5,
                        240),
    "king-louie-direct": ("king-louie", None, "mrac-direct", 300.0, 35, (1, 2, 3), 3 * plant.LB_KG, 60.0, (1, 2, 3),
                          0.5, 150),
}


def goal_at(k: int, rate_hz: float, n: int, links: tuple[int, ...], amplitude_deg: float, hold_s: float) -> np.ndarray:
    """Alternating steps: +amplitude, then -amplitude (Baxter) or back to 0 (the pneumatic arms)."""
    phase = (k // int(round(hold_s * rate_hz))) % 2
    goal = np.zeros(n)
    goal[list(links)] = np.deg2rad(amplitude_deg) * ((1.0 if phase == 0 else -1.0) if n == 7 else float(phase == 0))
    return goal


def record(name: str) -> dict[str, np.ndarray]:
    plant_name, sub, ctl_name, rate, horizon, joints, payload, amp, links, hold, ticks = SCENARIOS[name]
    sim = SimulatedPlant.create(plant_name, payload_kg=payload, joints=sub)
    model = plant.load_model(plant_name, joints=sub)
    ctl = make_controller(ctl_name, model, 1.0 / rate, horizon, joints=joints)
    ctl.reset(sim.u)
    xs, goals, us, plans, plan_ticks, binding = [], [], [], [], [], []
    for k in range(ticks):
        sim.advance_to(k / rate)
        x = sim.read().x
        goal = goal_at(k, rate, model.n_joints, links, amp, hold)
        out = ctl.step(x, goal)
        sim.write(Command(out.u))
        xs.append(x)
        goals.append(goal)
        us.append(out.u)
        binding.append(~out.plan.unconstrained)
        if k % PLAN_EVERY == 0 or (binding[-1].any() and k % BINDING_EVERY == 0):
            plans.append(out.plan.u)
            plan_ticks.append(k)
    return {
        f"{name}/x": np.array(xs), f"{name}/goal": np.array(goals), f"{name}/u": np.array(us),
        f"{name}/plans": np.array(plans), f"{name}/plan_ticks": np.array(plan_ticks),
        f"{name}/binding": np.array(binding),
    }


def main(path: str) -> None:
    arrays: dict[str, np.ndarray] = {}
    for name in SCENARIOS:
        arrays.update(record(name))
        binding = arrays[f"{name}/binding"]
        print(f"{name}: {len(binding)} ticks, {100 * binding.any(axis=1).mean():.0f}% with a bound binding")
    np.savez_compressed(Path(path), **arrays)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else str(Path(__file__).with_name("recorded_plans.npz")))
