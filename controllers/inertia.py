"""Online estimation of the Grub's inertia and MPC with the estimate (thesis Sec 4.1.1).

Model Identification Adaptive Control for a 1-DoF pneumatic joint: the
inertia ``I`` is the one unknown of Eq 4.1,

    I qdd = -K_d qd - K_s q + K_gamma+ p+ - K_gamma- p- - G(q)        (4.1)

a scalar regression of the right-hand side (:func:`inertia_regression`) on
the joint acceleration. Three estimators solve it online, as in the thesis:

- :class:`LeastSquares`, Eq 4.2, over all data so far;
- :class:`MovingHorizon`, Eq 4.3, over the last ``horizon`` samples, with a
  penalty on the change from the previous estimate and the box 0 < I < I_max;
- :class:`RecursiveLeastSquares`, Eq 4.4-4.7, with a forgetting factor.

All three share one interface (:class:`InertiaEstimator`): ``estimate``,
``update(qdd, rhs)`` and ``reset(initial)``; every estimate stays in
``[i_min, i_max]`` (0 < i_min, the thesis's strict 0 < I) and a sample with a
NaN or infinite value is ignored, so noisy or broken measurements never make
the estimate NaN or unbounded.

:class:`EstimatingMPC` closes the loop as in the thesis's simulation: "the
estimated inertia value is used in the MPC model online as it is updated",
the estimate entering the MPC model as its joint inertia through the
mass-matrix scale (:meth:`plant.rigid_body.RigidBody.set_mass_matrix_scale`;
gravity unchanged).
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import numpy as np

from controllers.gains import MPCWeights
from controllers.mpc import ControlOutput, LinearizedMPC
from plant.model import ArmModel
from plant.pneumatic import PneumaticArm

__all__ = [
    "I_MIN_KG_M2",
    "I_MAX_KG_M2",
    "inertia_regression",
    "InertiaEstimator",
    "LeastSquares",
    "RecursiveLeastSquares",
    "MovingHorizon",
    "EstimatingMPC",
]

# The box of every estimate. The thesis writes 0 < I < I_max without values.
I_MIN_KG_M2 = 1e-6  # assumed (a strictly positive floor, 1/1000 of Table 4.1's smallest 0.001)
I_MAX_KG_M2 = 10.0  # assumed (10x Table 4.1's largest value, 1 kg m^2; ~100x the Grub with 3 lb)


def _check_one_dof_pneumatic(model: ArmModel) -> PneumaticArm:
    if not isinstance(model, PneumaticArm) or model.n_joints != 1:
        raise ValueError(
            f"Eq 4.1 is the model of a 1-DoF pneumatic joint (the Grub); got {model!r}"
        )
    return model


def inertia_regression(model: ArmModel, x: np.ndarray) -> float:
    """The right-hand side of Eq 4.1 at the state ``x = [qd, q, p+, p-]``, N m:
    ``-K_d qd - K_s q + K_gamma+ p+ - K_gamma- p- - G(q)`` with ``model``'s
    parameters and gravity, so that ``I qdd = rhs``.

    Raises:
        ValueError: ``model`` is not a 1-DoF pneumatic arm.
    """
    _check_one_dof_pneumatic(model)
    p = model.params
    qd, q, p_plus, p_minus = (float(v) for v in np.asarray(x, dtype=float).reshape(4))
    return float(
        -p.damping_nms_rad[0] * qd
        - p.stiffness_nm_rad[0] * q
        + p.gamma_plus_nm_kpa[0] * p_plus
        - p.gamma_minus_nm_kpa[0] * p_minus
        - model.gravity(np.array([q]))[0]
    )


@runtime_checkable
class InertiaEstimator(Protocol):
    """What :class:`EstimatingMPC` needs of an estimator of I in ``I qdd = rhs``."""

    @property
    def estimate(self) -> float:
        """The current estimate of I, kg m^2."""
        ...

    def update(self, qdd: float, rhs: float) -> float:
        """Take one sample (rad/s^2, N m) and return the new estimate."""
        ...

    def reset(self, initial: float | None = None) -> None:
        """Forget the data; start again from ``initial`` (default: the constructor's)."""
        ...


class _BoundedEstimator:
    """The shared part: the initial value, the box [i_min, i_max] and the
    rejection of non-finite samples. Subclasses give :meth:`_propose`."""

    def __init__(self, initial_kg_m2: float, i_max: float, i_min: float) -> None:
        if not (math.isfinite(i_min) and math.isfinite(i_max) and 0.0 < i_min < i_max):
            raise ValueError(f"need 0 < i_min < i_max, both finite; got i_min={i_min!r}, i_max={i_max!r}")
        self.i_min = float(i_min)
        self.i_max = float(i_max)
        self.reset(initial_kg_m2)

    @property
    def estimate(self) -> float:
        """The current estimate of I, kg m^2, in [i_min, i_max]."""
        return self._estimate

    def reset(self, initial: float | None = None) -> None:
        """Forget the data; start again from ``initial`` (clipped to the box;
        default: the constructor's). ValueError for a non-finite or non-positive value."""
        if initial is not None:
            value = float(initial)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"the initial inertia must be finite and > 0, got {initial!r}")
            self.initial = min(max(value, self.i_min), self.i_max)
        self._estimate = self.initial
        self._forget()

    def update(self, qdd: float, rhs: float) -> float:
        """Take the sample ``I qdd = rhs`` (rad/s^2, N m) and return the new
        estimate; a sample with a NaN or infinite value (or one that would
        overflow the sums) is ignored."""
        qdd, rhs = float(qdd), float(rhs)
        if math.isfinite(qdd) and math.isfinite(rhs):
            proposed = self._propose(qdd, rhs)
            if proposed is not None:
                self._estimate = min(max(proposed, self.i_min), self.i_max)
        return self._estimate

    def _forget(self) -> None:
        """Drop the data (the estimate is already back at the initial value)."""
        raise NotImplementedError

    def _propose(self, qdd: float, rhs: float) -> float | None:
        """Take a finite sample; the unclipped new estimate, or None to keep the
        current one. Must leave the state as it was when it returns None
        because of an overflow."""
        raise NotImplementedError


