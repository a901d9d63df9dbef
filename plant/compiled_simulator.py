"""The simulated plant with its physics compiled: many RK4 steps in one call.

:class:`CompiledSimulatedPlant` is a :class:`~plant.simulator.SimulatedPlant`
(the same interface, configuration, sensing, payload events, faults and
seeding) whose integration runs in numba instead of calling
:meth:`ArmModel.xdot` from Python four times per 1 ms step: the true dynamics
are the arm's :class:`~plant.actuation.ActuationForm` around its rigid body
(:mod:`plant.serial_chain`, the articulated-body algorithm), integrated by the
same classical RK4 with the input held, the same pressure clipping and valve
limits. Its trajectories equal the reference simulator's to rounding (tests
hold them within 1e-9 over closed loops). Select it with
``SimulatedPlant.create(name, ..., backend="compiled")`` or
:func:`make_simulated_plant`; the experiment key ``plant.backend``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from plant.actuation import actuation_form
from plant.interface import Fault
from plant.model import ArmModel
from plant.serial_chain import WORKSPACE_ROWS, articulated_body, chain_of, gravity_at_rest
from plant.simulator import SimConfig, SimulatedPlant

__all__ = ["CompiledSimulatedPlant", "rk4_steps"]

_EVENT_TOLERANCE_S = 1e-12  # as SimulatedPlant._apply_due_events


@njit(cache=True)
def _xdot(
    rotation, translation, axis, mass, com, inertia, gravity,
    c_rotation, c_translation, c_axis, c_mass, c_com, c_inertia, c_gravity,
    torque_x, torque_u, rates_x, rates_u, compensated, mm_scale, valve, p_sat, flow_limit,
    x, u, out, tau, g, work,
):
    """out = xdot(x, u): qdd by the ABA at the actuation torque (Eq 3.4 / 3.10),
    the other rates linear (q' = qd, Eq 3.12's pressures), the valves' limits."""
    n = torque_x.shape[0]
    nx = x.shape[0]
    q = x[n:2 * n]
    qd = x[:n]
    for i in range(n):
        acc = 0.0
        for k in range(nx):
            acc += torque_x[i, k] * x[k]
        for k in range(u.shape[0]):
            acc += torque_u[i, k] * u[k]
        tau[i] = acc
    if compensated:  # the low level adds the gravity of the arm as built (Eq 3.3)
        gravity_at_rest(c_rotation, c_translation, c_axis, c_mass, c_com, c_inertia, c_gravity, q, g, work)
        for i in range(n):
            tau[i] += g[i]
    if mm_scale != 1.0:  # (sM) qdd + sC qd + G = tau: the unscaled body under (tau - G)/s + G
        gravity_at_rest(rotation, translation, axis, mass, com, inertia, gravity, q, g, work)
        for i in range(n):
            tau[i] = (tau[i] - g[i]) / mm_scale + g[i]
    articulated_body(rotation, translation, axis, mass, com, inertia, gravity, q, qd, tau, out[:n], work)
    for r in range(nx - n):
        acc = 0.0
        for k in range(nx):
            acc += rates_x[r, k] * x[k]
        for k in range(u.shape[0]):
            acc += rates_u[r, k] * u[k]
        out[n + r] = acc
    if valve:  # SimulatedPlant._dynamics: flow limit, and no filling past saturation nor venting below 0
        for r in range(2 * n, nx):
            pd = min(max(out[r], -flow_limit), flow_limit)
            if (x[r] >= p_sat and pd > 0.0) or (x[r] <= 0.0 and pd < 0.0):
                pd = 0.0
            out[r] = pd


