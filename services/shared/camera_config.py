"""Camera and world tunables: the `[sim.camera]` and `[sim.world]` tables of the one config.

The sim's SimConfig holds them as `camera: CameraConfig` and `world: WorldConfig`.
Geometry (optical frame, mount rotation, K) is defined in services/shared/camera.py's docstring.

Field-of-view mapping onto the 1280 x 720 output: the Raspberry Pi Camera v2 (Sony IMX219,
3280 x 2464 px, 4:3) sees 62.2 x 48.8 deg. A 16:9 output keeps the sensor's full WIDTH and crops
its height (as the v2's binned 1640 x 922 16:9 mode does), so the horizontal FOV stays 62.2 deg
and the vertical FOV becomes 2 atan(tan(31.1 deg) * 9/16) = 37.5 deg. Pixels are square
(fx = fy = (width/2) / tan(hfov/2) = 1061.0 px at 1280 px), principal point at the image centre,
no distortion. Ground sample distance at nadir = altitude / fx: 1.41 cm/px at 15 m.
"""
from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class CameraConfig(BaseModel):
    """A pinhole camera rigidly fixed to the body (Raspberry Pi Camera v2-like)."""
    model_config = ConfigDict(extra="forbid")

    width_px: int = Field(1280, ge=16, le=8192, description="output image width")
    height_px: int = Field(720, ge=16, le=8192, description="output image height")
    hfov_deg: float = Field(62.2, gt=1.0, lt=170.0,
                            description="horizontal field of view (sensor full width is kept)")
    sensor_vfov_deg: float = Field(
        48.8, gt=1.0, lt=170.0,
        description="full-sensor vertical FOV; informational: the output crops the sensor "
                    "height to the output aspect (square pixels), see module docstring")
    rate_hz: float = Field(10.0, gt=0.0, le=120.0,
                           description="frames per second in interval mode (trigger)")
    # Who fires the shutter (services/common/camera_trigger.py): "commanded" = the autopilot's
    # camera trigger, off until the mission sets a distance (search) or an interval
    # (inspection), as PX4's TRIG_MODE 4; "interval" = always on at rate_hz (TRIG_MODE 2).
    trigger: Literal["commanded", "interval"] = "commanded"
    mount_pitch_deg: float = Field(
        90.0, ge=-90.0, le=90.0,
        description="optical axis angle below the body's forward axis: 90 = nadir (straight "
                    "down when level), 0 = looking forward, 45 = oblique forward-down")
    mount_offset_m: tuple[float, float, float] = Field(
        (0.0, 0.0, -0.05), description="camera centre in the body FLU frame, metres")
    jpeg_quality: int = Field(90, ge=1, le=100)
    exposure_s: float = Field(0.004, ge=0.0, le=0.2,
                              description="exposure time: sets motion/vibration blur length")
    vibration_rate_rms_rad_s: float = Field(
        0.5, ge=0.0, le=50.0,
        description="rms angular rate of high-frequency airframe vibration (per camera axis "
                    "perpendicular to the optical axis) added to the body rates for the blur")
    vibration_angle_rms_rad: float = Field(
        0.0, ge=0.0, le=0.2,
        description="rms mount jitter angle applied to the rendered attitude (the reported "
                    "capture pose includes it: it is the true camera pose)")
    optics_blur_sigma_px: float = Field(0.6, ge=0.0, le=10.0,
                                        description="gaussian lens/demosaic softness")
    max_blur_px: float = Field(15.0, ge=1.0, le=100.0, description="cap on motion blur length")
    noise_read_dn: float = Field(1.5, ge=0.0, le=50.0,
                                 description="read noise sigma, 8-bit digital numbers")
    noise_shot_gain: float = Field(0.04, ge=0.0, le=5.0,
                                   description="shot noise variance per DN of signal")
    sky_bgr: tuple[int, int, int] = Field((235, 206, 170), description="colour above the horizon")

    @property
    def fx_px(self) -> float:
        return (self.width_px / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def vfov_deg(self) -> float:
        """Effective vertical FOV of the output (square pixels, sensor height cropped)."""
        return math.degrees(2.0 * math.atan((self.height_px / 2.0) / self.fx_px))

    @model_validator(mode="after")
    def _fits_sensor(self):
        if self.vfov_deg > self.sensor_vfov_deg + 1e-6:
            raise ValueError(
                f"camera output {self.width_px}x{self.height_px} at hfov {self.hfov_deg} deg "
                f"needs vfov {self.vfov_deg:.1f} deg > sensor_vfov_deg {self.sensor_vfov_deg}: "
                "the output aspect may only crop the sensor height")
        return self


Terrain = Literal["meadow", "dry", "heath", "random"]


class WorldConfig(BaseModel):
    """The seeded ground world: a coarse true-scale ground texture plus a fine tiled detail
    texture, and high-resolution sprites of persons and distractors composited at render time."""
    model_config = ConfigDict(extra="forbid")

    seed: int = 0
    origin_m: tuple[float, float] = Field(
        (-50.0, -50.0), description="ENU (east, north) of the world's south-west corner")
    size_m: tuple[float, float] = Field(
        (300.0, 250.0), description="world extent east x north; the default covers a 200 x 150 m "
                                    "search area at (0..200, 0..150) plus 50 m margin")
    ground_resolution_m: float = Field(
        0.05, gt=0.005, le=1.0,
        description="texel size of the coarse ground texture (300 x 250 m at 5 cm = 6000 x 5000 "
                    "px, 90 MB); finer structure comes from the detail texture")
    detail_resolution_m: float = Field(0.01, gt=0.001, le=0.2,
                                       description="texel size of the tiled detail texture")
    detail_size_px: int = Field(1024, ge=64, le=8192,
                                description="detail texture side (period 10.24 m at 1 cm)")
    detail_strength: float = Field(0.3, ge=0.0, le=1.0,
                                   description="relative luminance modulation by the detail")
    sprite_resolution_m: float = Field(0.01, gt=0.001, le=0.1,
                                       description="texel size of person/distractor sprites")
    scatter_area_m: tuple[float, float, float, float] = Field(
        (0.0, 0.0, 200.0, 150.0),
        description="ENU box (x0, y0, x1, y1) where persons and distractors are placed")
    n_persons: int = Field(8, ge=0, le=10000)
    n_distractors: int = Field(20, ge=0, le=10000)
    person_pose_weights: tuple[float, float, float] = Field(
        (0.4, 0.3, 0.3), description="relative odds of standing, sitting, lying")
    min_object_spacing_m: float = Field(4.0, ge=0.0, le=100.0)
    terrain: Terrain = Field("meadow", description="palette; 'random' picks one from the seed")
    trees_per_ha: float = Field(12.0, ge=0.0, le=1000.0)
    bushes_per_ha: float = Field(40.0, ge=0.0, le=5000.0)
    rocks_per_ha: float = Field(150.0, ge=0.0, le=20000.0)
    n_paths: int = Field(3, ge=0, le=100)
    sun_azimuth_deg: float = Field(135.0, description="ENU azimuth the sunlight comes FROM, "
                                                      "CCW from east")
    sun_elevation_deg: float = Field(50.0, ge=5.0, le=90.0)
    shadow_strength: float = Field(0.5, ge=0.0, le=1.0,
                                   description="fraction of light removed in full shadow")
    brightness: float = Field(1.0, gt=0.1, le=3.0, description="global exposure gain")

    @model_validator(mode="after")
    def _check(self):
        if self.size_m[0] <= 0 or self.size_m[1] <= 0:
            raise ValueError(f"world size_m must be positive, got {self.size_m}")
        px = self.size_m[0] / self.ground_resolution_m * self.size_m[1] / self.ground_resolution_m
        if px > 2.0e8:
            raise ValueError(
                f"world ground texture would be {px / 1e6:.0f} Mpx (size_m {self.size_m} at "
                f"{self.ground_resolution_m} m/px): raise ground_resolution_m")
        x0, y0, x1, y1 = self.scatter_area_m
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"scatter_area_m must be (x0, y0, x1, y1) with x1>x0, y1>y0: "
                             f"{self.scatter_area_m}")
        if min(self.person_pose_weights) < 0 or sum(self.person_pose_weights) <= 0:
            raise ValueError(f"person_pose_weights must be >= 0 with a positive sum: "
                             f"{self.person_pose_weights}")
        return self
