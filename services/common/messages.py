"""The one catalog of message types (like PX4's msg/): every type on the bus is defined here.

Wire format: a msgpack array [NAME, VERSION, stamp, seq, <fields in declaration order>];
a nested message is the array of its fields. Positional arrays are about twice as fast to
decode as maps and smaller; the price is that adding, removing or reordering a field means
bumping the type's VERSION (a receiver then drops the other version, counted, instead of
misreading it). `stamp` is sim time [s] at which the content was true (not when it was sent);
`seq` is the publisher's per-key sequence number. numpy arrays travel as lists of floats.

Frames and units follow services/common/frames.py: ENU world [m], FLU body, quaternions
[w, x, y, z] body->world, angles [rad], rates [rad/s], thrust [N]. Each field's comment
gives its unit and frame.

Decoding is strict: a payload that is not msgpack, is truncated, carries another `_type` or
`_ver`, lacks a field or has a field of the wrong type raises `DecodeError` (the bus turns that
into a counted, rate-limited-logged drop; it never reaches a service callback).
"""
from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np


class DecodeError(ValueError):
    """A payload that cannot be turned into the expected message."""


_REGISTRY: dict[str, type["Message"]] = {}


def message_types() -> dict[str, type["Message"]]:
    return dict(_REGISTRY)


def _checker(tp: Any):
    """Return a function validating/normalising one decoded field value of type `tp`."""
    origin = typing.get_origin(tp)
    if tp is float:
        def check(v):
            if type(v) is float:
                return v
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise DecodeError(f"expected float, got {type(v).__name__}")
            return float(v)
    elif tp is int:
        def check(v):
            if isinstance(v, bool) or not isinstance(v, int):
                raise DecodeError(f"expected int, got {type(v).__name__}")
            return v
    elif tp is bool:
        def check(v):
            if not isinstance(v, bool):
                raise DecodeError(f"expected bool, got {type(v).__name__}")
            return v
    elif tp is str:
        def check(v):
            if not isinstance(v, str):
                raise DecodeError(f"expected str, got {type(v).__name__}")
            return v
    elif tp is bytes:
        def check(v):
            if not isinstance(v, (bytes, bytearray)):
                raise DecodeError(f"expected bytes, got {type(v).__name__}")
            return bytes(v)
    elif tp is dict or origin is dict:
        def check(v):
            if not isinstance(v, dict):
                raise DecodeError(f"expected map, got {type(v).__name__}")
            return v
    elif origin is list:
        (inner,) = typing.get_args(tp)
        inner_check = _checker(inner)
        if inner is float:
            def check(v):  # fast path: msgpack already gives a list of floats
                if type(v) is not list:
                    raise DecodeError(f"expected list, got {type(v).__name__}")
                for x in v:
                    if type(x) is not float:
                        return [inner_check(x) for x in v]
                return v
        else:
            def check(v):
                if not isinstance(v, (list, tuple)):
                    raise DecodeError(f"expected list, got {type(v).__name__}")
                return [inner_check(x) for x in v]
    elif isinstance(tp, type) and issubclass(tp, Message):
        def check(v):
            if type(v) is not list:
                raise DecodeError(f"expected {tp.TYPE} array")
            return tp._from_fields(v)
    else:
        raise TypeError(f"unsupported field type {tp!r}")
    return check


def _pack_default(v: Any) -> Any:
    """msgpack calls this only for types it cannot pack itself: numpy and nested messages."""
    if isinstance(v, np.ndarray):
        return v.astype(float).ravel().tolist()
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    if isinstance(v, Message):
        return v._to_list(nested=True)
    raise TypeError(f"cannot encode {type(v).__name__} in a message")