class LeastSquares(_BoundedEstimator):
    """Least squares over all data so far, Eq 4.2: ``I = (qdd^T qdd)^-1 qdd^T RHS``.

    The two inner products are kept as running sums, so an update costs O(1)
    however long the run (the thesis found its LS, which kept the vectors,
    slowed the simulation down); the estimate is Eq 4.2 over every sample.

    Args:
        initial_kg_m2: the estimate until the data excites the joint.
        min_excitation: the estimate stays at its initial value until
            ``sum qdd^2`` exceeds this, (rad/s^2)^2. The default 1e-3 is one
            sample of about 2 deg/s^2: a joint at rest gives ~0 and a step of
            the Grub 10-100 rad/s^2 per sample, so it only guards the division.
        i_max: the upper end of the estimate's box, kg m^2.
        i_min: its lower end, kg m^2.
    """

    def __init__(
        self,
        initial_kg_m2: float,
        min_excitation: float = 1e-3,
        i_max: float = I_MAX_KG_M2,
        i_min: float = I_MIN_KG_M2,
    ) -> None:
        if not (math.isfinite(min_excitation) and min_excitation > 0.0):
            raise ValueError(f"min_excitation must be finite and > 0, got {min_excitation!r}")
        self.min_excitation = float(min_excitation)
        super().__init__(initial_kg_m2, i_max, i_min)

    def _forget(self) -> None:
        self._sum_qdd2 = 0.0
        self._sum_qdd_rhs = 0.0

    def _propose(self, qdd: float, rhs: float) -> float | None:
        sum_qdd2 = self._sum_qdd2 + qdd * qdd
        sum_qdd_rhs = self._sum_qdd_rhs + qdd * rhs
        if not (math.isfinite(sum_qdd2) and math.isfinite(sum_qdd_rhs)):
            return None
        self._sum_qdd2, self._sum_qdd_rhs = sum_qdd2, sum_qdd_rhs
        if sum_qdd2 <= self.min_excitation:
            return None
        return sum_qdd_rhs / sum_qdd2


