"""Adaptation for unknown payloads layered on CT-MPC (thesis Sec 4.2).

:class:`AdaptiveMPC` wraps a :class:`~controllers.mpc.LinearizedMPC` and, at
every control tick, runs one of these laws (selectable while it runs):

- ``none``: plain MPC; theta is kept as it is, Omega = 0.
- ``mrac-mpc`` (Eq 4.8-4.12): the reference model q_ref' = alpha (q_goal -
  q_ref) (Eq 4.9), q_err = q_ref - q (Eq 4.10), outside a deadband of 1 deg
  theta' = Gamma Phi q_err - sigma |q_err| theta (Eq 4.11), Omega = sum_j
  theta_j Phi_j (Eq 4.12), fed to the MPC's model as a disturbance,
  x+ = A x + B u + d - Omega (Eq 4.8), so the MPC plans around it within its
  bounds. Phi is the regressor of :mod:`controllers.regressor` (Eq 4.14,
  4.15); Phi's elements are accelerations (rad/s^2), so Omega is one, and it
  enters the acceleration row of each link's continuous model before the
  exact discretization (``accel_offset = -Omega`` of
  :meth:`LinearizedMPC.linearize`).
- ``mrac-direct`` (Eq 4.13, Lavretsky): the same theta law, but Omega
  modifies the MPC's input directly, through the input's static gain on the
  link's acceleration (pseudo-inverse), then clamped to the actuator limits.
  Sign: with q_err = q_ref - q (Eq 4.10) a lagging link has Omega > 0, and
  the correction must push it towards q_ref, so the input moves by
  +gain^+ Omega; Eq 4.13's minus is Lavretsky's convention, whose error is
  x - x_ref.
- ``composite-mpc`` (ours, beyond the thesis): two changes aimed at the
  thesis's complaints (theta settling over minutes, little gain in rise
  time). (1) Omega = theta . Phi + theta_pe . Phi_pe, where theta follows Eq
  4.11 (gamma = 0 by default) and theta_pe is fitted by recursive least
  squares to the model's one-step prediction error on each link's own
  acceleration terms (:class:`PredictionErrorLaw`): what the payload does
  to the dynamics is learnt from how the arm moves, not from the tracking
  error (the prediction-error half of composite adaptation, Slotine and
  Li). (2) The pressure target of Eq 3.40's stiffness term becomes the pair
  of chamber pressures that holds q_goal in the adapted model
  (:meth:`AdaptiveMPC._pressure_targets`, re-solved when the goal changes
  and every ``_TARGET_EVERY`` ticks), so that term stops pulling against the
  tracking term: the steady-state target calculation of offset-free MPC.
  The MPC weights, horizon and bounds are untouched.

theta is integrated at the control rate (explicit Euler, the thesis's
"numerically integrated"); q_ref by the exact solution of Eq 4.9 over a tick;
the composite law's one-step prediction comes from the MPC's own exponential
of the tick (``ControlOutput.nominal``), its RLS runs compiled
(:func:`rls_update`), and Phi is evaluated from the continuous model the MPC
is given, so a step costs little more than CT-MPC's own;
q_ref = q_goal when :attr:`AdaptiveMPC.reference_passthrough` is set (sine
goals, as in the thesis). :meth:`AdaptiveMPC.reset` keeps theta (a plant
reset does not erase what was learnt); :meth:`AdaptiveMPC.reset_theta`
clears it; :meth:`AdaptiveMPC.theta_state` / :meth:`AdaptiveMPC.load_theta_state`
save and restore it (files: :mod:`controllers.theta`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Annotated, Any, Sequence

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field, model_validator

from controllers.catalog import ADAPTIVE_NAMES
from controllers.linearization import FixedStateModel, LinearModel, joint_indices
from controllers.mpc import ControlOutput, LinearizedMPC
from controllers.regressor import Regressor, default_layout, prediction_layout
from plant.pneumatic import PneumaticArm

__all__ = [
    "ADAPTIVE_LAWS",
    "AdaptiveGains",
    "default_adaptive_gains",
    "AdaptiveTelemetry",
    "AdaptiveMPC",
    "ThetaMismatchError",
    "mrac_law",
    "rls_update",
]

ADAPTIVE_LAWS: tuple[str, ...] = ("none",) + ADAPTIVE_NAMES
"""The laws an adaptive controller can run: each adaptive controller's (:mod:`controllers.catalog`), or none."""
_TARGET_EVERY = 10  # ticks between two pressure-target solves of the composite law (same goal)