@dataclass
class Message:
    """Base of every bus message. stamp: sim time [s] the content refers to; seq: set by the
    publisher."""
    TYPE: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1
    _fields: ClassVar[tuple] = ()
    _checks: ClassVar[tuple] = ()

    stamp: float = 0.0
    seq: int = 0

    def _to_list(self, nested: bool = False) -> list:
        d = self.__dict__
        values = [d[name] for name in self._fields]
        return values if nested else [self.TYPE, self.VERSION, *values]

    def encode(self) -> bytes:
        try:
            return msgpack.packb(self._to_list(), use_bin_type=True, default=_pack_default)
        except (TypeError, OverflowError, ValueError) as exc:
            raise TypeError(f"{self.TYPE}: cannot encode: {exc}") from None

    @staticmethod
    def _from_fields(values: list):  # replaced per class by _compile_decoder
        raise NotImplementedError

    @classmethod
    def decode(cls, payload: bytes):
        items = unpack_wire(payload)
        if items[0] != cls.TYPE:
            raise DecodeError(f"expected type {cls.TYPE!r}, got {items[0]!r}")
        if items[1] != cls.VERSION:
            raise DecodeError(f"{cls.TYPE}: schema version {items[1]!r}, expected {cls.VERSION}")
        return cls._from_fields(items[2:])


def unpack_wire(payload: bytes) -> list:
    """msgpack -> [type, version, *fields], or DecodeError."""
    try:
        items = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises many types on hostile input (ExtraData, ...)
        raise DecodeError(f"not a msgpack message: {exc.__class__.__name__}") from None
    if type(items) is not list or len(items) < 2:
        raise DecodeError(f"expected a message array, got {type(items).__name__}")
    return items


def decode_any(payload: bytes) -> Message:
    """Decode a payload whose type is read from its own header (for echo, replay, recording)."""
    items = unpack_wire(payload)
    cls = _REGISTRY.get(items[0]) if isinstance(items[0], str) else None
    if cls is None:
        raise DecodeError(f"unknown message type {items[0]!r:.40}")
    return cls.decode(payload)


_FLOATS = frozenset({float})
_EXACT = {float: "float", int: "int", bool: "bool", str: "str", bytes: "bytes", dict: "dict"}


def _compile_decoder(cls, names, types, checks):
    """Generate a straight-line decoder for one message class (the way dataclasses generates
    __init__): an exact-type fast test per field, the general checker only when it fails. It
    halves decode time against a loop of checker calls, which matters on the 100 Hz paths."""
    lines = ["def _from_fields(values):",
             f"    if len(values) != {len(names)}:",
             f"        raise DecodeError(f'{cls.TYPE}: {{len(values)}} fields, expected {len(names)}')",
             "    obj = _new(_cls)", "    d = obj.__dict__"]
    env = {"DecodeError": DecodeError, "_new": object.__new__, "_cls": cls, "_FLOATS": _FLOATS}
    for i, (name, tp, check) in enumerate(zip(names, types, checks)):
        def slow(v, _check=check, _name=name):
            try:
                return _check(v)
            except DecodeError as exc:
                raise DecodeError(f"{cls.TYPE}.{_name}: {exc}") from None
        env[f"_c{i}"] = slow
        lines.append(f"    v = values[{i}]")
        if tp in _EXACT:
            env[f"_t{i}"] = tp
            lines.append(f"    if type(v) is not _t{i}: v = _c{i}(v)")
        elif typing.get_origin(tp) is list and typing.get_args(tp) == (float,):
            lines.append(f"    if type(v) is not list or not _FLOATS.issuperset(map(type, v)): "
                         f"v = _c{i}(v)")
        else:
            lines.append(f"    v = _c{i}(v)")
        lines.append(f"    d[{name!r}] = v")
    lines.append("    return obj")
    exec("\n".join(lines), env)  # noqa: S102 - generated from our own field list only
    return staticmethod(env["_from_fields"])


def message(name: str, version: int = 1):
    """Class decorator: make a dataclass message type and register it in the catalog."""
    def wrap(cls):
        cls = dataclass(cls)
        cls.TYPE, cls.VERSION = name, version
        hints = typing.get_type_hints(cls)
        names = tuple(f.name for f in dataclasses.fields(cls))
        cls._fields = names
        cls._checks = tuple(_checker(hints[n]) for n in names)
        cls._from_fields = _compile_decoder(cls, names, [hints[n] for n in names], cls._checks)
        if name in _REGISTRY:
            raise TypeError(f"message type {name} defined twice")
        _REGISTRY[name] = cls
        return cls
    return wrap


