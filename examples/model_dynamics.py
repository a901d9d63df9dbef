"""Load a plant model and read its dynamics: M(q), C(q, qd), G(q).

The three terms of the rigid-body equation M(q) qd' + C(q, qd) qd + G(q) = tau (thesis Eq 3.4)
from Pinocchio, for any plant of ``plant.PLANT_NAMES``, optionally with a payload at the hand
(King Louie with 3 lb here), and the pneumatic state equation x' = f(x, u) (Eq 3.10-3.13).

    python examples/model_dynamics.py [--plant king-louie] [--payload-lb 3] [--q-deg 0 30 20 0]
"""

from __future__ import annotations

import argparse

import numpy as np

import plant


def main(argv: list[str] | None = None) -> int:
    """Print M, C and G of the plant at one pose, and check what they must satisfy."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plant", choices=plant.PLANT_NAMES, default="king-louie")
    parser.add_argument("--payload-lb", type=float, default=3.0, help="payload at the hand, lb")
    parser.add_argument("--q-deg", type=float, nargs="*", help="joint angles, deg (default: 20 deg each)")
    args = parser.parse_args(argv)

    model = plant.load_model(args.plant, payload_kg=args.payload_lb * plant.LB_KG)
    q = np.deg2rad(args.q_deg) if args.q_deg else np.full(model.n_joints, np.deg2rad(20.0))
    if q.shape != (model.n_joints,):
        parser.error(f"--q-deg: {args.plant} has {model.n_joints} joints: {', '.join(model.joint_names)}")
    qd = np.full(model.n_joints, 0.5)  # rad/s, so that C is not zero

    np.set_printoptions(precision=4, suppress=True)
    m, c, g = model.mass_matrix(q), model.coriolis_matrix(q, qd), model.gravity(q)
    print(f"{model.name}: {model.n_joints} joints {model.joint_names}, payload {model.payload_kg:.3f} kg")
    print(f"M(q), kg m^2:\n{m}\nC(q, qd), N m s:\n{c}\nG(q), N m: {g}")

    assert np.allclose(m, m.T) and np.all(np.linalg.eigvalsh(m) > 0)  # symmetric positive definite
    x, u = model.rest_state(), model.rest_input()
    print(f"state x ({model.n_states}) at rest, input u ({model.n_inputs}): x' = {model.xdot(x, u)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
