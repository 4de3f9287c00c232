"""Tunables of the sim's PX4-compatible autopilot (services.sim.px4_autopilot and the MAVLink
endpoint services.sim.mavlink_endpoint): `[sim.px4]`. Defaults are PX4's parameter defaults
(named in each description) unless said otherwise. The link itself (ports, system id, signing
key, telemetry rates) is described once, in `[mavlink_gateway]`, for both ends.
The offboard-loss timing (COM_OF_LOSS_T, hold time, MPC_LAND_SPEED) is `[sim.failsafe]`.
"""
from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class Px4SitlConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    # Home: PX4 SITL's default home (PX4_HOME_LAT/LON/ALT, Zurich airfield).
    home_lat: float = Field(47.397742, ge=-90.0, le=90.0, description="home latitude [deg]")
    home_lon: float = Field(8.545594, ge=-180.0, le=180.0, description="home longitude [deg]")
    home_alt_m: float = Field(488.0, description="home altitude AMSL [m]")
    # None: the nominal airframe's m g / T_max, which is the sim's true hover throttle (its
    # thrust is linear in the normalised command); PX4-FACTS: SIH reports 0.5.
    mpc_thr_hover: float | None = Field(None, gt=0.0, lt=1.0, description="MPC_THR_HOVER")
    com_obl_rc_act: int = Field(0, ge=0, le=7, description="COM_OBL_RC_ACT (0 position/hold)")
    # PX4's default is 0; a companion-computer airframe sets bit 2 (4, offboard) so that the
    # absence of RC does not pull the vehicle out of OFFBOARD. The sim has no RC at all.
    com_rcl_except: int = Field(4, ge=0, le=7, description="COM_RCL_EXCEPT bitmask")
    nav_dll_act: int = Field(0, ge=0, le=6, description="NAV_DLL_ACT (0 disabled)")
    gf_action: int = Field(2, ge=0, le=5, description="GF_ACTION (2 hold)")
    com_low_bat_act: int = Field(0, ge=0, le=3, description="COM_LOW_BAT_ACT (0 warning)")
    mis_takeoff_alt_m: float = Field(2.5, gt=0.0, description="MIS_TAKEOFF_ALT")
    rtl_return_alt_m: float = Field(60.0, gt=0.0, description="RTL_RETURN_ALT above home")
    com_disarm_land_s: float = Field(2.0, ge=0.0, description="COM_DISARM_LAND (auto-disarm)")
    com_disarm_prflt_s: float = Field(10.0, ge=0.0, description="COM_DISARM_PRFLT (0 = off)")
    # How long an offboard setpoint stream must already be running before OFFBOARD is
    # accepted (PX4 rejects the switch without one; the issue: stream > 1 s).
    offboard_min_stream_s: float = Field(1.0, ge=0.0)
    # A simple battery: capacity, cells, resting voltage from charge, sag under current.
    battery_capacity_wh: float = Field(55.5, gt=0.0, description="3S 5000 mAh")
    battery_cells: int = Field(3, ge=1, le=14)
    battery_start_frac: float = Field(1.0, gt=0.0, le=1.0)
    battery_idle_w: float = Field(8.0, ge=0.0, description="avionics + Jetson")
    battery_hover_w: float = Field(180.0, gt=0.0, description="electrical power at hover thrust")
    bat_low_thr: float = Field(0.15, ge=0.0, le=1.0, description="BAT_LOW_THR")
    bat_crit_thr: float = Field(0.07, ge=0.0, le=1.0, description="BAT_CRIT_THR (arming refused)")
    # Telemetry rates come from [mavlink_gateway.rates]; HEARTBEAT is always 1 Hz.
    # The ground link (QGroundControl, MAVProxy) streams each telemetry message at most this
    # often, as PX4's "normal" link mode streams slower than its "onboard" one: a GCS display
    # needs no 100 Hz state, and a sim with nobody on 14550 should not pay for it.
    gcs_max_hz: float = Field(10.0, gt=0.0, le=500.0)
    max_messages_per_step: int = Field(64, ge=1, description="telemetry burst cap per control tick")
    # The autopilot's own store of the MAVLink signing key (PX4 keeps it on the SD card):
    # SETUP_SIGNING writes it, a restart reads it. "" = the key lives as long as the process
    # (until then the link's key is the one [mavlink_gateway] configures for both ends).
    signing_key_store: str = Field("", description="file SETUP_SIGNING writes the key to (0600)")
