"""`Quadrotor`: airframe + PX4-like inner loop + disturbances + sensors/estimator, stepped with
attitude + thrust setpoints (what PX4 takes in OFFBOARD attitude mode).

    quad = Quadrotor(f450_jetson(), SimConfig(), seed=3, disturbances="outdoor")
    quad.reset(pos=(0, 0, 0), yaw=0.0)        # on the ground, motors idle
    quad.step(AttitudeThrust(...), 0.01)      # several physics steps holding the setpoint
    quad.truth, quad.measured(), quad.limits, quad.t

Controllers see `measured()` (sensors + estimator, or the truth under a profile with perfect
sensors), metrics use `truth`. `limits` are the NOMINAL airframe's: under mass uncertainty the
controller does not know the true mass.
"""
from __future__ import annotations

import math

import numpy as np

from services.common.flight import AttitudeThrust, VehicleLimits, VehicleState
from services.common.frames import quat_to_euler
from services.shared.airframes import Airframe, get_airframe
from services.sim.config import DisturbanceProfile, SimConfig
from services.sim.disturbances import Disturbances
from services.sim.dynamics import (N_S, S_FINST, S_FSUM, S_GYRO, S_NF, S_ONGROUND, S_PHASE,
                                   S_TDNEW, S_TOUCHDOWN, advance, new_state, pack_params)
from services.sim.inner_loop import (S_MIXSAT, S_RATESP, S_TAU, S_THR_ALLOC, S_U,
                                     pack_inner_params)
from services.sim.sensors import SensorSuite
from services.sim._jit import njit


@njit
def quat_mul_into(a, b, out):
    out[0] = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3]
    out[1] = a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2]
    out[2] = a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1]
    out[3] = a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]


