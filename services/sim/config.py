"""Tunables of services/sim: one section (`[sim]`) of the project's one config
(sar_app.config). Every tunable has a documented default here, none lives in code.

Disturbance profiles are named presets in `[sim.profiles.<name>]`; `nominal` (no disturbance,
perfect sensors) and `outdoor` (the issue's outdoor scenario) are built in, and a TOML file may
add more or change them (a `[sim.profiles.<name>]` table replaces that whole preset: give every
field that should differ from DisturbanceProfile's defaults, which are the nominal ones).
`[sim] disturbances = "<name>"` picks the one a run uses.
"""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from services.shared.camera_config import CameraConfig, WorldConfig
from services.sim.px4_config import Px4SitlConfig


class InnerLoopConfig(BaseModel):
    """PX4's attitude + rate controller (mc_att_control / mc_rate_control) defaults
    (PX4-FACTS.md; rate limits, yaw weight, integrator limits and D-term filter are PX4's own
    parameter defaults: MC_*RATE_MAX, MC_YAW_WEIGHT, MC_*R_INT_LIM, IMU_GYRO_CUTOFF, IMU_DGYRO_CUTOFF,
    as in the PX4 tree of docs/PX4_SITL.md).
    Rate gains are in PX4's normalised torque units (1 = the torque of full differential
    thrust/drag on the mixer's normalised scale, +-1/sqrt(2) per rotor for roll and pitch on a
    quad X, as PX4's allocator); the sim converts through the airframe."""
    model_config = ConfigDict(extra="forbid")
    roll_p: float = 6.5
    pitch_p: float = 6.5
    yaw_p: float = 2.8
    yaw_weight: float = Field(0.4, ge=0.0, le=1.0, description="MC_YAW_WEIGHT")
    roll_rate_max_deg_s: float = 220.0
    pitch_rate_max_deg_s: float = 220.0
    yaw_rate_max_deg_s: float = 200.0
    roll_rate_p: float = 0.15
    roll_rate_i: float = 0.2
    roll_rate_d: float = 0.003
    pitch_rate_p: float = 0.15
    pitch_rate_i: float = 0.2
    pitch_rate_d: float = 0.003
    yaw_rate_p: float = 0.2
    yaw_rate_i: float = 0.1
    yaw_rate_d: float = 0.0
    rate_int_lim: float = Field(0.3, ge=0.0, description="MC_RR/PR/YR_INT_LIM")
    dgyro_cutoff_hz: float = Field(30.0, gt=0.0, description="IMU_DGYRO_CUTOFF (D-term filter, first order)")
    gyro_cutoff_hz: float = Field(40.0, ge=0.0, description="IMU_GYRO_CUTOFF (2nd-order Butterworth "
                                  "on the rate loop's gyro; 0: off)")
    # PX4 control allocator: yaw may use 15 % headroom above full throttle before giving way.
    yaw_headroom: float = 0.15


class SensorNoiseConfig(BaseModel):
    """The paper's sensors: M8N GPS (x, y), Benewake TF02-Pro lidar (z), Pixhawk IMU.
    `perfect = true` hands the controllers the true state (the nominal profile)."""
    model_config = ConfigDict(extra="forbid")
    perfect: bool = True
    gps_rate_hz: float = Field(10.0, gt=0.0, le=50.0, description="u-blox M8N, GPS-only 10 Hz")
    gps_latency_s: float = Field(0.1, ge=0.0, le=1.0)
    gps_white_m: float = Field(0.3, ge=0.0, description="per-fix white position noise (1 sigma)")
    gps_walk_m: float = Field(0.5, ge=0.0, description="Gauss-Markov drift, stationary 1 sigma")
    gps_walk_tau_s: float = Field(120.0, gt=0.0, description="drift correlation time")
    gps_vel_white_m_s: float = Field(0.08, ge=0.0, description="Doppler velocity noise")
    lidar_rate_hz: float = Field(100.0, gt=0.0, le=1000.0, description="TF02-Pro frame rate")
    lidar_white_m: float = Field(0.02, ge=0.0, description="range noise floor (1 sigma)")
    lidar_white_frac: float = Field(0.005, ge=0.0, description="extra noise per metre of range")
    lidar_range_min_m: float = 0.1
    lidar_range_max_m: float = Field(40.0, description="TF02-Pro 0.1-40 m (90 % reflectivity)")
    lidar_mount_height_m: float = Field(0.15, ge=0.0, description="lidar above the skid bottom")
    gyro_white_rad_s: float = Field(0.003, ge=0.0, description="per rate-loop sample")
    gyro_bias_rad_s: float = Field(0.002, ge=0.0, description="residual bias (1 sigma, per run)")
    accel_white_m_s2: float = Field(0.05, ge=0.0, description="per physics sample")
    accel_bias_m_s2: float = Field(0.03, ge=0.0)
    att_err_tilt_deg: float = Field(0.3, ge=0.0, description="EKF roll/pitch error (1 sigma)")
    att_err_yaw_deg: float = Field(1.0, ge=0.0, description="EKF yaw error (1 sigma)")
    att_err_tau_s: float = Field(10.0, gt=0.0)
    # Estimator (per-axis Kalman filter on IMU acceleration + GPS / lidar)
    est_accel_psd: float = Field(0.05, gt=0.0, description="process noise (m/s^2)^2/Hz")