Gain = Annotated[float, Field(strict=True, ge=0.0, allow_inf_nan=False)]
"""An adaptive gain: a finite number >= 0, strictly (no booleans, no strings), as the MPC weights."""


def _slider(lo: float, hi: float, step: float) -> dict:
    return {"slider_min": lo, "slider_max": hi, "slider_step": step}


class AdaptiveGains(BaseModel):
    """Gains of the adaptive laws, per controlled link (and per regressor element).

    ``gamma`` and ``sigma`` are Gamma_i,j and sigma_i,j of Eq 4.11, one tuple
    per link with one value per element of that link's Phi; ``alpha_ref`` is
    the reference model's alpha_i (Eq 4.9). ``gamma`` is *normalized*: the
    law uses Gamma_i,j = gamma_i,j / s_j^2 with s_j the element's typical
    magnitude (:meth:`Regressor.typical_magnitudes`), so that one value
    adapts every element's contribution to Omega at the same speed; the
    thesis's elements differ by three orders of magnitude (a wrist pressure
    term against a gravity term), and its absolute Gammas were tuned one by
    one. theta itself is in the thesis's units (Omega = theta . Phi). The last three belong to the
    composite law (:class:`PredictionErrorLaw`). Every value is a finite,
    non-negative number (pydantic refuses NaN, infinities and negatives, and,
    strictly, booleans and strings, naming the field and the element).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    alpha_ref: tuple[Annotated[float, Field(strict=True, gt=0.0, allow_inf_nan=False)], ...] = Field(
        description="reference model rate alpha (1/s), Eq 4.9", json_schema_extra=_slider(0.1, 20, 0.1)
    )
    gamma: tuple[tuple[Gain, ...], ...] = Field(
        description="adaptation gain Gamma per regressor element (normalized), Eq 4.11",
        json_schema_extra=_slider(0, 1000, 1),
    )
    sigma: tuple[tuple[Gain, ...], ...] = Field(
        description="sigma-modification per regressor element, Eq 4.11", json_schema_extra=_slider(0, 100, 0.1)
    )
    deadband_deg: Gain = Field(
        1.0, description="no adaptation while |q_err| is below this (deg), Eq 4.11", json_schema_extra=_slider(0, 5, 0.05)
    )
    forgetting: Annotated[float, Field(strict=True, gt=0.9, le=1.0, allow_inf_nan=False)] = Field(
        0.999, description="composite law: RLS forgetting factor per tick", json_schema_extra=_slider(0.95, 1, 0.0005)
    )
    covariance: Annotated[float, Field(strict=True, gt=0.0, allow_inf_nan=False)] = Field(
        1.0, description="composite law: initial (and largest) RLS covariance", json_schema_extra=_slider(0.1, 100, 0.1)
    )
    prediction_deadband_rad_s2: Gain = Field(
        0.0, description="composite law: prediction errors below this (rad/s^2) teach nothing",
        json_schema_extra=_slider(0, 5, 0.05),
    )

    @model_validator(mode="after")
    def _shapes(self) -> "AdaptiveGains":
        if len(self.gamma) != len(self.sigma) or len(self.alpha_ref) != len(self.gamma):
            raise ValueError(
                f"alpha_ref, gamma and sigma need one entry per link; got {len(self.alpha_ref)}, "
                f"{len(self.gamma)}, {len(self.sigma)}"
            )
        for i, (g, s) in enumerate(zip(self.gamma, self.sigma)):
            if len(g) != len(s):
                raise ValueError(f"link {i + 1}: gamma has {len(g)} elements, sigma {len(s)}")
        return self

    @property
    def n_links(self) -> int:
        return len(self.alpha_ref)

    def flat(self, name: str) -> np.ndarray:
        """``gamma`` or ``sigma`` as one flat vector in the regressor's layout."""
        return np.array([v for link in getattr(self, name) for v in link], dtype=float)

    def shape(self) -> tuple[int, ...]:
        return tuple(len(g) for g in self.gamma)