class RecursiveLeastSquares(_BoundedEstimator):
    """Recursive least squares, Eq 4.4-4.7, with forgetting factor lambda:

        delta = RHS_k - qdd_k I_k                              (4.4)
        eps = rho_k qdd_k / (lambda + qdd_k^2 rho_k)           (4.5)
        rho_k+1 = rho_k (1 - eps qdd_k) / lambda               (4.6)
        I_k+1 = I_k + delta eps                                (4.7)

    Eq 4.6 is evaluated as ``rho_k / (lambda + qdd_k^2 rho_k)``, the same
    number (``1 - eps qdd = lambda / (lambda + qdd^2 rho)``) without the
    cancellation that rounds ``1 - eps qdd`` to 0 for a large qdd^2 rho.
    I_k+1 is clipped to the box; rho is capped at rho0, a bound that never
    binds at lambda = 1 (rho only decreases then) and stops the covariance
    winding up without excitation when lambda < 1.

    Args:
        initial_kg_m2: I_0.
        forgetting: lambda in (0, 1]; the thesis used 1.0.
        rho0: the initial covariance, 1/(rad/s^2)^2. With lambda = 1,
            ``rho_k = 1 / (1/rho0 + sum qdd^2)``: the initial value weighs as
            much as data with ``sum qdd^2 = 1/rho0``. The default 1.0 makes
            that one sample of 1 rad/s^2, small beside one 10 ms sample of a
            step of the Grub (10-100 rad/s^2), so the first step's data decide
            within a few samples, as on the thesis's hardware (within 5% in
            0.4 s), while the initial value still carries the estimate through
            the first, near-zero accelerations.
        i_max: the upper end of the estimate's box, kg m^2.
        i_min: its lower end, kg m^2.
    """

    def __init__(
        self,
        initial_kg_m2: float,
        forgetting: float = 1.0,
        rho0: float = 1.0,
        i_max: float = I_MAX_KG_M2,
        i_min: float = I_MIN_KG_M2,
    ) -> None:
        if not (0.0 < forgetting <= 1.0):
            raise ValueError(f"forgetting must be in (0, 1], got {forgetting!r}")
        if not (math.isfinite(rho0) and rho0 > 0.0):
            raise ValueError(f"rho0 must be finite and > 0, got {rho0!r}")
        self.forgetting = float(forgetting)
        self.rho0 = float(rho0)
        super().__init__(initial_kg_m2, i_max, i_min)

    @property
    def covariance(self) -> float:
        """rho_k."""
        return self._rho

    def _forget(self) -> None:
        self._rho = self.rho0

    def _propose(self, qdd: float, rhs: float) -> float | None:
        lam, rho = self.forgetting, self._rho
        delta = rhs - qdd * self._estimate  # Eq 4.4
        denominator = lam + qdd * qdd * rho
        eps = rho * qdd / denominator  # Eq 4.5
        rho_next = min(rho / denominator, self.rho0)  # Eq 4.6
        proposed = self._estimate + delta * eps  # Eq 4.7
        if not (math.isfinite(proposed) and math.isfinite(rho_next) and rho_next > 0.0):
            return None
        self._rho = rho_next
        return proposed


class MovingHorizon(_BoundedEstimator):
    """Moving-horizon estimation, Eq 4.3, over the last ``horizon`` samples:

        argmin_I  sum_k alpha (I qdd_k - RHS_k)^2 + beta (I - I_prev)^2
        s.t.      0 < I < I_max

    with I_prev the previous estimate. The cost is a convex quadratic in one
    variable, so its minimizer over the box is the stationary point

        I = (alpha sum qdd RHS + beta T I_prev) / (alpha sum qdd^2 + beta T)

    (T the samples in the window) clipped to [i_min, i_max]: exact, where the
    thesis generated a QP solver with CVXGEN. The window is a ring buffer and
    an update costs O(horizon).

    Args:
        initial_kg_m2: the first I_prev.
        horizon: T_c, samples in the window (the thesis: 100).
        alpha: weight of the fit, 1/(N m)^2.
        beta: weight of the change, 1/(kg m^2)^2, per sample. The default 1.0
            (with alpha = 1) makes the estimate move a fraction
            ``mean(qdd^2) / (mean(qdd^2) + 1)`` of the way to the window's
            least-squares value at each update: nearly all of it while a step
            excites the joint (mean qdd^2 of 10-1000 (rad/s^2)^2), little at
            rest, where the data say nothing. The thesis tuned alpha and beta
            without stating them; a larger beta smooths more and rises slower.
        i_max: the upper end of the box, kg m^2.
        i_min: its lower end, kg m^2 (i_min > 0 stands for the strict 0 < I).
    """

    def __init__(
        self,
        initial_kg_m2: float,
        horizon: int = 100,
        alpha: float = 1.0,
        beta: float = 1.0,
        i_max: float = I_MAX_KG_M2,
        i_min: float = I_MIN_KG_M2,
    ) -> None:
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        for name, value in (("alpha", alpha), ("beta", beta)):
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        if alpha == 0.0 and beta == 0.0:
            raise ValueError("alpha and beta cannot both be 0")
        self.horizon = int(horizon)
        self.alpha = float(alpha)
        self.beta = float(beta)
        self._qdd = np.zeros(self.horizon)
        self._rhs = np.zeros(self.horizon)
        super().__init__(initial_kg_m2, i_max, i_min)

    def _forget(self) -> None:
        self._qdd[:] = 0.0
        self._rhs[:] = 0.0
        self._count = 0  # samples taken (the window holds min(count, horizon))

    def _propose(self, qdd: float, rhs: float) -> float | None:
        slot = self._count % self.horizon
        old = self._qdd[slot], self._rhs[slot]
        self._qdd[slot], self._rhs[slot] = qdd, rhs
        window = min(self._count + 1, self.horizon)  # unused slots hold zeros
        with np.errstate(over="ignore", invalid="ignore"):  # an overflow is rejected below
            fit = self.alpha * float(self._qdd @ self._rhs) + self.beta * window * self._estimate
            curvature = self.alpha * float(self._qdd @ self._qdd) + self.beta * window
        if not (math.isfinite(fit) and math.isfinite(curvature)):
            self._qdd[slot], self._rhs[slot] = old
            return None
        self._count += 1
        return fit / curvature if curvature > 0.0 else self._estimate


