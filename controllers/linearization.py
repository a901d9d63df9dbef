"""The three linearizations of the thesis (Sec 3.2): TS, FS and CT.

Each turns the nonlinear model ``xdot = f(x, u)`` at the current state x0
(and current input u0) into an affine continuous model ``xdot = A x + B u +
c`` held constant over the MPC horizon, which :func:`discretize` turns into
``x+ = A_d x + B_d u + w`` (Eq 3.18).

- Taylor-Series (Eq 3.19): A = df/dx, B = df/du at (x0, u0), analytic
  (Pinocchio's ABA derivatives); f(x0, u0) is kept: c = f0 - A x0 - B u0.
  The thesis approximated the discrete affine term by ``dT f0`` (Eq 3.20);
  here it is discretized exactly with A and B in one exponential.
- Fixed-State (Sec 3.2.2): A(x0), B(x0) of Eq 3.8-3.9 / 3.16-3.17 and the
  gravity term of Eq 3.13, evaluated now and held. :class:`FixedStateModel`
  builds them from the rigid body's M^-1, C and gravity (Pinocchio) and the
  arm's constant actuation maps (:mod:`plant.actuation`) in one compiled
  call, instead of the model's term-by-term ``state_matrices`` (equal to
  rounding, tested): at every control tick this is the first stage.
- Coupling-Torque (Eq 3.21-3.38): one small model per joint i, made of the
  entries of the discretized Fixed-State model that belong to joint i's own
  states and inputs (Eq 3.22-3.23, 3.29-3.30); everything else at x0 (the
  other joints' motion, gravity) is lumped into a constant disturbance
  ``d_i = x1_i - A_mpc,i x0_i - B_mpc,i u0_i`` (Eq 3.27-3.28, 3.35-3.38),
  where x1 is the full model's one-step prediction, so each joint's model
  predicts the next step exactly as FS does and differs only in holding the
  coupling fixed over the horizon. The thesis adds ``M^-1 G`` to d by hand
  (Eq 3.35) because its A_d, B_d carry no affine term; here gravity is part
  of the discretized FS model (with its dt), so x1 already contains it. For
  one joint CT and FS are the same model (tested). The full exponential costs
  about as much as a stack of per-joint ones at 7 joints; the scaling of CT
  is in the optimization, n small QPs instead of one large one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controllers.discretization import AffineModel, c2d
from controllers.kernels import decouple_groups, fixed_state_model
from plant.actuation import ActuationForm, actuation_form
from plant.model import ArmModel

__all__ = [
    "LinearModel",
    "FixedStateModel",
    "joint_indices",
    "taylor_series",
    "fixed_state",
    "coupling_torque",
    "decouple",
    "discretize",
]


@dataclass(frozen=True)
class LinearModel:
    """Continuous affine model ``xdot = A x + B u + c`` (or a stack, per joint)."""

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray


def joint_indices(model: ArmModel) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint state and input indices, (n, nx/n) and (n, nu/n).

    Joint i's states are [qd_i, q_i] (Eq 3.24) or [qd_i, q_i, p+_i, p-_i]
    (Eq 3.32), its inputs q_des_i (Eq 3.25) or [p_des+_i, p_des-_i] (Eq 3.33).
    """
    n = model.n_joints
    joints = np.arange(n)[:, None]
    states = joints + n * np.arange(model.n_states // n)[None, :]
    inputs = joints + n * np.arange(model.n_inputs // n)[None, :]
    return states, inputs


def taylor_series(model: ArmModel, x0: np.ndarray, u0: np.ndarray) -> LinearModel:
    """Eq 3.19 about the current (x0, u0), with f(x0, u0) kept."""
    a, b = model.xdot_jacobians(x0, u0)
    f0 = model.xdot(x0, u0)
    return LinearModel(a, b, f0 - a @ x0 - b @ u0)


class FixedStateModel:
    """The Fixed-State model of ``model`` (Eq 3.8-3.9 / 3.16-3.17) at a state, fast.

    ``A = [[M^-1 (T_x - [C, 0])], [L_x]]``, ``B = [[M^-1 T_u], [L_u]]``, ``c =
    [-M^-1 g, 0]``: M^-1, C(q, qd) and the gravity g the arm leaves uncancelled
    from the rigid body (Pinocchio, the mass-matrix scale included), the
    constant T and L of :func:`plant.actuation.actuation_form` (rebuilt when
    the model's parameters are replaced), assembled by
    :func:`controllers.kernels.fixed_state_model`. Keeps a reference to
    ``model``, whose payload and mass-matrix scale it follows.
    """

    def __init__(self, model: ArmModel) -> None:
        self.model = model
        self._params: object = None
        self._form: ActuationForm | None = None

    def form(self) -> ActuationForm:
        """The actuation maps of the model's parameters as they are now."""
        if self.model.params is not self._params or self._form is None:
            self._form = actuation_form(self.model)
            self._params = self.model.params
        return self._form

    def __call__(self, x0: np.ndarray) -> LinearModel:
        m = self.model
        form = self._form if m.params is self._params else self.form()
        n, nx, nu = form.torque_x.shape[0], form.torque_x.shape[1], form.torque_u.shape[1]
        x0 = np.ascontiguousarray(x0, dtype=float)
        q, qd = x0[n : 2 * n], x0[:n]
        body = m.body
        gravity = m.residual_gravity(q) if form.compensated else body.gravity(q)
        a, b, c = np.empty((nx, nx)), np.empty((nx, nu)), np.empty(nx)
        fixed_state_model(body.mass_matrix_inverse(q), body.coriolis_matrix(q, qd), gravity, form.torque_x,
                          form.torque_u, form.rates_x, form.rates_u, a, b, c)
        return LinearModel(a, b, c)


def fixed_state(model: ArmModel, x0: np.ndarray) -> LinearModel:
    """A(x0), B(x0) and the affine term of Eq 3.5 / 3.13, held over the horizon
    (:class:`FixedStateModel`; keep one of those where it is called every tick)."""
    return FixedStateModel(model)(x0)


def decouple(
    full: AffineModel, x0: np.ndarray, u0: np.ndarray, state_groups: np.ndarray, input_groups: np.ndarray
) -> AffineModel:
    """Split a discrete model into groups whose coupling to the rest is held fixed.

    Group g keeps the entries of A_d and B_d among its own states
    ``state_groups[g]`` and inputs ``input_groups[g]`` (Eq 3.22-3.23,
    3.29-3.30); everything else, at x0 and u0, becomes its constant
    disturbance ``d_g = x1_g - A_g x0_g - B_g u0_g`` with x1 the full model's
    one-step prediction (Eq 3.27-3.28, 3.35-3.38). Groups of one joint each are
    the Coupling-Torque model; one group of all joints returns ``full``'s own
    terms; one group of some joints is a coupled model of a sub-arm whose other
    joints are held where they are going.

    Shapes: state_groups (b, m), input_groups (b, mu) index arrays; returns a
    stack A (b, m, m), B (b, m, mu), w = d (b, m).
    """
    c = np.ascontiguousarray
    return AffineModel(*decouple_groups(
        c(full.A, float), c(full.B, float), c(full.w, float), c(x0, float), c(u0, float),
        c(state_groups, np.int64), c(input_groups, np.int64),
    ))


def coupling_torque(model: ArmModel, x0: np.ndarray, u0: np.ndarray, dt_s: float) -> AffineModel:
    """Per-joint discrete models, stacked: A (n, m, m), B (n, m, mu), w = d (n, m)
    (Eq 3.21-3.38), from the Fixed-State model at x0 discretized with ``dt_s``."""
    states, inputs = joint_indices(model)
    return decouple(discretize(fixed_state(model, x0), dt_s), x0, u0, states, inputs)


def discretize(linear: LinearModel, dt_s: float) -> AffineModel:
    """x+ = A_d x + B_d u + w for a zero-order hold of ``dt_s`` (Eq 3.18)."""
    return c2d(linear.A, linear.B, linear.c, dt_s)