# Normalized gamma per plant and law, tuned here in simulation without payload (the
# thesis tuned its gains on the arms without payload and prints none): the Grub at
# 100 Hz, King Louie at 300 Hz (README, "Adaptation"). sigma = 0.1, alpha = 2 1/s.
# The composite law runs without Eq 4.11's tracking term by default (gamma = 0): its
# prediction-error estimate and pressure targets do better alone (README).
_DEFAULT_GAMMA = {
    ("grub", "mrac-mpc"): 10.0, ("grub", "mrac-direct"): 10.0, ("grub", "composite-mpc"): 0.0,
    ("king-louie", "mrac-mpc"): 300.0, ("king-louie", "mrac-direct"): 300.0, ("king-louie", "composite-mpc"): 0.0,
}


def default_adaptive_gains(layout: Sequence[Sequence[str]], plant_name: str = "", law: str = "mrac-mpc") -> AdaptiveGains:
    """The default gains for ``layout`` on ``plant_name`` under ``law``."""
    gamma = _DEFAULT_GAMMA.get((plant_name, law), 0.0 if law == "composite-mpc" else 10.0)
    return AdaptiveGains(
        alpha_ref=tuple(2.0 for _ in layout),
        gamma=tuple(tuple(gamma for _ in link) for link in layout),
        sigma=tuple(tuple(0.1 for _ in link) for link in layout),
    )


class ThetaMismatchError(ValueError):
    """A saved theta that does not fit this controller (plant, links or regressor)."""


@dataclass
class AdaptiveTelemetry:
    """What the adaptive layer did in the last tick (controlled links only)."""

    q_ref_rad: np.ndarray
    q_err_rad: np.ndarray
    theta: np.ndarray  # all adapted parameters, flat (AdaptiveMPC.parameter_layout)
    omega_rad_s2: np.ndarray  # per link
    adapting: np.ndarray  # per link: outside the deadband
    phi: np.ndarray = field(default_factory=lambda: np.zeros(0))


@njit(cache=True)
def mrac_law(
    theta: np.ndarray, phi: np.ndarray, gamma: np.ndarray, sigma: np.ndarray, link_of: np.ndarray,
    q_err: np.ndarray, deadband: float, dt_s: float, adapt: bool, adapting: np.ndarray, omega: np.ndarray,
) -> None:
    """Eq 4.11 over one tick (explicit Euler) and Eq 4.12, in place: outside the
    deadband (``adapting[i]``: |q_err_i| >= deadband) theta_ij += dt (Gamma_ij
    Phi_ij q_err_i - sigma_ij |q_err_i| theta_ij); then Omega_i = sum_j theta_ij
    Phi_ij (zero without ``adapt``: the law "none" keeps theta and feeds no Omega)."""
    for i in range(q_err.shape[0]):
        adapting[i] = abs(q_err[i]) >= deadband
    if not adapt:
        return
    for k in range(theta.shape[0]):
        i = link_of[k]
        if adapting[i]:
            e = q_err[i]
            theta[k] += dt_s * (gamma[k] * phi[k] * e - sigma[k] * abs(e) * theta[k])
    for k in range(theta.shape[0]):
        omega[link_of[k]] += theta[k] * phi[k]


@njit(cache=True)
def rls_update(
    theta: np.ndarray, covariance: np.ndarray, starts: np.ndarray, sizes: np.ndarray, phi: np.ndarray,
    scales: np.ndarray, delta: np.ndarray, forgetting: float, prior: float, deadband: float,
) -> None:
    """One exponentially forgetting RLS step per link (Eq 4.4-4.7 in vector form),
    in place: link i's parameters ``theta[s:s+k]`` (s, k = starts[i], sizes[i])
    fitted so that ``h . (theta s) ~= delta_i`` with ``h = -phi / scales``
    (the regression on Phi / s), its covariance ``covariance[i, :k, :k]`` reset
    to ``prior I`` when its trace would exceed ``prior k``. A sample with a
    non-finite value, or whose residual is below ``deadband``, teaches nothing."""
    for i in range(starts.shape[0]):
        s0, k = starts[i], sizes[i]
        y = delta[i]
        finite = math.isfinite(y)
        residual = y
        for j in range(k):
            h = -phi[s0 + j] / scales[s0 + j]
            finite = finite and math.isfinite(h)
            residual -= h * theta[s0 + j] * scales[s0 + j]
        if not finite or abs(residual) < deadband:
            continue
        p = covariance[i]
        ph = np.empty(k)
        denom = forgetting
        for r in range(k):
            acc = 0.0
            for c in range(k):
                acc -= p[r, c] * phi[s0 + c] / scales[s0 + c]
            ph[r] = acc
            denom += (-phi[s0 + r] / scales[s0 + r]) * acc
        trace = 0.0
        for r in range(k):
            gain = ph[r] / denom
            theta[s0 + r] = (theta[s0 + r] * scales[s0 + r] + gain * residual) / scales[s0 + r]
            for c in range(k):
                p[r, c] = (p[r, c] - gain * ph[c]) / forgetting
            trace += p[r, r]
        if trace > prior * k:
            for r in range(k):
                for c in range(k):
                    p[r, c] = prior if r == c else 0.0
        else:
            for r in range(k):
                for c in range(r + 1, k):
                    v = 0.5 * (p[r, c] + p[c, r])
                    p[r, c] = v
                    p[c, r] = v


