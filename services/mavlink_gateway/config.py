"""Tunables of services/mavlink_gateway: one section (`[mavlink_gateway]`) of the project's one config
(sar_app.config). Every tunable has a documented default here, none lives in code.

The link layout follows PX4 SITL and MAVROS multi_uas: vehicle i's autopilot binds UDP
`autopilot_port + i` (PX4: 14580 + i) and sends to the onboard computer at `gateway_port + i`
(PX4: 14540 + i); its ground link sends to `gcs_port + i` (14550 + i) from `gcs_bind_port + i`
(PX4: 18570 + i). The MAVLink system id of vehicle i is `system_id + i`. The sim's endpoint
reads the same fields, so one config describes both ends of the link.
"""
from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator


class TelemetryRates(BaseModel):
    """Message rates [Hz] the gateway asks for with SET_MESSAGE_INTERVAL (and the sim's endpoint
    uses as its defaults). 0 = leave the autopilot's default."""
    model_config = ConfigDict(extra="forbid")
    ATTITUDE_QUATERNION: float = Field(100.0, ge=0.0, le=500.0)
    ATTITUDE: float = Field(10.0, ge=0.0, le=500.0)
    LOCAL_POSITION_NED: float = Field(100.0, ge=0.0, le=500.0)
    GLOBAL_POSITION_INT: float = Field(10.0, ge=0.0, le=500.0)
    HOME_POSITION: float = Field(0.5, ge=0.0, le=50.0)
    SYS_STATUS: float = Field(2.0, ge=0.0, le=50.0)
    BATTERY_STATUS: float = Field(1.0, ge=0.0, le=50.0)
    EXTENDED_SYS_STATE: float = Field(2.0, ge=0.0, le=50.0)
    SYSTEM_TIME: float = Field(1.0, ge=0.0, le=50.0)

    def as_dict(self) -> dict[str, float]:
        return dict(self.model_dump())


class GatewayConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    # ---- connection
    # "" = PX4 SITL's offboard link of this vehicle: udpin:<host>:<gateway_port + i>. Any other
    # pymavlink connection string (udpin:, udpout:, tcp:, /dev/ttyACM0,921600 ...) is used as is
    # (for vehicle 0; further vehicles need `{port}` in it, replaced by gateway_port + i).
    connection: str = Field("", description="pymavlink connection string; '' = udpin:host:14540+i")
    host: str = Field("127.0.0.1", description="address of the onboard UDP link")
    gateway_port: int = Field(14540, ge=1, le=65535, description="onboard link port (+ vehicle index)")
    autopilot_port: int = Field(14580, ge=1, le=65535, description="PX4 SITL binds this (+ i)")
    gcs_port: int = Field(14550, ge=1, le=65535, description="QGroundControl / MAVProxy (+ i)")
    gcs_bind_port: int = Field(18570, ge=1, le=65535, description="autopilot's GCS-link socket (+ i)")
    system_id: int = Field(1, ge=1, le=250, description="autopilot system id of vehicle 0 (+ i)")
    component_id: int = Field(191, ge=1, le=255, description="ours: MAV_COMP_ID_ONBOARD_COMPUTER")
    heartbeat_timeout_s: float = Field(3.0, gt=0.0, le=30.0,
                                       description="wall seconds without autopilot HEARTBEAT -> link lost")
    connect_timeout_s: float = Field(30.0, gt=0.0, description="wall seconds to wait for the first HEARTBEAT")
    # ---- MAVLink 2 signing: 64 hex digits (the 32-byte secret key), or any other text, hashed
    # with SHA-256 into the key (a passphrase). "" = signing off. With a key, unsigned and
    # wrongly signed messages are rejected (and counted).
    signing_key: str = Field("", description="MAVLink 2 signing key (hex or passphrase); '' = off")
    # the same key from a file (32 raw bytes or 64 hex digits, mode 0600): what a deployment
    # should use, since an environment variable shows in `docker inspect` and /proc
    signing_key_file: str = Field("", description="MAVLink 2 signing key file (0600); '' = none")
    signing_link_id: int = Field(1, ge=0, le=255)
    # ---- setpoint stream
    setpoint_hz: float = Field(50.0, ge=20.0, le=500.0,
                               description="minimum SET_ATTITUDE_TARGET rate (timer thread)")
    setpoint_max_hz: float = Field(200.0, ge=20.0, le=1000.0,
                                   description="new controller setpoints are forwarded at once, up to this rate")
    # The controller counts as silent when its last setpoint is this old (sim seconds, on the
    # run's clock: in lockstep a loaded machine slows time instead of silencing anyone): the
    # gateway then STOPS streaming, so PX4's own offboard-loss failsafe (COM_OF_LOSS_T) acts,
    # instead of the gateway replaying a stale command forever.
    controller_timeout_s: float = Field(0.3, gt=0.0, le=5.0)
    offboard_prestream_s: float = Field(1.2, gt=1.0, le=10.0,
                                        description="stream this long (sim s) before asking for OFFBOARD")
    # Hover-thrust model (see services.shared.mavlink.convert.HoverThrustModel): normalised
    # thrust = F / (mass g) * MPC_THR_HOVER. mass_kg None = the sim airframe's nominal mass;
    # thr_hover None = read MPC_THR_HOVER from the autopilot (PARAM_REQUEST_READ).
    mass_kg: float | None = Field(None, gt=0.0, description="vehicle mass for the thrust model [kg]")
    thr_hover: float | None = Field(None, gt=0.0, lt=1.0, description="override MPC_THR_HOVER")
    # ---- commands and parameters: the link's protocol runs in wall seconds whatever the sim
    # speed (a busy CPU or a lossy radio delays answers in wall time)
    command_timeout_s: float = Field(1.0, gt=0.0, description="COMMAND_ACK wait per try (wall s)")
    command_retries: int = Field(3, ge=0, le=10, description="re-sends after the first try")
    # PARAM_REQUEST_READ is re-sent after param_timeout_s, then after twice that, ... (at most
    # param_retry_max_s), until param_deadline_s; MPC_THR_HOVER is read again in the background
    # after that until it is known (attitude setpoints wait for it).
    param_timeout_s: float = Field(0.5, gt=0.0, description="PARAM_VALUE wait, first try (wall s)")
    param_retry_max_s: float = Field(4.0, gt=0.0, description="longest wait between re-sends (wall s)")
    param_deadline_s: float = Field(30.0, gt=0.0, description="a read gives up after this (wall s)")
    takeoff_alt_m: float = Field(2.5, gt=0.0, description="default takeoff height above home [m]")
    # ---- telemetry
    rates: TelemetryRates = Field(default_factory=TelemetryRates)
    status_hz: float = Field(2.0, gt=0.0, le=50.0, description="autopilot/status publication rate")
    timesync_hz: float = Field(1.0, gt=0.0, le=20.0)
    health_window_s: float = Field(5.0, gt=0.0, description="window of the setpoint rate/gap figures")

    @field_validator("signing_key", "signing_key_file")
    @classmethod
    def _key(cls, v: str) -> str:
        return v.strip()

    @model_validator(mode="after")
    def _one_key(self):
        if self.signing_key and self.signing_key_file:
            raise ValueError("set mavlink_gateway.signing_key or signing_key_file, not both")
        return self