def _v3() -> list:
    return [0.0, 0.0, 0.0]


def _q() -> list:
    return [1.0, 0.0, 0.0, 0.0]


# ---------------------------------------------------------------------------- flight core

@message("VehicleState")
class VehicleStateMsg(Message):
    """Estimated vehicle state (what controllers see). Published by sim / gateway."""
    pos: list[float] = field(default_factory=_v3)     # [m] ENU, from home
    vel: list[float] = field(default_factory=_v3)     # [m/s] ENU
    q: list[float] = field(default_factory=_q)        # body FLU -> world ENU, [w, x, y, z]
    omega: list[float] = field(default_factory=_v3)   # [rad/s] body FLU
    armed: bool = False
    landed: bool = True
    source: str = "sim"                               # "sim" | "px4"


@message("AttitudeSetpoint")
class AttitudeSetpointMsg(Message):
    """Thrust + attitude setpoint from a position law (PX4 OFFBOARD attitude mode)."""
    thrust_n: float = 0.0                             # [N] collective, along body +z
    q_d: list[float] = field(default_factory=_q)      # desired attitude, body FLU -> ENU
    yaw_rate_ff: float = 0.0                          # [rad/s] feed-forward, about world z
    acc_cmd: list[float] = field(default_factory=_v3)  # [m/s^2] ENU, the law's desired accel
    law: str = ""                                     # "sfthosmc" | "pid" | "smc"
    saturated: bool = False
    ref_stamp: float = 0.0                            # [s] stamp of the state this answers


@message("Reference")
class ReferenceMsg(Message):
    """Trajectory sample for the position controller (from the planner)."""
    pos: list[float] = field(default_factory=_v3)     # [m] ENU
    vel: list[float] = field(default_factory=_v3)     # [m/s] ENU
    acc: list[float] = field(default_factory=_v3)     # [m/s^2] ENU
    yaw: float = 0.0                                  # [rad] ENU (from east, CCW)
    yaw_rate: float = 0.0                             # [rad/s]
    mode: str = "track"                               # "track" | "hold" | "idle"


# ---------------------------------------------------------------------------- perception

@message("CameraFrame")
class CameraFrameMsg(Message):
    """One camera image with the pose at capture (stamp = capture time)."""
    frame_id: int = 0
    jpeg: bytes = b""
    width: int = 0                                    # [px]
    height: int = 0                                   # [px]
    K: list[float] = field(default_factory=lambda: [0.0] * 9)  # intrinsics, row-major 3x3
    cam_pos: list[float] = field(default_factory=_v3)  # [m] ENU camera centre
    # camera optical frame (x right, y down, z forward) -> ENU world, [w, x, y, z]
    cam_q: list[float] = field(default_factory=_q)


@message("Detection")
class DetectionMsg(Message):
    """One detected person in one frame, geolocated on the ground plane."""
    frame_id: int = 0
    label: str = "person"
    score: float = 0.0
    box_xyxy_px: list[float] = field(default_factory=lambda: [0.0] * 4)
    world_pos: list[float] = field(default_factory=_v3)  # [m] ENU on the ground
    cov_xy: list[float] = field(default_factory=lambda: [0.0] * 4)  # [m^2] 2x2 row-major
    crop_jpeg: bytes = b""


@message("DetectionBatch")
class DetectionBatchMsg(Message):
    """All detections of one frame (stamp = capture time)."""
    frame_id: int = 0
    detections: list[DetectionMsg] = field(default_factory=list)
    latency_s: float = 0.0                            # [s] wall, frame receipt -> publish


@message("ConfirmedPerson", version=2)
class ConfirmedPersonMsg(Message):
    """A person confirmed across frames (>= 3 detections within 3 m over >= 2 frames);
    `verified` once a detection reached detector.confirmation.verify_score (else a candidate,
    e.g. awaiting the planner's close inspection)."""
    person_id: str = ""
    world_pos: list[float] = field(default_factory=_v3)  # [m] ENU
    cov_xy: list[float] = field(default_factory=lambda: [0.0] * 4)  # [m^2]
    lat: float = math.nan                              # [deg] WGS-84, if home is known
    lon: float = math.nan                              # [deg]
    n_detections: int = 0
    n_frames: int = 0
    score: float = 0.0
    first_seen: float = 0.0                            # [s] sim time
    crop_jpeg: bytes = b""
    verified: bool = False