@njit(cache=True)
def rk4_steps(
    rotation, translation, axis, mass, com, inertia, gravity,
    c_rotation, c_translation, c_axis, c_mass, c_com, c_inertia, c_gravity,
    torque_x, torque_u, rates_x, rates_u, compensated, mm_scale, pneumatic, valve, p_sat, flow_limit,
    x, u, dt, trajectory,
):
    """``len(trajectory)`` RK4 steps of dt from x with u held (rk4_step of
    :mod:`plant.integrators`), each state written to a row of ``trajectory``;
    pneumatic chambers clipped to 0..p_sat after each step. Returns whether a
    chamber reached p_sat."""
    nx = x.shape[0]
    n = torque_x.shape[0]
    k1, k2, k3, k4, stage = np.empty(nx), np.empty(nx), np.empty(nx), np.empty(nx), np.empty(nx)
    tau, g = np.empty(n), np.empty(n)
    work = np.empty((n, WORKSPACE_ROWS))
    state = x.copy()
    saturated = False
    half = 0.5 * dt
    sixth = dt / 6.0
    for step in range(trajectory.shape[0]):
        _xdot(rotation, translation, axis, mass, com, inertia, gravity,
              c_rotation, c_translation, c_axis, c_mass, c_com, c_inertia, c_gravity,
              torque_x, torque_u, rates_x, rates_u, compensated, mm_scale, valve, p_sat, flow_limit,
              state, u, k1, tau, g, work)
        for r in range(nx):
            stage[r] = state[r] + half * k1[r]
        _xdot(rotation, translation, axis, mass, com, inertia, gravity,
              c_rotation, c_translation, c_axis, c_mass, c_com, c_inertia, c_gravity,
              torque_x, torque_u, rates_x, rates_u, compensated, mm_scale, valve, p_sat, flow_limit,
              stage, u, k2, tau, g, work)
        for r in range(nx):
            stage[r] = state[r] + half * k2[r]
        _xdot(rotation, translation, axis, mass, com, inertia, gravity,
              c_rotation, c_translation, c_axis, c_mass, c_com, c_inertia, c_gravity,
              torque_x, torque_u, rates_x, rates_u, compensated, mm_scale, valve, p_sat, flow_limit,
              stage, u, k3, tau, g, work)
        for r in range(nx):
            stage[r] = state[r] + dt * k3[r]
        _xdot(rotation, translation, axis, mass, com, inertia, gravity,
              c_rotation, c_translation, c_axis, c_mass, c_com, c_inertia, c_gravity,
              torque_x, torque_u, rates_x, rates_u, compensated, mm_scale, valve, p_sat, flow_limit,
              stage, u, k4, tau, g, work)
        for r in range(nx):
            state[r] = state[r] + sixth * (k1[r] + 2.0 * (k2[r] + k3[r]) + k4[r])
        if pneumatic:
            top = -math.inf
            for r in range(2 * n, nx):
                state[r] = min(max(state[r], 0.0), p_sat)
                top = max(top, state[r])
            saturated = saturated or top >= p_sat
        trajectory[step] = state
    return saturated


class CompiledSimulatedPlant(SimulatedPlant):
    """A :class:`SimulatedPlant` whose physics run compiled (see the module docstring).

    Args are SimulatedPlant's. Raises ValueError where the arm is not a serial
    chain of revolute joints (:func:`plant.serial_chain.chain_of`).
    """

    backend = "compiled"

    def __init__(self, true_model: ArmModel, config: SimConfig | None = None, seed: int = 0) -> None:
        self._terms: tuple | None = None
        super().__init__(true_model, config, seed)

    # -- what the compiled physics read: rebuilt whenever the true model changes ----
    def _rebuild(self) -> None:
        m = self.true_model
        form = actuation_form(m)
        chain = chain_of(m.body)
        compensation = chain_of(m.compensation_body) if form.compensated else chain
        p_sat = self._p_sat_kpa if self._pneumatic else 0.0
        flow = self.config.valve_flow_limit_kpa_s
        self._terms = (
            *chain, *compensation, form.torque_x, form.torque_u, form.rates_x, form.rates_u, form.compensated,
            float(m.body.mass_matrix_scale), self._pneumatic, bool(self._pneumatic and self._valve_effects),
            float(p_sat), float(flow) if math.isfinite(flow) else 1e300,
        )

    def reset(self) -> None:
        super().reset()
        self._rebuild()

    def set_payload(self, payload_kg: float) -> None:
        super().set_payload(payload_kg)
        if self._terms is not None:
            self._rebuild()

    # -- simulation -----------------------------------------------------------------
    def step(self) -> None:
        """Integrate one physics step of ``dt_s``."""
        self._integrate(1)

    def advance(self, duration_s: float) -> None:
        """Integrate ``round(duration_s / dt_s)`` steps."""
        self._integrate(int(round(duration_s / self.config.dt_s)))

    def advance_to(self, t_s: float) -> None:
        """Integrate up to the last physics step at or before ``t_s`` (see SimulatedPlant)."""
        self._integrate(int(np.floor(t_s / self.config.dt_s + 1e-9)) - self._step_count)

    def _steps_before_next_event(self) -> int | None:
        """Steps that can run before a payload event falls due (None: no more events)."""
        if self._next_event >= len(self._schedule):
            return None
        t_event, dt = self._schedule[self._next_event][0], self.config.dt_s
        k = max(self._step_count, int(math.ceil((t_event - _EVENT_TOLERANCE_S) / dt)) - 1)
        while not t_event <= k * dt + _EVENT_TOLERANCE_S:
            k += 1
        return k - self._step_count

    def _integrate(self, steps: int) -> None:
        dt = self.config.dt_s
        while steps > 0:
            self._apply_due_events()
            until_event = self._steps_before_next_event()
            chunk = steps if until_event is None else max(1, min(steps, until_event))
            trajectory = np.empty((chunk, self._x.size))
            if rk4_steps(*self._terms, self._x, self._u, dt, trajectory):
                self._pending_faults |= Fault.PRESSURE_SATURATED
            first = self._step_count + 1
            self._step_count += chunk
            self.t_s = self._step_count * dt
            self._x = trajectory[-1].copy()
            keep = min(chunk, self._history.maxlen or chunk)
            for k in range(chunk - keep, chunk - 1):
                self._history.append(((first + k) * dt, trajectory[k].copy()))
            self._history.append((self.t_s, self._x))
            steps -= chunk
