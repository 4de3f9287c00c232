"""Tunables of services/planner: one section (`[planner]`) of the project's one config
(sar_app.config). Every tunable has a documented default here, none lives in code.

Sub-tables: `[planner.camera]` (the body-fixed camera), `[planner.airframe]` (energy model),
`[planner.limits]` (trajectory speed/acceleration/jerk limits), `[planner.service]` (the
service's rates, readiness and autopilot sequencing).
"""
from __future__ import annotations

import math

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class CameraSettings(BaseModel):
    """Body-fixed camera. Defaults: Raspberry Pi Camera Module v2 (Sony IMX219: 3.68 x 2.76 mm
    sensor, f = 3.04 mm, 62.2 x 48.8 deg full-sensor FOV) streaming 1280 x 720. The 16:9 output
    uses the full sensor width and a centred crop of its height (square pixels), so the vertical
    FOV of the stream is about 37.6 deg, not 48.8."""
    model_config = ConfigDict(extra="forbid")
    sensor_width_mm: float = Field(3.68, gt=0)
    sensor_height_mm: float = Field(2.76, gt=0)
    focal_length_mm: float = Field(3.04, gt=0)
    image_width_px: int = Field(1280, gt=0)
    image_height_px: int = Field(720, gt=0)
    # Optical axis tilt from straight down towards the body's nose [deg]; 0 = nadir. The camera
    # is fixed to the body (no gimbal), so the vehicle's own tilt adds to this.
    mount_pitch_deg: float = Field(0.0, ge=-60.0, le=60.0)
    # Image width across track (QGC "landscape"): the transect spacing comes from the width.
    landscape: bool = True
    frame_rate_hz: float = Field(5.0, gt=0, description="frames the detector sees per second")


class AirframeSettings(BaseModel):
    """Energy model inputs (services.shared.planning.energy): momentum theory with a figure of merit.
    Defaults: a 1.5 kg 450-mm quadrotor with 10-inch propellers and a 4S 5000 mAh LiPo."""
    model_config = ConfigDict(extra="forbid")
    mass_kg: float = Field(1.5, gt=0)
    rotor_count: int = Field(4, ge=1)
    rotor_diameter_m: float = Field(0.254, gt=0)
    figure_of_merit: float = Field(0.6, gt=0, le=1.0, description="hover FM of the rotors")
    drive_efficiency: float = Field(0.8, gt=0, le=1.0, description="motor x ESC efficiency")
    drag_area_m2: float = Field(0.04, ge=0, description="C_D * frontal area of the body [m^2]")
    avionics_power_w: float = Field(12.0, ge=0, description="FC + companion computer + camera")
    air_density: float = Field(1.225, gt=0, description="kg/m^3")
    battery_voltage_v: float = Field(14.8, gt=0, description="4S nominal")
    battery_capacity_mah: float = Field(5000.0, gt=0)
    usable_fraction: float = Field(0.9, gt=0, le=1.0, description="of nominal energy, to cut-off")
    reserve_fraction: float = Field(0.2, ge=0, lt=1.0,
                                    description="of usable energy kept for landing and margin")


class TrajectoryLimits(BaseModel):
    """Limits the reference trajectory honours (services.shared.planning.trajectory)."""
    model_config = ConfigDict(extra="forbid")
    search_speed_mps: float = Field(5.0, gt=0, description="along the search lanes")
    transit_speed_mps: float = Field(6.0, gt=0, description="take-off site <-> area legs")
    climb_speed_mps: float = Field(2.0, gt=0)
    descent_speed_mps: float = Field(1.0, gt=0, description="landing descent")
    max_accel_mps2: float = Field(2.0, gt=0)
    max_jerk_mps3: float = Field(5.0, gt=0)
    max_yaw_rate_dps: float = Field(45.0, gt=0)
    # A corner is rounded by blending the two legs' velocities; the corner speed is chosen so the
    # rounded path stays within this distance of the polyline corner (keeps the no-fly margin).
    max_corner_cut_m: float = Field(1.0, gt=0)
    # Turns sharper than this are flown stop-and-go (a blend would turn back before the corner).
    max_blend_turn_deg: float = Field(135.0, gt=0, le=179.0)
    yaw_mode: Literal["grid", "along_track"] = Field(
        "grid", description="grid: hold the grid-axis yaw over the search (fly alternate lanes "
        "backwards, no yaw transients); along_track: face the direction of travel")


