"""The simulated plant: the true nonlinear dynamics integrated at 1 kHz.

``SimulatedPlant`` implements the plant interface (:mod:`plant.interface`)
over a ground-truth :class:`~plant.model.ArmModel` that may differ from the
controllers' nominal model on purpose, as :class:`SimConfig` says: a payload
attached and detached on a schedule, scaled link masses and inertias, scaled
stiffness / damping / pressure coefficients, sensor noise and latency,
chamber pressure saturation and a valve flow-rate limit.

Integration is RK4 at ``dt_s`` (1 ms) with the written command held between
writes (a zero-order hold, as the real 1 kHz pressure loop does); a command
takes effect at the next physics step. ``write_safe_state`` writes the safe
input: 0 kPa on every chamber, or Baxter's q_des at the q of the last read.
Given the same seed and the same sequence of calls, the trajectory is bit-for-bit
the same.

The simulator owns no thread and no clock: the console advances it.

Two backends give the same trajectories (to rounding): ``"reference"``, this
class, which calls the model's ``xdot`` from Python at every RK4 stage, and
``"compiled"``, :class:`plant.compiled_simulator.CompiledSimulatedPlant`,
which integrates in numba (fast enough to tune at scale). Pick one with
:func:`make_simulated_plant` or ``SimulatedPlant.create(..., backend=...)``.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from plant.catalog import load_model
from plant.impedance import ImpedanceArm
from plant.integrators import rk4_step
from plant.interface import Command, Fault, Measurement, PlantInfo, WriteStatus
from plant.model import ArmModel, validate_payload
from plant.pneumatic import PneumaticArm

__all__ = ["SimConfig", "SimulatedPlant", "SIM_BACKENDS", "make_simulated_plant"]

SIM_BACKENDS = ("reference", "compiled")


@dataclass(frozen=True)
class SimConfig:
    """How the true plant differs from the nominal model, and how it is sensed.

    Attributes:
        dt_s: physics step (1 kHz by default).
        payload_location: the Grub only: "com" or "end" of the link.
        payload_schedule: ``((t_s, payload_kg), ...)``: at each time the
            payload becomes ``payload_kg`` (0 detaches), e.g. pick and place.
        mass_scale, inertia_scale: per-link factors (scalar or one per joint)
            on the true links' masses and rotational inertias.
        param_scale: factors on actuation parameters by field name, e.g.
            ``{"stiffness_nm_rad": 1.2, "gamma_plus_nm_kpa": 0.9}`` (pneumatic)
            or ``{"kd_nms_rad": 3.0}`` (Baxter).
        q_noise_std_rad, qd_noise_std_rad_s, pressure_noise_std_kpa: white
            Gaussian sensor noise.
        sensor_latency_s: measurements are this old when read (whole steps).
        pressure_saturation_kpa: chambers cannot exceed this (the supply);
            ``None`` means the plant's p_max. They never go below 0 (vented).
        valve_flow_limit_kpa_s: the largest rate of pressure change the valves
            can produce (``inf``: no limit).
        initial_q_rad: initial joint angles (default zero, at rest); the input
            starts at the rest input either way.
    """

    dt_s: float = 0.001
    payload_location: str | None = None
    payload_schedule: tuple[tuple[float, float], ...] = ()
    mass_scale: float | tuple[float, ...] = 1.0
    inertia_scale: float | tuple[float, ...] = 1.0
    param_scale: Mapping[str, float] = field(default_factory=dict)
    q_noise_std_rad: float = 0.0
    qd_noise_std_rad_s: float = 0.0
    pressure_noise_std_kpa: float = 0.0
    sensor_latency_s: float = 0.0
    pressure_saturation_kpa: float | None = None
    valve_flow_limit_kpa_s: float = math.inf
    initial_q_rad: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        checks = {
            "dt_s": self.dt_s > 0 and math.isfinite(self.dt_s),
            "q_noise_std_rad": self.q_noise_std_rad >= 0,
            "qd_noise_std_rad_s": self.qd_noise_std_rad_s >= 0,
            "pressure_noise_std_kpa": self.pressure_noise_std_kpa >= 0,
            "sensor_latency_s": 0 <= self.sensor_latency_s < 10,
            "valve_flow_limit_kpa_s": self.valve_flow_limit_kpa_s > 0,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid simulator settings: {', '.join(f'{k}={getattr(self, k)!r}' for k in bad)}")
        for t, _kg in self.payload_schedule:
            if not (math.isfinite(t) and t >= 0):
                raise ValueError(f"payload_schedule times must be finite and >= 0, got {t!r}")


class SimulatedPlant:
    """A simulated arm behind the plant interface (see module docstring).

    Args:
        true_model: the ground truth; the simulator takes its own copy.
        config: deviations and sensing (the model's payload is the initial one).
        seed: seed of the sensor-noise generator.
    """

    def __init__(self, true_model: ArmModel, config: SimConfig | None = None, seed: int = 0) -> None:
        self.config = config or SimConfig()
        self.seed = int(seed)
        self._nominal_payload_kg = true_model.payload_kg
        self.true_model = self._apply_deviations(true_model.copy(), self.config)
        self._pneumatic = isinstance(self.true_model, PneumaticArm)
        m = self.true_model
        n = m.n_joints
        if self._pneumatic:
            p_sat = self.config.pressure_saturation_kpa
            self._p_sat_kpa = m.params.p_max_kpa if p_sat is None else float(p_sat)
            self._valve_effects = (
                self._p_sat_kpa < m.params.p_max_kpa or math.isfinite(self.config.valve_flow_limit_kpa_s)
            )
        self._latency_steps = int(round(self.config.sensor_latency_s / self.config.dt_s))
        self._schedule = sorted((float(t), float(kg)) for t, kg in self.config.payload_schedule)
        for _, kg in self._schedule:
            validate_payload(kg, m.max_payload_kg, m.name)
        self.info = PlantInfo(
            name=m.name,
            joint_names=m.joint_names,
            q_min_rad=m.q_min_rad,
            q_max_rad=m.q_max_rad,
            input_kind=m.input_kind,
            input_names=m.input_names,
            u_min=m.u_min,
            u_max=m.u_max,
            urdf_path=m.viewer_urdf_path,
            max_payload_kg=m.max_payload_kg,
            rate_hz=1.0 / self.config.dt_s,
            payload_frame=m.payload_mount.frame,
            payload_offset_m=tuple(float(v) for v in m.payload_mount.offset_m),
        )
        if self.config.initial_q_rad is not None and len(self.config.initial_q_rad) != n:
            raise ValueError(f"initial_q_rad needs {n} values for {m.name}")
        self.reset()

    @classmethod
    def create(
        cls,
        name: str,
        payload_kg: float = 0.0,
        config: SimConfig | None = None,
        seed: int = 0,
        joints: tuple[str, ...] | None = None,
        backend: str = "reference",
    ) -> "SimulatedPlant":
        """A simulator of plant ``name`` (see :func:`plant.load_model`; ``joints``
        keeps a sub-arm, the other joints locked) on ``backend`` (:data:`SIM_BACKENDS`)."""
        config = config or SimConfig()
        return make_simulated_plant(load_model(name, payload_kg, config.payload_location, joints), config, seed, backend)

    @staticmethod
    def _apply_deviations(model: ArmModel, config: SimConfig) -> ArmModel:
        if config.mass_scale != 1.0 or config.inertia_scale != 1.0:
            if isinstance(model, ImpedanceArm):  # the robot's low level does not know
                model = model.perturbed(config.mass_scale, config.inertia_scale, low_level_knows=False)
            else:
                model = model.perturbed(config.mass_scale, config.inertia_scale)
        if config.param_scale:
            names = set(model.params.__dataclass_fields__)
            unknown = set(config.param_scale) - names
            if unknown:
                raise ValueError(f"param_scale: unknown {model.name} parameters {sorted(unknown)}")
            model.params = model.params.scaled(**config.param_scale)
        return model

    # -- lifecycle ----------------------------------------------------------
    def reset(self) -> None:
        """Back to t = 0 at rest, the initial payload and input, the same seed."""
        m = self.true_model
        m.body.set_payload(self._nominal_payload_kg, m.payload_mount)
        self._next_event = 0
        self.t_s = 0.0
        self._step_count = 0
        self._u = m.rest_input()
        x = m.rest_state()
        if self.config.initial_q_rad is not None:
            x[m.n_joints : 2 * m.n_joints] = self.config.initial_q_rad
        self._x = x
        self._rng = np.random.default_rng(self.seed)
        self._pending_faults = Fault.NONE
        self._history: collections.deque[tuple[float, np.ndarray]] = collections.deque(
            [(self.t_s, self._x.copy())], maxlen=self._latency_steps + 1
        )
        self._measured_q = self._x[m.n_joints : 2 * m.n_joints].copy()  # q of the last read (Baxter's hold)
        self._safe_u: np.ndarray | None = None  # the safe input while write_safe_state holds it
        self._apply_due_events()

    # -- the plant interface ------------------------------------------------
    def read(self) -> Measurement:
        """The measurement ``sensor_latency_s`` old, with sensor noise."""
        t, x = self._history[0]
        n = self.true_model.n_joints
        c = self.config
        qd, q = x[:n].copy(), x[n : 2 * n].copy()
        if c.q_noise_std_rad > 0:
            q += self._rng.normal(0.0, c.q_noise_std_rad, n)
        if c.qd_noise_std_rad_s > 0:
            qd += self._rng.normal(0.0, c.qd_noise_std_rad_s, n)
        if self._pneumatic:
            p = x[2 * n :].copy()
            if c.pressure_noise_std_kpa > 0:
                p += self._rng.normal(0.0, c.pressure_noise_std_kpa, 2 * n)
            pp, pm = p[:n], p[n:]
        else:
            pp = pm = np.zeros(0)
        faults, self._pending_faults = self._pending_faults, Fault.NONE
        self._measured_q = q.copy()
        return Measurement(t_s=t, q_rad=q, qd_rad_s=qd, p_plus_kpa=pp, p_minus_kpa=pm, faults=faults)

    def write(self, command: Command) -> WriteStatus:
        """Hold ``command.u`` from the next physics step on (clamped to the
        input limits); a command of the wrong size or with NaN/inf is rejected
        and the previous input kept."""
        try:
            u = np.asarray(command.u, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            return self._reject(f"command is not numeric: {command.u!r}")
        if u.size != self.info.n_inputs:
            return self._reject(f"command has {u.size} values; {self.info.name} takes {self.info.n_inputs}")
        if not np.all(np.isfinite(u)):
            bad = [self.info.input_names[i] for i in np.flatnonzero(~np.isfinite(u))]
            return self._reject(f"command has non-finite values for {', '.join(bad)}")
        clamped = np.clip(u, self.info.u_min, self.info.u_max)
        faults = Fault.NONE
        message = ""
        if not np.array_equal(clamped, u):
            faults = Fault.CLAMPED_COMMAND
            message = "command clamped to the input limits"
            self._pending_faults |= faults
        self._u = clamped
        self._safe_u = None
        return WriteStatus(ok=True, applied=clamped.copy(), faults=faults, message=message)

    def write_safe_state(self) -> WriteStatus:
        """Hold the safe input from the next physics step on: 0 kPa on every chamber
        (clipped to the input limits), or Baxter's q_des at the q of the last
        :meth:`read` (its sensors: with their noise and latency; the input held when
        that q is not finite), clipped to the input limits. Taken once: repeated calls
        hold the same input until a :meth:`write` is accepted. The valves' flow limit
        still acts (physics); no command path is slowed here."""
        if self._safe_u is None:
            if self._pneumatic:
                target = np.zeros(self.info.n_inputs)
            else:
                q = self._measured_q
                target = q if q.shape == (self.info.n_inputs,) and np.all(np.isfinite(q)) else self._u
            self._safe_u = np.clip(target, self.info.u_min, self.info.u_max)
        self._u = self._safe_u.copy()
        return WriteStatus(ok=True, applied=self._u.copy(), message="safe state")

    def _reject(self, message: str) -> WriteStatus:
        self._pending_faults |= Fault.REJECTED_COMMAND
        return WriteStatus(ok=False, applied=self._u.copy(), faults=Fault.REJECTED_COMMAND, message=message)

    # -- simulation ---------------------------------------------------------
    @property
    def dt_s(self) -> float:
        return self.config.dt_s

    @property
    def u(self) -> np.ndarray:
        """The input held now."""
        return self._u.copy()

    @property
    def state(self) -> np.ndarray:
        """The true state now (no noise, no latency)."""
        return self._x.copy()

    @property
    def payload_kg(self) -> float:
        return self.true_model.payload_kg

    def rest_input(self) -> np.ndarray:
        """The input that holds the arm at rest at q = 0."""
        return self.true_model.rest_input()

    def set_payload(self, payload_kg: float) -> None:
        """Attach ``payload_kg`` now (0 detaches). Raises ValueError for a bad value."""
        kg = validate_payload(payload_kg, self.true_model.max_payload_kg, self.info.name)
        self.true_model.body.set_payload(kg, self.true_model.payload_mount)

    def step(self) -> None:
        """Integrate one physics step of ``dt_s``."""
        self._apply_due_events()
        x = rk4_step(self._dynamics, self._x, self._u, self.config.dt_s)
        if self._pneumatic:
            n = self.true_model.n_joints
            p = x[2 * n :]
            np.clip(p, 0.0, self._p_sat_kpa, out=p)
            if p.max() >= self._p_sat_kpa:
                self._pending_faults |= Fault.PRESSURE_SATURATED
        self._step_count += 1
        self.t_s = self._step_count * self.config.dt_s
        self._x = x
        self._history.append((self.t_s, x))

    def advance(self, duration_s: float) -> None:
        """Integrate ``round(duration_s / dt_s)`` steps."""
        for _ in range(int(round(duration_s / self.config.dt_s))):
            self.step()

    def advance_to(self, t_s: float) -> None:
        """Integrate up to the last physics step at or before ``t_s``.

        A controller running at a rate that is not a divisor of the physics
        rate (300 Hz over 1 kHz) calls this with its own tick times, so plant
        time never drifts from controller time; each command then takes effect
        at the first physics step after it is written, as on the real valves.
        """
        target = int(np.floor(t_s / self.config.dt_s + 1e-9))
        for _ in range(target - self._step_count):
            self.step()

    def _dynamics(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        xd = self.true_model.xdot(x, u)
        if self._pneumatic and self._valve_effects:
            n = self.true_model.n_joints
            p, pd = x[2 * n :], xd[2 * n :]
            np.clip(pd, -self.config.valve_flow_limit_kpa_s, self.config.valve_flow_limit_kpa_s, out=pd)
            pd[(p >= self._p_sat_kpa) & (pd > 0)] = 0.0
            pd[(p <= 0.0) & (pd < 0)] = 0.0
        return xd

    def _apply_due_events(self) -> None:
        while self._next_event < len(self._schedule) and self._schedule[self._next_event][0] <= self.t_s + 1e-12:
            self.set_payload(self._schedule[self._next_event][1])
            self._next_event += 1


def make_simulated_plant(
    true_model: ArmModel, config: SimConfig | None = None, seed: int = 0, backend: str = "reference"
) -> SimulatedPlant:
    """A simulator of ``true_model`` on ``backend``: "reference" (:class:`SimulatedPlant`)
    or "compiled" (:class:`plant.compiled_simulator.CompiledSimulatedPlant`)."""
    if backend == "reference":
        return SimulatedPlant(true_model, config, seed)
    if backend == "compiled":
        from plant.compiled_simulator import CompiledSimulatedPlant  # it builds on this module

        return CompiledSimulatedPlant(true_model, config, seed)
    raise ValueError(f"unknown simulator backend {backend!r}; choose one of {', '.join(SIM_BACKENDS)}")