class WindConfig(BaseModel):
    """Steady wind (speed drawn per seed in [speed_min, speed_max]) + MIL-F-8785C low-altitude
    Dryden turbulence with W20 = the steady wind speed times `turbulence_scale`."""
    model_config = ConfigDict(extra="forbid")
    speed_min_m_s: float = Field(0.0, ge=0.0)
    speed_max_m_s: float = Field(0.0, ge=0.0)
    direction_deg: float | None = Field(None, description="blowing towards, ENU from east CCW; "
                                                          "None = drawn per seed")
    dryden: bool = False
    turbulence_scale: float = Field(1.0, ge=0.0)

    @model_validator(mode="after")
    def _check(self):
        if self.speed_max_m_s < self.speed_min_m_s:
            raise ValueError("wind speed_max_m_s must be >= speed_min_m_s")
        return self


class GustConfig(BaseModel):
    """Discrete (1 - cos) gusts, arriving as a Poisson process."""
    model_config = ConfigDict(extra="forbid")
    rate_per_min: float = Field(0.0, ge=0.0)
    amplitude_min_m_s: float = Field(1.0, ge=0.0)
    amplitude_max_m_s: float = Field(3.0, ge=0.0)
    duration_min_s: float = Field(1.0, gt=0.0)
    duration_max_s: float = Field(3.0, gt=0.0)
    direction_spread_deg: float = Field(30.0, ge=0.0, description="about the steady wind's")


class DisturbanceProfile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    wind: WindConfig = Field(default_factory=WindConfig)
    gusts: GustConfig = Field(default_factory=GustConfig)
    mass_factor: float = Field(1.0, gt=0.0, description="true mass / nominal (payload)")
    inertia_factor: float = Field(1.0, gt=0.0)
    # Rotor imbalance: an in-plane force rotating at each rotor's speed, amplitude at w_max
    # (scales with w^2), random phase per rotor.
    imbalance_force_n: float = Field(0.0, ge=0.0)
    sensors: SensorNoiseConfig = Field(default_factory=SensorNoiseConfig)


def _default_profiles() -> dict[str, DisturbanceProfile]:
    return {
        "nominal": DisturbanceProfile(),
        "outdoor": DisturbanceProfile(
            wind=WindConfig(speed_min_m_s=3.0, speed_max_m_s=5.0, dryden=True),
            gusts=GustConfig(rate_per_min=2.0, amplitude_min_m_s=1.0, amplitude_max_m_s=3.0),
            mass_factor=1.15, inertia_factor=1.15, imbalance_force_n=1.5,
            sensors=SensorNoiseConfig(perfect=False)),
    }


class FailsafeConfig(BaseModel):
    """Setpoint-loss failsafe (PX4 COM_OF_LOSS_T 1 s, then hold, then land)."""
    model_config = ConfigDict(extra="forbid")
    loss_timeout_s: float = Field(1.0, gt=0.0, description="COM_OF_LOSS_T")
    hold_s: float = Field(5.0, ge=0.0, description="hold position this long before landing")
    land_speed_m_s: float = Field(0.7, gt=0.0, description="MPC_LAND_SPEED")


class LockstepConfig(BaseModel):
    """The clock owner's side of lockstep time (run.clock = "lockstep", services/sim/lockstep_gates.py).
    A member that holds a tick back longer than its stall time is reported and left out of
    the lockstep until it catches up again (a dead or stopped service must not freeze the run;
    the fault tests' failsafes still fire). Stall times are wall seconds."""
    model_config = ConfigDict(extra="forbid")
    owner: str = Field("v0", description="vehicle whose sim owns the clock")
    max_frames_in_flight: int = Field(3, ge=1, le=16,
                                      description="camera frames triggered, not yet detected")
    # The detector's latency as the run models it: each frame is done before sim time passes
    # its capture time + this, and the planner takes a person report at its stamp + this (the
    # same tick whatever the machine); meanwhile the vehicle flies on (frames in flight).
    detection_latency_s: float = Field(1.0, gt=0.0, le=30.0)
    # `clock` goes out at this rate of sim time (and whenever a member is due): every process
    # decodes each one, so not at every control tick
    clock_hz: float = Field(50.0, gt=0.0, le=1000.0)
    # A controller (or gateway) gone from the bus is not waited for at all (its liveliness
    # token); a live one that has not answered for this long is left out.
    controller_stall_s: float = Field(10.0, gt=0.0, description="wall s without the answer")
    detector_stall_s: float = Field(30.0, gt=0.0, description="wall s without a frame done")
    executor_stall_s: float = Field(10.0, gt=0.0, description="wall s without its tick")
    sim_stall_s: float = Field(10.0, gt=0.0, description="owner: wall s without a vehicle's tick")
    # A controller whose setpoint answers a state at most this old (sim s) joins the lockstep
    # (from then on every state waits for its answer).
    controller_join_s: float = Field(0.1, gt=0.0)
    # While no controller is in the lockstep (before the mission streams, after it lands, after
    # a stall) no answer paces the ticks: the sim then runs at most this fast (x) and never
    # above run.speed, so its telemetry does not flood the link (it matters with run.speed = 0,
    # no ceiling).
    free_speed: float = Field(10.0, gt=0.0)
    # Ceiling pacing: a run behind its ceiling by more than this (wall s) restarts the pacing
    # from now rather than bursting to catch up.
    max_behind_s: float = Field(0.25, gt=0.0)


class SimConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    airframe: str = Field("f450_jetson", description="px4_sih_quadx | f450_jetson")
    physics_hz: float = Field(500.0, ge=100.0, le=10000.0, description="RK4 step rate")
    rate_loop_hz: float = Field(250.0, gt=0.0, description="PX4 attitude+rate loop (IMU_INTEG_RATE)")
    env_hz: float = Field(100.0, gt=0.0, description="wind / sensors / estimator update rate")
    control_hz: float = Field(100.0, gt=0.0, description="position-control rate (lockstep, service)")
    state_pub_hz: float = Field(100.0, gt=0.0, description="service: state publication rate")
    disturbances: str = Field("nominal", description="name of a profile in `profiles`")
    profiles: dict[str, DisturbanceProfile] = Field(default_factory=_default_profiles)
    inner: InnerLoopConfig = Field(default_factory=InnerLoopConfig)
    failsafe: FailsafeConfig = Field(default_factory=FailsafeConfig)
    thr_min: float = Field(0.12, ge=0.0, lt=1.0, description="MPC_THR_MIN (VehicleLimits)")
    tilt_max_deg: float = Field(45.0, gt=0.0, lt=90.0, description="MPC_TILTMAX_AIR")
    camera: CameraConfig = Field(default_factory=CameraConfig)
    px4: Px4SitlConfig = Field(default_factory=Px4SitlConfig, description="PX4-like autopilot of the MAVLink endpoint")
    world: WorldConfig = Field(default_factory=WorldConfig)
    lockstep: LockstepConfig = Field(default_factory=LockstepConfig)
    # ---- the service (services/sim/service.py) ----
    # "mavlink": the PX4-like MAVLink endpoint (services/sim/mavlink_endpoint.py) decides each
    # control tick's setpoint (the paper's chain: controller -> Zenoh -> gateway -> MAVLink);
    # "zenoh": setpoints straight from the bus, the sim publishes `state` itself and runs the
    # setpoint-loss failsafe; "camera_only": no physics, the camera renders from the `state` an
    # external autopilot's gateway publishes.
    link: Literal["mavlink", "zenoh", "camera_only"] = "mavlink"
    home_offset_m: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="ENU start of vehicle v0 in the world frame; z must be 0")
    vehicle_spacing_m: float = Field(3.0, ge=0.0, description="vehicle i starts i * this in +x")
    truth_pub_hz: float = Field(50.0, gt=0.0, description="`truth` publication rate (sim time)")
    status_pub_hz: float = Field(2.0, gt=0.0, description="zenoh link: autopilot/status rate")
    camera_enabled: bool = Field(True, description="render and publish camera/frame")
    # Real time x speed: physics catches up after a stall, but never by more than this (sim
    # seconds); beyond it the lag is dropped and counted as an overrun (health info).
    max_lag_s: float = Field(0.25, gt=0.0)
    # camera_only: the gateway's `state` is in the world ENU frame (it places PX4's home
    # through sim.px4 home_lat/lon); true = the state is from the vehicle's own home instead,
    # so add vehicle i's start point to get the world pose the camera renders from.
    external_state_from_home: bool = False

    @model_validator(mode="after")
    def _check(self):
        ratio = self.physics_hz / self.rate_loop_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"physics_hz ({self.physics_hz}) must be a whole multiple of "
                             f"rate_loop_hz ({self.rate_loop_hz})")
        ratio = self.physics_hz / self.env_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"physics_hz ({self.physics_hz}) must be a whole multiple of "
                             f"env_hz ({self.env_hz})")
        if self.home_offset_m[2] != 0.0:
            raise ValueError(f"sim.home_offset_m z must be 0 (vehicles start on the ground), "
                             f"got {self.home_offset_m}")
        for name in ("nominal", "outdoor"):
            self.profiles.setdefault(name, _default_profiles()[name])
        if self.disturbances not in self.profiles:
            raise ValueError(f"unknown disturbance profile {self.disturbances!r}; "
                             f"known: {sorted(self.profiles)}")
        return self