class PlannerServiceSettings(BaseModel):
    """The planner's services (services/planner/service_executor.py on board,
    service_coordinator.py on the ground): rates, readiness, autopilot sequencing, vehicle
    loss, the field link. Times are sim seconds unless they say wall."""
    model_config = ConfigDict(extra="forbid")
    tick_hz: float = Field(50.0, gt=0, description="mission manager ticks and reference "
                           "samples per sim second, per vehicle")
    max_tick_wall_hz: float = Field(200.0, gt=0, description="cap on ticks per wall second "
                                    "(at high speed factors the reference is sampled sparser)")
    status_hz: float = Field(2.0, gt=0, description="mission/status per sim second")
    max_status_wall_hz: float = Field(10.0, gt=0)
    vehicle_services: list[str] = Field(
        default_factory=lambda: ["mavlink_gateway", "sim"],
        description="a vehicle is alive while any of these liveliness tokens is up")
    required_services: list[str] = Field(
        default_factory=lambda: ["controller"],
        description="services that must be alive (besides the vehicle) before take-off")
    loss_timeout_wall_s: float = Field(2.0, gt=0, description="vehicle tokens gone (or its "
                                       "autopilot disconnected) this long [wall s]: lost")
    bus_back_grace_wall_s: float = Field(10.0, ge=0, description="after the planner's own bus "
                                         "link comes back (a restarted router) vehicles get "
                                         "this long [wall s] to reconnect before they count as "
                                         "lost (zenoh clients retry every 1-4 s, each on its own "
                                         "schedule); no vehicle counts as lost while it is down")
    state_stale_wall_s: float = Field(0.25, gt=0, description="no vehicle state this long "
                                      "[wall s; sim s in lockstep, where time stands while the "
                                      "sim waits] (or its tokens gone): its mission clock stops "
                                      "(no lane counts as flown, the reference waits)")
    status_timeout_wall_s: float = Field(3.0, gt=0, description="autopilot/status older than "
                                         "this [wall s] does not count as connected")
    # lockstep: a started mission streams from the next multiple of this (sim s), so it keeps
    # one phase against the autopilot's periodic telemetry (the slowest, HOME_POSITION at
    # 0.5 Hz, is on a 2 s grid) and the same seed flies the same flight; 0 = at once
    start_grid_s: float = Field(2.0, ge=0)
    # lockstep: sim time stands here until the first mission is started, and a mission posted
    # before is taken here too, so a scripted run's flight starts at the same sim time however
    # long the services took to come up (a mission taken at 1.99 s or 2.01 s would stream
    # from 2 s or 4 s: another flight); at 1 s it streams from 2 s; 0 = off
    first_mission_at_s: float = Field(1.0, ge=0)
    offboard_stream_s: float = Field(1.5, ge=0, description="stream the ground reference this "
                                     "long before asking for OFFBOARD (PX4 needs > 1 s)")
    ack_timeout_wall_s: float = Field(10.0, gt=0, description="no autopilot/ack this long "
                                      "[wall s]: the command counts as refused")
    command_retry_s: float = Field(1.0, ge=0, description="wait before resending a refused "
                                   "offboard / arm / disarm")
    # A sim-time wait shrinks in wall time at a high speed factor (x3: a 1 s wait is 0.33 s):
    # on a loaded machine every OFFBOARD try could then be spent before the setpoint stream has
    # started. Retries also wait this long in wall time, so the attempts span seconds whatever
    # the speed factor.
    command_retry_min_wall_s: float = Field(2.0, ge=0, description="also wait at least this "
                                            "long [wall s] before resending")
    max_command_attempts: int = Field(5, ge=1)
    land_timeout_s: float = Field(60.0, gt=0, description="not disarmed this long after the "
                                  "hand-over to the autopilot's landing: reported as a landing "
                                  "that did not complete")
    disarm_timeout_s: float = Field(10.0, gt=0, description="still armed this long after "
                                    "landing (land sent): send disarm")
    use_battery_reading: bool = Field(True, description="the autopilot's battery fraction "
                                      "overrides the energy model's estimate when reported")
    # The field link (executor on board, coordinator on the ground).
    ground_link_timeout_wall_s: float = Field(5.0, gt=0, description="executor: no coordinator "
                                              "heartbeat this long [wall s]: the ground link "
                                              "counts as lost")
    lost_link_action: Literal["continue", "rtl", "hold"] = Field(
        "continue", description="executor, ground link lost (PX4 NAV_DLL_ACT): continue the "
        "search and come home at its end, return home, or hold; a mission's lost_link overrides")
    lost_link_after_s: float = Field(10.0, ge=0, description="[wall s] the link lost this long "
                                     "before lost_link_action (PX4 COM_DL_LOSS_T)")
    link_lost_after_wall_s: float = Field(2.0, gt=0, description="coordinator: no status from a "
                                          "vehicle this long [wall s]: its link is lost")
    silent_vehicle: Literal["wait", "reassign"] = Field(
        "wait", description="coordinator, a vehicle's link lost: wait for it (it flies its own "
        "lanes on board), or hand its unflown lanes to the others after silent_reassign_after_s "
        "(they may then be flown twice); a mission's silent_vehicle overrides")
    silent_reassign_after_s: float = Field(60.0, gt=0, description="[wall s]")
    order_retry_wall_s: float = Field(1.0, gt=0, description="coordinator: resend an order not "
                                      "acknowledged by its executor after this long [wall s]")
    order_expiry_wall_s: float = Field(120.0, gt=0, description="an order not acknowledged this "
                                       "long [wall s] expires (reported, no longer sent)")
    state_dir: str = Field("", description="executor: where it saves its flight for a restart "
                           "(empty: runs/executor)")


class PlannerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    altitude_m: float = Field(15.0, description="search altitude above home [m] (paper: 15 m)")
    min_altitude_m: float = Field(3.0, gt=0)
    max_altitude_m: float = Field(120.0, gt=0, description="regulatory ceiling (EU open cat.)")
    # Side overlap 30 %: keeps the footprint edges covered while the body-fixed camera rolls in
    # turns and gusts. The camera fires by distance while searching (PX4's CAM_TRIGG_DIST):
    # every footprint_front * (1 - front_overlap) metres (QGC's trigger distance), and closer
    # still if that leaves a ground point in fewer than min_views frames along the track: the
    # detector confirms a person over several detections in several frames.
    side_overlap: float = Field(0.3, ge=0.0, lt=0.95)
    front_overlap: float = Field(0.5, ge=0.0, lt=0.95)
    min_views: int = Field(4, ge=1, le=50, description="frames each ground point is in along "
                           "the track, at least (sets the trigger distance with front_overlap)")
    inspect_frame_interval_s: float = Field(0.5, gt=0, description="camera interval [s sim] "
                                            "while inspecting a candidate (hovering)")
    spacing_source: Literal["footprint", "sweep_width"] = Field(
        "footprint", description="lane spacing from the camera footprint (QGC CameraCalc) or "
        "from the detector's effective sweep width")
    sweep_width_m: float = Field(12.0, gt=0, description="detector effective sweep width [m], "
                                 "used when spacing_source = sweep_width")
    max_gsd_cm: float = Field(2.5, gt=0, description="coarsest ground sample distance [cm/px] "
                              "at which a person still counts as imaged")
    pattern: Literal["parallel", "spiral", "expanding_square"] = "parallel"
    turnaround_m: float = Field(2.0, ge=0, description="lanes run this far past the area edge")
    no_fly_margin_m: float = Field(3.0, ge=0, description="clearance kept from no-fly zones")
    grid_angle_deg: float | None = Field(None, description="fixed lane direction (deg from east, "
                                         "CCW); None = choose the one minimising path and turns")
    turn_cost_m: float = Field(10.0, ge=0, description="path-length equivalent of one turn when "
                               "choosing the grid angle")
    # Inspection: descend to inspect_altitude_m over a candidate, then look at it from
    # inspect_views points around it, inspect_view_angle_deg off the vertical (yaw held, so the
    # offsets lie along the camera's axes and it stays in frame), and end over it;
    # inspect_hover_s is shared among those stops. Why oblique: seen from straight above, a
    # standing person is head and shoulders; in the sim's renderer its best score over 4 views
    # (7 standing persons of bench worlds, seeds 0-9, fine-tuned weights) was 0.39-0.88 at 8 m
    # nadir and 0.79-0.94 from 12 m with 3 m offsets (14 deg).
    inspect_altitude_m: float = Field(12.0, description="inspection altitude over a candidate")
    inspect_view_angle_deg: float = Field(14.0, ge=0, lt=90, description="off-vertical angle "
                                          "of the oblique views (0 = hover over it only)")
    inspect_views: int = Field(4, ge=0, le=12, description="oblique views around the candidate")
    inspect_hover_s: float = Field(10.0, ge=0, description="hover time of the inspection, "
                                   "shared among its stops")
    continue_after_find: bool = Field(True, description="RESUME the search after INSPECT (else RTL)")
    preflight_timeout_s: float = Field(60.0, gt=0)
    same_person_radius_m: float = Field(10.0, ge=0, description="a confirmed person this close "
                                        "to one already inspected is the same person")
    landed_altitude_m: float = Field(0.3, gt=0, description="below this at the end of LAND: DONE")
    # The touchdown is the autopilot's: PX4's land detector (and auto-disarm) only works in its
    # own AUTO.LAND; flown in offboard, a real PX4 SITL hovered ~1 m above the ground instead
    land_handover_altitude_m: float = Field(1.0, ge=0, description="in the final descent, at or "
                                            "below this height: DONE, and the autopilot's own "
                                            "landing (AUTO.LAND) takes the vehicle down; 0 = fly "
                                            "the touchdown in offboard")
    land_settle_s: float = Field(3.0, gt=0, description="the descent's reference has ended and "
                                 "the vehicle is still above the hand-over height this long: "
                                 "hand over anyway, saying at what height it stopped")
    arrive_tolerance_m: float = Field(1.0, gt=0, description="reached-a-point tolerance")
    fleet_altitude_step_m: float = Field(2.0, ge=0, description="altitude separation per vehicle")
    coverage_cell_m: float = Field(0.5, gt=0, description="coverage raster cell size")
    camera: CameraSettings = Field(default_factory=CameraSettings)
    airframe: AirframeSettings = Field(default_factory=AirframeSettings)
    limits: TrajectoryLimits = Field(default_factory=TrajectoryLimits)
    service: PlannerServiceSettings = Field(default_factory=PlannerServiceSettings)

    @model_validator(mode="after")
    def _check_altitudes(self):
        if not self.min_altitude_m < self.max_altitude_m:
            raise ValueError("planner.min_altitude_m must be below planner.max_altitude_m")
        for name in ("altitude_m", "inspect_altitude_m"):
            v = getattr(self, name)
            if not self.min_altitude_m <= v <= self.max_altitude_m:
                raise ValueError(f"planner.{name}={v} outside [{self.min_altitude_m}, "
                                 f"{self.max_altitude_m}] m")
        # an oblique view must keep the candidate inside the frame's short half-angle (with a
        # margin for the vehicle's tilt while it holds position)
        c = self.camera
        short_mm = min(c.sensor_width_mm, c.sensor_width_mm * c.image_height_px / c.image_width_px)
        limit = 0.85 * math.degrees(math.atan(short_mm / 2 / c.focal_length_mm))
        if self.inspect_views and self.inspect_view_angle_deg > limit:
            raise ValueError(f"planner.inspect_view_angle_deg={self.inspect_view_angle_deg} "
                             f"would put the candidate outside the camera's frame (at most "
                             f"{limit:.1f} deg)")
        return self

    @property
    def inspect_offset_m(self) -> float:
        """Horizontal offset of the oblique inspection views."""
        return self.inspect_altitude_m * math.tan(math.radians(self.inspect_view_angle_deg))