# ---------------------------------------------------------------------------- mission

@message("MissionCommand")
class MissionCommandMsg(Message):
    """Operator / ground-station command to the planner (or the gateway for rtl/land/hold).
    For load/start, args carries the mission definition (area GeoJSON, altitude_m,
    side_overlap, front_overlap, speed_mps, pattern, camera, vehicles, home; None = planner
    config): the contract is in ground_station/README.md."""
    command: str = ""        # start | pause | resume | abort | rtl | land | hold | load
    mission_id: str = ""
    vehicle: str = ""        # "" = whole fleet
    issued_by: str = ""      # who (token subject) asked, for the audit log
    command_id: str = ""     # unique id, echoed in the MissionEvent that answers it
    args: dict = field(default_factory=dict)


@message("MissionStatus", version=2)
class MissionStatusMsg(Message):
    """One vehicle's mission progress, from its executor (on board)."""
    mission_id: str = ""
    state: str = "IDLE"
    lanes_done: int = 0
    lanes_total: int = 0
    coverage: float = 0.0     # fraction of the mission area this vehicle imaged at the GSD
    time_left_s: float = 0.0  # [s] estimated
    energy_left_wh: float = 0.0
    persons_found: int = 0
    detail: str = ""
    lanes_flown: list[int] = field(default_factory=list)   # lane ids flown
    covered_cells: bytes = b""   # CoverageGrid.packed() of its shots, every few s; b"" = not now
    handover: dict = field(default_factory=dict)   # the search it gave up (SearchPath.to_dict)
    handover_seq: int = 0        # +1 each time it gives lanes up
    finished: bool = False       # its part of the mission is over (landed, aborted, lost)


@message("FleetStatus")
class FleetStatusMsg(Message):
    """The fleet coordinator's picture (1 Hz wall, on the ground): also the executors'
    heartbeat of the ground link."""
    mission_id: str = ""
    state: str = "IDLE"          # IDLE | RUNNING | COMPLETE
    coverage: float = 0.0        # fraction of the mission area imaged by the whole fleet
    persons_found: int = 0       # distinct persons (merged across vehicles)
    lanes_done: int = 0
    lanes_total: int = 0
    # per vehicle: {"state": str, "link": "up" | "lost", "silent_s": float, "since": unix s}
    vehicles: dict = field(default_factory=dict)
    orders_pending: int = 0      # orders sent to executors and not acknowledged yet


@message("MissionPlan", version=2)
class MissionPlanMsg(Message):
    """A planned search for one vehicle (ENU path; area polygon and no-fly zones)."""
    mission_id: str = ""
    altitude_m: float = 15.0
    spacing_m: float = 0.0
    speed_mps: float = 0.0
    trigger_distance_m: float = 0.0   # [m] the camera fires this often along the search
    path: list[list[float]] = field(default_factory=list)      # [[x, y, z], ...] m ENU
    area: list[list[float]] = field(default_factory=list)      # [[x, y], ...] m ENU
    no_fly: list[list[list[float]]] = field(default_factory=list)
    home_lat: float = math.nan
    home_lon: float = math.nan
    lanes: int = 0
    # the executor's assignment it was derived from (mission definition, fleet, starts): a
    # restarted coordinator takes the mission over from it
    assignment: dict = field(default_factory=dict)


@message("Event")
class EventMsg(Message):
    """Something an operator should see in the log (command accepted/refused, failsafe, ...)."""
    level: str = "info"       # debug | info | warning | error | alert
    source: str = ""          # service name
    text: str = ""
    command_id: str = ""      # answers this MissionCommand, if any
    accepted: bool = True