class PredictionErrorLaw:
    """Recursive least squares on the model's one-step prediction error (ours).

    After each tick the measured velocity change is compared with the one the
    MPC's own discrete model (without Omega) predicted for the input it
    applied; the difference over the tick is the acceleration the model
    misses, delta_k = (qd_k - qd_pred_k) / dt. Per link, theta_pe is fitted by
    exponentially forgetting least squares (forgetting factor lambda per
    tick) so that -theta_pe . Phi_pe,k ~= delta_k, i.e. Omega_pe = theta_pe .
    Phi_pe cancels what the model misses (the convention of Eq 4.8: the model
    sees d - Omega). Phi_pe is each link's own acceleration terms (its row of
    A times its states, and its gravity, :func:`prediction_layout`), which a
    payload scales (M grows) and adds to (gravity); Eq 4.15's column for
    link 2 has only two elements. The regression runs on Phi_pe / s (s each
    element's typical size) so that one prior covariance suits all; the
    covariance is reset to that prior when its trace would exceed it
    (bounded: no wind-up without excitation). A sample with a non-finite
    value teaches nothing. The update is :func:`rls_update`.
    """

    def __init__(
        self, regressor: Regressor, scales: np.ndarray, forgetting: float, covariance: float, deadband: float
    ) -> None:
        self.regressor = regressor
        self.scales = np.ascontiguousarray(scales, dtype=float)  # each element's typical size: RLS runs on Phi / s
        self.forgetting = forgetting
        self.covariance = covariance
        self.deadband = deadband
        self.theta = np.zeros(regressor.size)
        self._starts = np.array([seg.start for seg in regressor.segments], dtype=np.int64)
        self._sizes = np.array([seg.stop - seg.start for seg in regressor.segments], dtype=np.int64)
        self._cov = np.zeros((len(self._sizes), int(self._sizes.max()), int(self._sizes.max())))
        self.reset_covariance()

    def reset_covariance(self) -> None:
        self._cov[:] = 0.0
        for i, k in enumerate(self._sizes):
            self._cov[i, :k, :k] = self.covariance * np.eye(k)

    def omega(self, phi: np.ndarray) -> np.ndarray:
        """This law's part of Omega per link, theta_pe . Phi_pe."""
        return self.regressor.per_link_sum(self.theta * phi)

    def update(self, phi: np.ndarray, delta: np.ndarray) -> None:
        """One RLS step per link with regressor ``phi`` (flat) and the missed
        acceleration ``delta`` (per link); non-finite data are skipped."""
        rls_update(self.theta, self._cov, self._starts, self._sizes, np.ascontiguousarray(phi, dtype=float),
                   self.scales, np.ascontiguousarray(delta, dtype=float), float(self.forgetting),
                   float(self.covariance), float(self.deadband))

    def state(self) -> dict[str, Any]:
        return {
            "regressor": [list(link) for link in self.regressor.layout],
            "theta_pe": [self.theta[s].tolist() for s in self.regressor.segments],
            "covariance": [self._cov[i, :k, :k].tolist() for i, k in enumerate(self._sizes)],
        }

    def load(self, state: dict[str, Any]) -> None:
        if [list(link) for link in state.get("regressor", [])] != [list(link) for link in self.regressor.layout]:
            raise ThetaMismatchError(f"the composite law's state is for the regressor {state.get('regressor')}")
        theta = np.concatenate([np.asarray(link, dtype=float) for link in state["theta_pe"]])
        cov = [np.asarray(p, dtype=float) for p in state["covariance"]]
        if theta.shape != self.theta.shape or [p.shape for p in cov] != [(k, k) for k in self._sizes]:
            raise ThetaMismatchError("the saved composite-law state has another regressor layout")
        self.theta = theta
        for i, p in enumerate(cov):
            self._cov[i, : p.shape[0], : p.shape[1]] = p


