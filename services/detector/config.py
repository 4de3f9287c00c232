"""Tunables of services/detector: one section (`[detector]`) of the project's one config
(sar_app.config). Every tunable has a documented default here, none lives in code."""
from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator

# What `sar detector calibrate` chooses from its recorded validation run of the default weights
# (weights/ssdlite_sar_finetuned.calibration.json, tested against this value) for the sim's
# camera, which the mission flies; over a real camera a deployment sets its own from the
# command's `--real` part (that source's val part): services/detector/README.md.
FRAME_THRESHOLD = 0.376
# the body width at model input of weights whose file records no training scale (the
# pretrained graph; the shipped fine-tuned weights record this same value)
DEFAULT_TARGET_PERSON_PX = 25.0


class GeolocationConfig(BaseModel):
    """Error model of the pose at capture, propagated into each detection's ground position."""
    model_config = ConfigDict(extra="forbid")
    pos_sigma_m: tuple[float, float, float] = Field(
        (1.0, 1.0, 0.5), description="1-sigma camera position error, ENU metres (GNSS-like)")
    att_sigma_rad: tuple[float, float, float] = Field(
        (0.02, 0.02, 0.05), description="1-sigma attitude error about body x, y, z (roll, "
                                        "pitch, yaw), radians")
    time_skew_sigma_s: float = Field(
        0.02, ge=0.0, description="1-sigma error of the capture time stamp vs the pose stamp")
    pixel_sigma_px: float = Field(3.0, ge=0.0, description="1-sigma error of the box point")
    box_point: str = Field(
        "centre", description="which point of the box is intersected with the ground: centre "
                              "(nadir camera, lying/sitting persons; see geolocate.py) | "
                              "bottom_centre (oblique mounts: feet of standing persons)")
    max_range_m: float = Field(200.0, gt=0.0, description="rays meeting the ground farther away "
                                                          "are dropped (near-horizon boxes)")

    @field_validator("box_point")
    @classmethod
    def _box_point(cls, v: str) -> str:
        if v not in ("bottom_centre", "centre"):
            raise ValueError(f"box_point must be bottom_centre or centre, got {v!r}")
        return v


class ConfirmationConfig(BaseModel):
    """Cross-frame association: a person is confirmed by >= min_detections detections within
    radius_m over >= min_frames distinct frames (issue 5)."""
    model_config = ConfigDict(extra="forbid")
    radius_m: float = Field(3.0, gt=0.0)
    min_detections: int = Field(3, ge=1)
    min_frames: int = Field(2, ge=1)
    # Hysteresis: a track gathers detections from score_threshold (0.3) up, but confirms only
    # once one of them reaches min_peak_score. A confirmed track is a *candidate* the planner
    # flies a close look at (verify_score below decides), so the gate asks "worth a look", not
    # "surely a person": `sar detector calibrate` chooses it on the validation scenes (seeds
    # 800000+, never the held-out ones nor mission worlds) as the lowest score above which a
    # detection is a person >= 98 % of the time (its PEAK_GATE_PRECISION), from the same
    # recorded run as FRAME_THRESHOLD (tested against this value).
    min_peak_score: float = Field(0.600, ge=0.0, le=1.0, description="best detection score a "
                                                                     "track needs to confirm")
    # Verification by the close look: a confirmed person is a *candidate* until one of its
    # detections reaches verify_score; the planner's inspection (views from 12 m, 14 deg off
    # the vertical, around every candidate: services/planner/README.md) gives that close look.
    # Chosen on scenes no bench scores (services/detector/README.md "Verification" says on
    # which, and what that choice is worth now). Planner, ground station and the mission
    # report count only verified persons as found.
    verify_score: float = Field(0.75, ge=0.0, le=1.0, description="best detection score that "
                                "verifies a confirmed person (candidates below it)")
    # Distinct viewpoints: that false alarm came from near-identical views of a hovering
    # vehicle; a person on a search pass is seen from camera positions 2.5 m apart (5 m/s,
    # 2 frames/s). Off by default: a vehicle holding over a person (an operator's hover, the
    # detector restarted during an inspection) must still confirm it.
    min_baseline_m: float = Field(0.0, ge=0.0, description="the camera positions of a track's "
                                  "frames must span this much (horizontal) to confirm; 0: off")
    # 120 s, not 30: a person near a lane edge is seen again from the next lane up to ~90 s
    # of sim time later (200 m lanes at 5 m/s, boustrophedon), and the two passes together
    # often hold the three detections one pass lacks.
    track_timeout_s: float = Field(120.0, gt=0.0, description="unconfirmed tracks not seen "
                                                              "for this long [sim s] are forgotten")


class DetectorConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    weights: str = Field("finetuned", description="pretrained | finetuned | PATH (.pt of ours "
                                                  "or a TF OD API frozen .pb); finetuned = "
                                                  "trained on the sim's view (`sar detector "
                                                  "finetune`), the default for the sim")
    cache_dir: str = Field("~/.cache/sar/detector",
                           description="where `sar detector fetch-weights` keeps the converted "
                                       "weights (and the original frozen graph)")
    finetuned_path: str = Field("services/detector/weights/ssdlite_sar_finetuned.pt",
                                description="fine-tuned weights (relative to the repo root)")
    backend: str = Field("onnxruntime-int8", description="onnxruntime-int8 | onnxruntime | torch: "
                         "what runs the network (services/detector/runtime.py; speed and "
                         "accuracy of each: `sar bench detector-latency`, `sar bench "
                         "detector`, services/detector/README.md)")
    # Detections from score_threshold up are published and feed the tracks (and `sar detect`).
    score_threshold: float = Field(0.3, ge=0.0, le=1.0)
    # The per-frame person / no-person decision (the bench's precision and recall): chosen on
    # validation scenes, never on the held-out ones, by `sar detector calibrate` (the balanced
    # point, max of min(precision, recall), at 15 m on the default weights and engine).
    frame_threshold: float = Field(FRAME_THRESHOLD, ge=0.0, le=1.0,
                                   description="per-frame decision threshold "
                                               "(`sar detector calibrate`)")
    nms_iou: float = Field(0.6, gt=0.0, le=1.0, description="NMS IoU within a tile (the TF "
                                                             "graph's value)")
    merge_iou: float = Field(0.5, gt=0.0, le=1.0, description="NMS IoU across tiles, full frame")
    tiling: bool = True
    # unset: the scale the weights were trained at, so weights trained at another scale tile
    # right without a setting (resolved by target_person_px() below)
    target_person_px: float | None = Field(
        None, gt=0.0, description="body width wanted at model input; unset: the weights' own "
                                  "training scale (their file's finetune.tile_person_px), "
                                  f"{DEFAULT_TARGET_PERSON_PX:g} px for weights that record "
                                  "none (at 15 m a 1280 x 720 frame then needs 8 tiles, one "
                                  "batch: services/detector/README.md)")
    # A frame's expected body width is a guess where the altitude is unknown or the persons'
    # sizes spread (a crouching child, a lying adult): each scale plans the frame's tiles again
    # at that multiple of it, and the detections of all scales are merged as across tiles.
    tile_scales: list[float] = Field([1.0], min_length=1, max_length=4,
                                     description="multiples of the expected body width the "
                                                 "frame is tiled at (one tile plan each)")
    person_width_m: float = Field(0.5, gt=0.0, description="body width used to size tiles")
    person_length_m: float = Field(1.8, gt=0.0, description="body length: tiles overlap by it "
                                                            "so a lying person fits in one")
    tile_overlap_px: int = Field(32, ge=0, description="minimum overlap between neighbouring "
                                                       "tiles, source pixels")
    max_tiles: int = Field(64, ge=1, description="cap per frame (low altitude = many tiles)")
    # The inference engine's threads in the service. onnxruntime's workers sleep when idle
    # (no spinning, services/detector/runtime.py), so the niced detector takes the idle cycles
    # the lockstep chain leaves. torch's own work (box decoding, NMS; the forward pass of the
    # torch backend) stays on one thread: its OpenMP workers spin-wait for a busy core
    # (services/detector/README.md "Threads"). Benches use bench_threads.
    threads: int = Field(2, ge=1, le=64, description="inference threads (service, detect)")
    # Perception yields the CPU to the flight-critical processes (sim or autopilot link,
    # gateway, controller): at x3 sim speed COM_OF_LOSS_T = 1 s is 0.33 s of wall time, and a
    # detector competing at equal priority on 2 cores starved the setpoint stream into PX4's
    # offboard-loss failsafe (seen in `sar demo --speed 3`). Niced, it still gets every idle
    # cycle. 0 = leave the priority alone.
    nice: int = Field(10, ge=0, le=19, description="niceness the detector service adds to "
                                                   "itself at start")
    bench_threads: int = Field(2, ge=1, le=64, description="torch threads for `sar bench detector*`"
                                                           " and fine-tuning on a quiet machine")
    max_batch: int = Field(8, ge=1, le=256, description="tiles per forward: a frame's tiles go "
                                                        "through in batches of this many (8 is "
                                                        "fastest per tile on 2 CPU threads; "
                                                        "32 thrashes the cache)")
    crop_margin: float = Field(0.5, ge=0.0, description="crop = box grown by this fraction")
    # --- the service (services/detector/service.py)
    # 0: one detector process per vehicle (the deployment: a frame never leaves its vehicle).
    # K > 0: K shared worker processes for all vehicles of one machine (worker k serves the
    # vehicles i with i % K == k), one network each: see docs/DEPLOYMENT.md for the measurement
    # that chose between them (`sar bench detector-pool`).
    pool_workers: int = Field(0, ge=0, le=32, description="0: a detector per vehicle; K: a "
                                                          "shared pool of K workers")
    queue_len: int = Field(4, ge=1, le=64, description="camera frames held while one is being "
                                                       "processed; older ones are dropped (in "
                                                       "lockstep > sim.lockstep."
                                                       "max_frames_in_flight)")
    min_altitude_m: float = Field(2.0, gt=0.0, description="frames taken lower than this "
                                                           "(take-off, landing) are skipped")
    crop_max_px: int = Field(128, ge=16, le=1024, description="longest side of the JPEG crop")
    crop_jpeg_quality: int = Field(80, ge=10, le=100)
    home_lat: float | None = Field(None, description="WGS-84 of the ENU origin, deg; unset: "
                                   "taken from autopilot/status when the gateway reports it")
    home_lon: float | None = None
    home_alt: float = Field(0.0, description="m, with home_lat/home_lon")
    geolocation: GeolocationConfig = Field(default_factory=GeolocationConfig)
    confirmation: ConfirmationConfig = Field(default_factory=ConfirmationConfig)

    @field_validator("tile_scales")
    @classmethod
    def _scales(cls, v: list[float]) -> list[float]:
        if not all(0.1 <= x <= 10.0 for x in v):
            raise ValueError(f"tile_scales must each lie in [0.1, 10], got {v}")
        return v

    @field_validator("backend")
    @classmethod
    def _backend(cls, v: str) -> str:
        if v not in ("onnxruntime-int8", "onnxruntime", "torch"):
            raise ValueError(f"backend must be onnxruntime-int8, onnxruntime or torch, got {v!r}")
        return v


def target_person_px(cfg: DetectorConfig, model) -> float:
    """The body width tiles are planned for: the config's when set, else the scale `model`
    (an SSD from convert.load_model) was trained at, else DEFAULT_TARGET_PERSON_PX."""
    return (cfg.target_person_px or getattr(model, "tile_person_px", None)
            or DEFAULT_TARGET_PERSON_PX)