class Quadrotor:
    def __init__(self, airframe: Airframe | str, config: SimConfig | None = None, seed: int = 0,
                 disturbances: DisturbanceProfile | str | None = None):
        self.config = config if config is not None else SimConfig()
        if not isinstance(self.config, SimConfig):
            raise ValueError(f"config must be a SimConfig, got {type(config).__name__}")
        self.airframe = get_airframe(airframe) if isinstance(airframe, str) else airframe
        if not isinstance(self.airframe, Airframe):
            raise ValueError(f"airframe must be an Airframe or a preset name, got {airframe!r}")
        if disturbances is None:
            disturbances = self.config.disturbances
        if isinstance(disturbances, str):
            if disturbances not in self.config.profiles:
                raise ValueError(f"unknown disturbance profile {disturbances!r}; known: "
                                 f"{sorted(self.config.profiles)}")
            self.profile_name = disturbances
            disturbances = self.config.profiles[disturbances]
        else:
            self.profile_name = "custom"
        if not isinstance(disturbances, DisturbanceProfile):
            raise ValueError(f"disturbances must be a profile or its name, got {disturbances!r}")
        self.profile = disturbances
        if not isinstance(seed, (int, np.integer)):
            raise ValueError(f"seed must be an int, got {seed!r}")
        self.seed = int(seed)
        # the true airframe differs from the nominal one by the profile's uncertainty
        self.true_airframe = self.airframe.perturbed(disturbances.mass_factor,
                                                     disturbances.inertia_factor)
        self._P = pack_params(self.true_airframe, disturbances.imbalance_force_n)
        self._C = pack_inner_params(self.config.inner)
        self._limits = self.airframe.limits(self.config.thr_min, self.config.tilt_max_deg)
        self._thrust_full = self.airframe.thrust_max_n
        self._sp = np.zeros(6)
        self.set_physics_hz(self.config.physics_hz)
        self.reset()

    # ---- configuration ---------------------------------------------------------------------
    def set_physics_hz(self, physics_hz: float) -> None:
        """Change the RK4 rate (must stay a whole multiple of the rate-loop and env rates)."""
        cfg = self.config
        if not (math.isfinite(physics_hz) and physics_hz >= 100.0):
            raise ValueError(f"physics_hz must be >= 100, got {physics_hz!r}")
        for name, hz in (("rate_loop_hz", cfg.rate_loop_hz), ("env_hz", cfg.env_hz)):
            r = physics_hz / hz
            if abs(r - round(r)) > 1e-9 or round(r) < 1:
                raise ValueError(f"physics_hz {physics_hz} must be a whole multiple of {name} {hz}")
        self.physics_hz = float(physics_hz)
        self._dt = 1.0 / self.physics_hz
        self._rate_div = int(round(physics_hz / cfg.rate_loop_hz))
        self._env_div = int(round(physics_hz / cfg.env_hz))
        self._zero_noise = np.zeros((self._env_div, 3))

    # ---- life cycle --------------------------------------------------------------------------
    def reset(self, pos=(0.0, 0.0, 0.0), yaw: float = 0.0, airborne: bool = False) -> None:
        """Put the vehicle at pos with the given yaw [rad]: on the ground with motors idle, or,
        with airborne=True, hovering there (rotors at hover speed). Re-seeds every
        disturbance, so a reset run repeats exactly."""
        p = np.asarray(pos, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"pos must be 3 finite values, got {pos!r}")
        if p[2] < 0.0:
            raise ValueError(f"pos z must be >= 0 (ground at z = 0), got {p[2]}")
        if not math.isfinite(yaw):
            raise ValueError(f"yaw must be finite, got {yaw!r}")
        if not airborne:
            p[2] = 0.0
        self._x, self._S = new_state()
        self._x[0:3] = p
        self._x[6] = math.cos(0.5 * yaw)
        self._x[9] = math.sin(0.5 * yaw)
        self._dist = Disturbances(self.profile, self.seed)
        self._S[S_PHASE:S_PHASE + 4] = self._dist.rotor_phases
        af = self.true_airframe
        if airborne:
            w_hover = math.sqrt(af.mass_kg * 9.80665 / (4.0 * af.k_thrust))
            self._x[13:17] = min(w_hover, af.rotor_speed_max_rad_s)
            self._S[S_U:S_U + 4] = (w_hover / af.rotor_speed_max_rad_s) ** 2
        else:
            self._x[13:17] = af.rotor_speed_min_rad_s
            self._S[S_ONGROUND] = 1.0
        self._perfect = bool(self.profile.sensors.perfect)
        self._sensors = None if self._perfect else SensorSuite(
            self.profile.sensors, self._dist.sensor_seed, 1.0 / self.config.env_hz)
        if self._sensors is not None:
            self._sensors.init_estimate(self._x[0:3], self._x[3:6])
            self._qerr = self._sensors.q_err
            self._gbias = self._sensors.gyro_bias
        else:
            self._qerr = np.array([1.0, 0.0, 0.0, 0.0])
            self._gbias = np.zeros(3)
        self._n_phys = 0
        self._t = 0.0
        self._qm = np.zeros(4)
        self._qm_n = -1
        self._sp[:] = (self._x[6], 0.0, 0.0, self._x[9], 0.0, 0.0)
        self.imu_accel = np.array([0.0, 0.0, 9.80665])
        self.touchdowns: list[tuple[float, float]] = []   # (t, speed) of each landing

    # ---- stepping ----------------------------------------------------------------------------
    def step(self, sp: AttitudeThrust, dt: float) -> None:
        """Integrate dt seconds (a whole number of physics steps) holding the setpoint sp."""
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a finite number > 0, got {dt!r}")
        n_total = int(round(dt * self.physics_hz))
        if n_total < 1 or abs(n_total - dt * self.physics_hz) > 1e-6:
            raise ValueError(f"dt {dt} s is not a whole number of physics steps "
                             f"(1/{self.physics_hz:g} s)")
        thrust = sp.thrust_n
        q = sp.q_d
        if not (math.isfinite(thrust) and thrust >= 0.0):
            raise ValueError(f"setpoint thrust_n must be finite and >= 0, got {thrust!r}")
        qw, qx, qy, qz = float(q[0]), float(q[1]), float(q[2]), float(q[3])
        n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if not (math.isfinite(n) and n > 1e-9):
            raise ValueError(f"setpoint q_d must be a finite non-zero quaternion, got {q!r}")
        yr = float(sp.yaw_rate_ff)
        if not math.isfinite(yr):
            raise ValueError(f"setpoint yaw_rate_ff must be finite, got {yr!r}")
        spa = self._sp
        spa[0] = qw / n
        spa[1] = qx / n
        spa[2] = qy / n
        spa[3] = qz / n
        spa[4] = thrust / self._thrust_full
        spa[5] = yr
        x, S, env_div = self._x, self._S, self._env_div
        dist, sens = self._dist, self._sensors
        remaining = n_total
        while remaining > 0:
            phase = self._n_phys % env_div
            n = min(remaining, env_div - phase)
            if phase == 0:
                env_dt = env_div * self._dt
                wind = dist.update_wind(self._t, env_dt, x[2], x[3:6])
                if sens is not None:
                    sens.env_tick(env_dt)
            else:
                wind = dist.wind
            gnoise = self._zero_noise if sens is None else sens.gyro_noise(n)
            advance(x, S, self._P, self._C, spa, wind, self._gbias, self._qerr, gnoise, n,
                    self._dt, self._rate_div)
            self._n_phys += n
            remaining -= n
            self._t = self._n_phys * self._dt
            if S[S_TDNEW] > 0.5:
                S[S_TDNEW] = 0.0
                self.touchdowns.append((self._t, float(S[S_TOUCHDOWN])))
            if self._n_phys % env_div == 0:
                self._end_env_step(env_div * self._dt)

    def _end_env_step(self, env_dt: float) -> None:
        S = self._S
        nf = S[S_NF]
        if nf > 0:
            f = S[S_FSUM:S_FSUM + 3] / nf
        else:
            f = S[S_FINST:S_FINST + 3].copy()
        S[S_FSUM:S_FSUM + 3] = 0.0
        S[S_NF] = 0.0
        if self._sensors is None:
            self.imu_accel = f
            return
        sens = self._sensors
        qm = self._measured_q()
        sens.estimate(self._t, self._x[0:3], self._x[3:6], self._x[6:10], qm, f, int(nf), env_dt)
        self.imu_accel = sens.accel_meas.copy()

    def _measured_q(self) -> np.ndarray:
        """Estimated attitude = true attitude (x) estimate error (cached per physics step)."""
        if self._qm_n != self._n_phys:
            quat_mul_into(self._x[6:10], self._qerr, self._qm)
            self._qm_n = self._n_phys
        return self._qm

    # ---- observation -------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self._t

    @property
    def position(self) -> np.ndarray:
        """The true position (ENU, m): a read-only view, no copy."""
        v = self._x[0:3]
        v.flags.writeable = False
        return v

    @property
    def truth(self) -> VehicleState:
        x = self._x
        return VehicleState(t=self._t, pos=x[0:3].copy(), vel=x[3:6].copy(), q=x[6:10].copy(),
                            omega=x[10:13].copy())

    def measured(self) -> VehicleState:
        """What the sensors + estimator say now (the truth when the profile's sensors are
        perfect)."""
        if self._sensors is None:
            return self.truth
        s = self._sensors
        return VehicleState(t=self._t, pos=s.pos, vel=s.vel, q=self._measured_q().copy(),
                            omega=self._S[S_GYRO:S_GYRO + 3].copy())

    @property
    def limits(self) -> VehicleLimits:
        return self._limits

    @property
    def euler(self) -> tuple[float, float, float]:
        """True (roll, pitch, yaw) [rad]."""
        return quat_to_euler(self._x[6:10])

    @property
    def rotor_speeds(self) -> np.ndarray:
        return self._x[13:17].copy()

    @property
    def rotor_commands(self) -> np.ndarray:
        """Last mixer outputs u in [0, 1] (PX4 order)."""
        return self._S[S_U:S_U + 4].copy()

    @property
    def rate_setpoint(self) -> np.ndarray:
        return self._S[S_RATESP:S_RATESP + 3].copy()

    @property
    def torque_setpoint(self) -> np.ndarray:
        """Last normalised torque demand of the rate loop."""
        return self._S[S_TAU:S_TAU + 3].copy()

    @property
    def mixer_saturated(self) -> bool:
        return bool(self._S[S_MIXSAT] > 0.5)

    @property
    def thrust_allocated(self) -> float:
        """Collective thrust the mixer delivered, normalised."""
        return float(self._S[S_THR_ALLOC])

    @property
    def imu_gyro(self) -> np.ndarray:
        return self._S[S_GYRO:S_GYRO + 3].copy()

    @property
    def imu_accel_inst(self) -> np.ndarray:
        """Noise-free specific force at the last physics step (body, m/s^2): shows the
        rotor-imbalance vibration that the step mean `imu_accel` averages down."""
        return self._S[S_FINST:S_FINST + 3].copy()

    @property
    def wind(self) -> np.ndarray:
        return self._dist.wind.copy()

    @property
    def disturbances(self) -> Disturbances:
        return self._dist

    @property
    def sensors(self) -> SensorSuite | None:
        return self._sensors

    @property
    def on_ground(self) -> bool:
        return bool(self._S[S_ONGROUND] > 0.5)

    @property
    def touchdown_speed(self) -> float:
        return float(self._S[S_TOUCHDOWN])

    def state_vector(self) -> np.ndarray:
        """The raw 17-state (pos, vel, q, omega, rotor speeds), a copy."""
        return self._x.copy()


assert N_S > S_GYRO  # layout sanity (import-time)