class AdaptiveMPC:
    """An adaptive law around a :class:`LinearizedMPC` (see the module docstring).

    Args:
        mpc: the MPC (CT-MPC in the thesis).
        law: one of :data:`ADAPTIVE_LAWS`.
        layout: the regressor elements per controlled link (default: the
            thesis's for the plant, :func:`controllers.regressor.default_layout`).
        gains: :class:`AdaptiveGains` of that layout (default: tuned here).
    """

    def __init__(
        self,
        mpc: LinearizedMPC,
        law: str = "mrac-mpc",
        layout: Sequence[Sequence[str]] | None = None,
        gains: AdaptiveGains | None = None,
    ) -> None:
        self.mpc = mpc
        self.regressor = Regressor(mpc.model, layout or default_layout(mpc.model, mpc.joints))
        if self.regressor.n_links != len(mpc.joints):
            raise ValueError(f"the regressor has {self.regressor.n_links} links; the MPC controls {len(mpc.joints)}")
        self._scales = self.regressor.typical_magnitudes(mpc.model)
        self._link_of = np.ascontiguousarray(self.regressor.link_of_element(), dtype=np.int64)
        self.law = "none"
        self.set_law(law)
        gains = gains or default_adaptive_gains(self.regressor.layout, mpc.model.name, law)
        pe_regressor = Regressor(mpc.model, prediction_layout(mpc.model, mpc.joints))
        self._pe = PredictionErrorLaw(
            pe_regressor, pe_regressor.typical_magnitudes(mpc.model), gains.forgetting,
            gains.covariance, gains.prediction_deadband_rad_s2,
        )
        self.set_gains(gains)
        self.theta = np.zeros(self.regressor.size)
        self.reference_passthrough = False
        self._q_ref: np.ndarray | None = None
        self._target_cache: tuple[np.ndarray, np.ndarray | None, int] | None = None  # (q_goal, targets, age)
        self._pending: tuple[np.ndarray, np.ndarray] | None = None  # (qd_pred of the controlled links, phi)
        self._fixed_state = FixedStateModel(mpc.model)  # the targets' adapted model at the goal
        offset = self.regressor.size
        self._parameter_order = np.concatenate([  # theta's elements, then theta_pe's, link by link
            np.r_[np.arange(seg.start, seg.stop), offset + np.arange(pe.start, pe.stop)]
            for seg, pe in zip(self.regressor.segments, self._pe.regressor.segments)
        ])
        self._joints = np.asarray(mpc.joints, dtype=int)
        n = len(mpc.joints)
        self.telemetry = AdaptiveTelemetry(np.zeros(n), np.zeros(n), self.parameters(), np.zeros(n), np.zeros(n, bool))

    # -- the controller interface ----------------------------------------------
    @property
    def model(self):
        return self.mpc.model

    @property
    def weights(self):
        return self.mpc.weights

    @property
    def joints(self) -> tuple[int, ...]:
        return self.mpc.joints

    @property
    def dt_s(self) -> float:
        return self.mpc.dt_s

    @property
    def failures(self) -> int:
        return self.mpc.failures

    def set_weights(self, weights) -> None:
        self.mpc.set_weights(weights)

    def set_law(self, law: str) -> None:
        """Switch the adaptive law (takes effect at the next step; theta is kept)."""
        if law not in ADAPTIVE_LAWS:
            raise ValueError(f"unknown adaptive law {law!r}; choose one of {', '.join(ADAPTIVE_LAWS)}")
        self.law = law
        self._pending = None
        self._target_cache = None

    def set_gains(self, gains: AdaptiveGains) -> None:
        """Swap in new adaptive gains (same regressor layout)."""
        if gains.shape() != tuple(len(link) for link in self.regressor.layout):
            raise ValueError(
                f"gains for regressor sizes {list(gains.shape())}; this regressor has "
                f"{[len(link) for link in self.regressor.layout]}"
            )
        self.gains = gains
        self._gamma = np.ascontiguousarray(gains.flat("gamma") / self._scales**2)
        self._sigma = np.ascontiguousarray(gains.flat("sigma"))
        self._alpha_ref = np.asarray(gains.alpha_ref, dtype=float)
        self._decay = np.exp(-self._alpha_ref * self.mpc.dt_s)
        self._deadband = math.radians(gains.deadband_deg)
        self._pe.forgetting, self._pe.deadband = gains.forgetting, gains.prediction_deadband_rad_s2
        if gains.covariance != self._pe.covariance:
            self._pe.covariance = gains.covariance
            self._pe.reset_covariance()

    def reset(self, u_applied: np.ndarray | None = None) -> None:
        """Forget the plan and the reference trajectory; theta is kept."""
        self.mpc.reset(u_applied)
        self._q_ref = None
        self._pending = None
        self._target_cache = None

    def reset_theta(self) -> None:
        """theta (and the composite law's estimate) back to zero."""
        self.theta[:] = 0.0
        self._pe.theta[:] = 0.0
        self._pe.reset_covariance()
        self._target_cache = None

    def parameter_layout(self) -> tuple[tuple[str, ...], ...]:
        """Names of the adapted parameters per link: theta's regressor elements,
        then (composite law) theta_pe's, prefixed ``pe:``."""
        pe = self._pe.regressor.layout
        return tuple(tuple(link) + tuple(f"pe:{el}" for el in pe[i]) for i, link in enumerate(self.regressor.layout))

    def parameters(self) -> np.ndarray:
        """All adapted parameters, flat in :meth:`parameter_layout`'s order."""
        return np.concatenate([self.theta, self._pe.theta])[self._parameter_order]

    # -- theta as state --------------------------------------------------------------
    def theta_state(self) -> dict[str, Any]:
        """Everything the adaptation has learnt, as plain data (for a theta file)."""
        segs = self.regressor.segments
        return {
            "law": self.law,
            "joints": [self.model.joint_names[j] for j in self.joints],
            "regressor": [list(link) for link in self.regressor.layout],
            "theta": [self.theta[s].tolist() for s in segs],
            "composite": self._pe.state(),
        }

    def load_theta_state(self, state: dict[str, Any]) -> None:
        """Restore :meth:`theta_state`'s output; refuses another link set or regressor."""
        joints = [self.model.joint_names[j] for j in self.joints]
        if list(state.get("joints", [])) != joints:
            raise ThetaMismatchError(f"theta for links {state.get('joints')}; this controller adapts {joints}")
        layout = [list(link) for link in self.regressor.layout]
        if [list(link) for link in state.get("regressor", [])] != layout:
            raise ThetaMismatchError(f"theta for the regressor {state.get('regressor')}; this controller's is {layout}")
        theta = np.concatenate([np.asarray(link, dtype=float) for link in state["theta"]])
        if theta.shape != self.theta.shape or not np.all(np.isfinite(theta)):
            raise ThetaMismatchError("theta has the wrong size or non-finite values")
        if state.get("composite"):
            self._pe.load(state["composite"])  # validates before it assigns
        self.theta = theta
        self._target_cache = None

    # -- one tick ----------------------------------------------------------------------
    def step(self, x: np.ndarray, q_goal_rad: np.ndarray) -> ControlOutput:
        mpc, model, reg = self.mpc, self.mpc.model, self.regressor
        joints = list(self.joints)
        n = model.n_joints
        q_goal = np.asarray(q_goal_rad, dtype=float)
        if q_goal.size == n and len(joints) != n:
            q_goal = q_goal[joints]
        q = x[n + self._joints]
        if self.reference_passthrough:
            self._q_ref = q_goal.copy()  # sine goals: q_ref = q_goal (Sec 4.2.3)
        elif self._q_ref is None:
            self._q_ref = q.copy()  # after a reset the reference starts where the arm is
        u_now = mpc.u_applied if mpc.u_applied is not None else model.rest_input()
        linear = mpc.continuous_model(x, u_now)
        g_accel = self._gravity_accel(linear.c) if mpc.method != "ts" else None
        phi = reg.evaluate(model, x, linear.A, g_accel)
        if not np.all(np.isfinite(phi)):
            phi = np.nan_to_num(phi, nan=0.0, posinf=0.0, neginf=0.0)

        q_err = self._q_ref - q  # Eq 4.10
        adapting = np.empty(len(joints), dtype=bool)
        omega = np.zeros(len(joints))
        mrac_law(self.theta, phi, self._gamma, self._sigma, self._link_of, q_err, self._deadband, self.dt_s,
                 self.law != "none", adapting, omega)  # Eq 4.11, 4.12
        if self.law == "composite-mpc":
            self._learn_from_prediction(x, joints, n)
        if self.law == "composite-mpc":
            phi_pe = self._pe.regressor.evaluate(model, x, linear.A, g_accel)
            omega = omega + self._pe.omega(phi_pe)

        u_target = self._targets(x, q_goal, joints) if self.law == "composite-mpc" else None
        if self.law in ("mrac-mpc", "composite-mpc"):
            offset = np.zeros(n)
            offset[joints] = -omega  # Eq 4.8: the model sees d - Omega
            out = mpc.step(x, q_goal, accel_offset=offset, linear=linear, u_target=u_target)
        else:
            out = mpc.step(x, q_goal, linear=linear)
            if self.law == "mrac-direct":
                out = self._direct(out, linear, omega, joints, n)
        if self.law == "composite-mpc":
            self._pending = (self._predicted_velocity(x, out), phi_pe)

        # Eq 4.9 over one tick, exactly (the goal held): q_ref -> q_goal at rate alpha
        if self.reference_passthrough:
            self._q_ref = q_goal.copy()
        else:
            self._q_ref = q_goal + (self._q_ref - q_goal) * self._decay
        self.telemetry = AdaptiveTelemetry(self._q_ref.copy(), q_err, self.parameters(), omega, adapting, phi)
        return out

    def _targets(self, x: np.ndarray, q_goal: np.ndarray, joints: list[int]) -> np.ndarray | None:
        """:meth:`_pressure_targets`, recomputed when the goal changes and otherwise
        every ``_TARGET_EVERY`` ticks (they follow the slowly learnt Omega; a solve
        costs about a third of a composite tick)."""
        cached = self._target_cache
        if cached is None or cached[2] >= _TARGET_EVERY or not np.array_equal(cached[0], q_goal):
            cached = (q_goal.copy(), self._pressure_targets(x, q_goal, joints), 0)
        self._target_cache = (cached[0], cached[1], cached[2] + 1)
        return cached[1]

    def _pressure_targets(self, x: np.ndarray, q_goal: np.ndarray, joints: list[int]) -> np.ndarray | None:
        """Chamber pressures that hold q_goal in the *adapted* model (pneumatic
        arms; None otherwise): the stiffness term of Eq 3.40 then pulls
        towards pressures that hold the goal, instead of towards p_target on
        both chambers, which fights the tracking term (CT-MPC's steady
        offset). The steady-state target calculation of offset-free MPC.

        At the goal state (qd = 0, q = q_goal for the controlled links, the
        other states as measured) the adapted accelerations are
        ``(A x + c) - Omega(x)``, with Omega = theta . Phi + theta_pe . Phi_pe.
        They are affine in the controlled links' pressure differentials h
        (p+ = p_c + h, p- = p_c - h, p_c the weights' p_target: the
        co-contraction the operator chose), A and G not depending on
        pressure, so one linear solve finds the h that zeroes them all,
        coupling and the learnt terms included. The targets are then shifted
        and clipped into the pressure limits.
        """
        model = self.mpc.model
        params = getattr(model, "params", None)
        if not hasattr(params, "p_min_kpa") or not hasattr(self.weights, "p_target_kpa"):
            return None
        n = model.n_joints
        centre = np.asarray(self.weights.p_target_kpa, dtype=float)
        xg = x.copy()
        xg[:n] = 0.0
        xg[n + np.asarray(joints)] = q_goal
        plus, minus = 2 * n + np.asarray(joints), 3 * n + np.asarray(joints)
        xg[plus], xg[minus] = centre, centre
        fixed = self._fixed_state(xg)
        a_matrix, c = fixed.A, fixed.c
        rows = np.asarray(joints)
        accel = (a_matrix @ xg + c)[rows] - self._omega_at(model, xg, a_matrix, c)
        # d accel / d h_k: A's columns p+_k minus p-_k, and the same through Omega's terms
        jac = a_matrix[np.ix_(rows, plus)] - a_matrix[np.ix_(rows, minus)]
        jac -= self._omega_pressure_jacobian(a_matrix, plus, minus)
        try:
            h = np.linalg.solve(jac, -accel)
        except np.linalg.LinAlgError:
            return None
        p_plus, p_minus = centre + h, centre - h
        lo, hi = params.p_min_kpa, params.p_max_kpa
        shift = np.maximum(lo - np.minimum(p_plus, p_minus), 0.0) - np.maximum(np.maximum(p_plus, p_minus) - hi, 0.0)
        targets = np.clip(np.column_stack([p_plus + shift, p_minus + shift]), lo, hi)
        return targets if np.all(np.isfinite(targets)) else None

    def _omega_at(self, model, x: np.ndarray, a_matrix: np.ndarray, affine: np.ndarray) -> np.ndarray:
        g_accel = self._gravity_accel(affine)
        omega = self.regressor.per_link_sum(self.theta * self.regressor.evaluate(model, x, a_matrix, g_accel))
        return omega + self._pe.omega(self._pe.regressor.evaluate(model, x, a_matrix, g_accel))

    def _gravity_accel(self, affine: np.ndarray) -> np.ndarray | None:
        """M^-1 G from the Fixed-State affine term where it is exactly that (the
        pneumatic arms, Eq 3.13: c = -M^-1 G); None for Baxter, whose affine
        term is only the gravity its low level misses."""
        n = self.mpc.model.n_joints
        return -affine[:n] if isinstance(self.mpc.model, PneumaticArm) else None

    def _omega_pressure_jacobian(self, a_matrix: np.ndarray, plus: np.ndarray, minus: np.ndarray) -> np.ndarray:
        """d Omega_i / d h_k for the controlled links i, k (both regressors)."""
        jac = np.zeros((len(plus), len(plus)))
        for reg, theta in ((self.regressor, self.theta), (self._pe.regressor, self._pe.theta)):
            d_plus = reg.state_derivative(a_matrix, plus)  # (size, k)
            d_minus = reg.state_derivative(a_matrix, minus)
            weighted = theta[:, None] * (d_plus - d_minus)
            for i, seg in enumerate(reg.segments):
                jac[i] += weighted[seg].sum(axis=0)
        return jac

    def _direct(self, out: ControlOutput, linear, omega: np.ndarray, joints: list[int], n: int) -> ControlOutput:
        """Eq 4.13: Omega added to the input through its static gain on each
        link's acceleration, then clamped to the actuator limits."""
        model = self.mpc.model
        _, inputs = joint_indices(model)
        u = out.u.copy()
        gains = _static_input_gain(linear, model, n)
        for k, j in enumerate(joints):
            cols = inputs[j]
            g = gains[j, cols]
            norm = float(g @ g)
            if norm > 0.0:
                u[cols] += g / norm * omega[k]
        u = np.clip(u, model.u_min, model.u_max)
        return ControlOutput(u, out.plan, out.model)

    def _predicted_velocity(self, x: np.ndarray, out: ControlOutput) -> np.ndarray:
        """qd after one tick under the input applied by the nominal discrete model
        (no Omega): the tick's own exponential (``out.nominal``), the controlled links' rows."""
        rows = self._joints
        nominal = out.nominal
        return nominal.A[rows] @ x + nominal.B[rows] @ out.u + nominal.w[rows]

    def _learn_from_prediction(self, x: np.ndarray, joints: list[int], n: int) -> None:
        if self._pending is None:
            return
        qd_pred, phi = self._pending
        delta = (x[self._joints] - qd_pred) / self.dt_s
        self._pe.update(phi, delta)


def _static_input_gain(linear: LinearModel, model, n: int) -> np.ndarray:
    """d(steady acceleration)/du, (n, nu): the inputs' direct effect on the
    accelerations (Eq 3.9) plus, for the pneumatic arms, their effect through
    the pressures at steady state (p = -A_pp^-1 B_p u, Eq 3.12)."""
    a, b = linear.A, linear.B
    gain = b[:n].copy()
    if model.n_states > 2 * n:
        pressures = slice(2 * n, model.n_states)
        steady = -np.linalg.solve(a[pressures, pressures], b[pressures])
        gain += a[:n, pressures] @ steady
    return gain