class EstimatingMPC:
    """MPC of the Grub with its inertia estimated online (thesis Sec 4.1.1).

    Each tick: the acceleration over the last control period from two
    consecutive measured velocities, ``qdd = (qd_k - qd_k-1) / dt``; paired
    with the mean of Eq 4.1's right-hand side at the two states (the finite
    difference is the mean acceleration over the interval, and with M
    constant for one joint ``I mean(qdd) = mean(RHS)``, which the trapezoid
    approximates); the estimator takes the sample; the MPC model's joint
    inertia becomes the new estimate (through its mass-matrix scale, gravity
    unchanged); then the MPC plans from the measured state. The first tick
    after :meth:`reset` has no previous sample and plans with the estimator's
    initial value.

    Args:
        mpc: a :class:`LinearizedMPC` of a 1-DoF pneumatic model (its model
            copy is the one whose inertia is set).
        estimator: an :class:`InertiaEstimator`.
        dt_s: the time between two calls of :meth:`step` (the control period).
        regression_model: whose K_d, K_s, K_gamma and G(q) form the RHS of Eq
            4.1; default the MPC's own nominal model. The parameters are
            assumed known: the regression has no other unknown than I, so a
            gravity that misses a payload biases the estimate (the thesis's
            simulation settled at the true 0.089 kg m^2, which takes the true
            G). The model is copied.

    Raises:
        ValueError: a model that is not 1-DoF pneumatic, or a bad ``dt_s``.
    """

    def __init__(
        self,
        mpc: LinearizedMPC,
        estimator: InertiaEstimator,
        dt_s: float,
        regression_model: ArmModel | None = None,
    ) -> None:
        _check_one_dof_pneumatic(mpc.model)
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be finite and > 0, got {dt_s!r}")
        self.mpc = mpc
        self.estimator = estimator
        self.dt_s = float(dt_s)
        self._regression = mpc.model if regression_model is None else regression_model.copy()
        _check_one_dof_pneumatic(self._regression)
        self._previous: tuple[float, float] | None = None  # (qd, rhs) of the last tick
        self._apply_estimate()

    @property
    def model(self) -> ArmModel:
        """The MPC's model, whose inertia is the current estimate."""
        return self.mpc.model

    @property
    def estimate_kg_m2(self) -> float:
        """The inertia the MPC model has now."""
        return self.estimator.estimate

    @property
    def failures(self) -> int:
        return self.mpc.failures

    def set_weights(self, weights: MPCWeights) -> None:
        self.mpc.set_weights(weights)

    def reset(self, u_applied: np.ndarray | None = None) -> None:
        """Forget the plan, the previous sample and the data: the estimate (and
        the MPC model's inertia) go back to the estimator's initial value."""
        self.mpc.reset(u_applied)
        self.estimator.reset()
        self._previous = None
        self._apply_estimate()

    def step(self, x: np.ndarray, q_goal_rad: np.ndarray) -> ControlOutput:
        """One tick: update the estimate with the sample ending at ``x``, put
        it in the MPC model, and plan (see the class docstring)."""
        x = np.asarray(x, dtype=float)
        qd = float(x[0])
        rhs = inertia_regression(self._regression, x)
        if self._previous is not None:
            qd_prev, rhs_prev = self._previous
            self.estimator.update((qd - qd_prev) / self.dt_s, 0.5 * (rhs + rhs_prev))
        self._previous = (qd, rhs)
        self._apply_estimate()
        return self.mpc.step(x, q_goal_rad)

    def _apply_estimate(self) -> None:
        body = self.mpc.model.body
        body.set_mass_matrix_scale(self.mpc.model.joint_inertia_scale(self.estimator.estimate))