@message("AutopilotStatus")
class AutopilotStatusMsg(Message):
    """Link and autopilot status from the MAVLink gateway (or the sim's autopilot)."""
    connected: bool = False
    armed: bool = False
    mode: str = ""                   # PX4 mode name, e.g. "OFFBOARD"
    failsafe: str = ""               # "" or which failsafe is active
    landed: bool = True
    battery_v: float = math.nan      # [V]
    battery_frac: float = math.nan   # 0..1
    setpoint_hz: float = 0.0         # measured outgoing setpoint rate
    max_gap_ms: float = 0.0          # largest setpoint gap in the last window
    latency_ms: float = math.nan     # link round trip / 2
    home_lat: float = math.nan
    home_lon: float = math.nan
    home_alt: float = math.nan


@message("AutopilotCommand")
class AutopilotCommandMsg(Message):
    """Command to one vehicle's autopilot, carried out by the MAVLink gateway (or the sim)."""
    command: str = ""        # arm | disarm | offboard | takeoff | land | rtl | hold | camera_trigger
    command_id: str = ""     # echoed by the CommandAck that answers it
    issued_by: str = ""      # service or operator that asked
    params: list[float] = field(default_factory=list)  # takeoff [alt m]; camera_trigger [dist m, interval s]


@message("CommandAck")
class CommandAckMsg(Message):
    """Answer to an AutopilotCommand (after the autopilot's COMMAND_ACK, retries included)."""
    command_id: str = ""
    command: str = ""
    accepted: bool = False
    result: str = ""         # MAV_RESULT name, "TIMEOUT" or a refusal reason


# ---------------------------------------------------------------------------- lockstep time

@message("Clock")
class ClockMsg(Message):
    """Run sim time in lockstep (services/common/clock.py): stamp = sim time now [s], published
    by the clock owner (the sim) at every control tick; time stands still in between."""
    tick_s: float = 0.0          # [s] sim length of one tick
    speed_ceiling: float = 0.0   # sim s per wall s at most (0 = none)


@message("LockstepAck")
class LockstepAckMsg(Message):
    """A lockstep member's progress (services/sim/lockstep_gates.py): stamp = the sim time through
    which it has done its work; its next work is due at stamp + period_s (0: frame-driven only).
    frame_id: the newest camera frame it has finished (-1: none). Re-sent every 0.2 s (wall)
    while nothing changes, so a lost one costs a fraction of a second, never a stall."""
    service: str = ""            # detector | planner | sim
    period_s: float = 0.0        # [s] sim
    frame_id: int = -1
    pending: int = 0             # commands it sent that take effect when answered (planner)
    holding: bool = False        # it holds time on purpose (the planner before the first
                                 # mission): not a stall, however long


# ---------------------------------------------------------------------------- health

@message("ServiceHealth")
class ServiceHealthMsg(Message):
    """Per-service health, published by the bus layer itself every bus.health_period_s."""
    service: str = ""
    vehicle: str = ""
    pid: int = 0
    uptime_s: float = 0.0                              # [s] wall
    rx_hz: dict = field(default_factory=dict)          # key -> messages/s received
    tx_hz: dict = field(default_factory=dict)          # key -> messages/s sent
    drops: dict = field(default_factory=dict)          # key -> malformed payloads dropped (total)
    info: dict = field(default_factory=dict)           # service-specific figures


@message("BenchPing")
class BenchPingMsg(Message):
    """Round-trip probe for `sar bench bus` (shaped like a ~200 B telemetry message)."""
    pos: list[float] = field(default_factory=_v3)
    vel: list[float] = field(default_factory=_v3)
    q: list[float] = field(default_factory=_q)
    omega: list[float] = field(default_factory=_v3)
    blob: bytes = b""


# ---------------------------------------------------------------------------- sim ground truth

@message("WorldTruth")
class WorldTruthMsg(Message):
    """The simulated world's persons (for the demo's scoring only; no service may use it to
    search). Published by the sim on start and answered on request (zenoh get)."""
    world_seed: int = 0
    person_ids: list[int] = field(default_factory=list)
    persons: list[list[float]] = field(default_factory=list)   # [[x, y, z], ...] m ENU
    poses: list[str] = field(default_factory=list)             # standing | sitting | lying
