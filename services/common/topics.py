"""The one catalog of key expressions: every topic on the bus, with its message type and QoS.

Keys: `sar/<vehicle_id>/<topic>` for per-vehicle data, `sar/fleet/<topic>` for fleet-level data.
Liveliness tokens: `sar/<vehicle_id|fleet>/alive/<service>`.

QoS is chosen per topic and never mixes congestion-control modes within one priority: zenoh
issue #2584 shows BLOCK and DROP traffic on the same priority stalling each other, so:
  REAL_TIME        control setpoints               DROP, express  (a late setpoint is useless)
  INTERACTIVE_HIGH state, reference                DROP, express
  INTERACTIVE_LOW  mission commands, events        BLOCK          (must not be lost)
  DATA_HIGH        detections, persons, plans,     BLOCK          (a found person is never lost;
                   lockstep acks                                  an ack follows its results)
  DATA             mission/autopilot status        DROP           (next one supersedes it)
  DATA_LOW         camera frames                   DROP           (stale frames are worthless,
                                                                   and never queue ahead of control)
  BACKGROUND       health                          DROP
Durable topics (`cache` > 0: persons, events, plans) survive a lost ground link and reach a
ground station that joins late: zenoh.ext's AdvancedPublisher cache with the subscribers'
history and sample recovery.
docs/ARCHITECTURE.md's topic table is generated from TOPICS (`sar topics --markdown`) and a
test keeps the two equal.
"""
from __future__ import annotations

import re
from dataclasses import dataclass


from services.common import messages as m

FLEET = "fleet"
_VEHICLE_RE = re.compile(r"^[a-z][a-z0-9_]{0,31}$")


def check_vehicle_id(vehicle: str) -> str:
    if not _VEHICLE_RE.match(vehicle or "") or vehicle == FLEET:
        raise ValueError(f"bad vehicle id {vehicle!r}: lower-case letters/digits/_ , not 'fleet'")
    return vehicle


def vehicle_ids(n: int) -> list[str]:
    return [f"v{i}" for i in range(n)]


# zenoh's priorities, highest first, and congestion controls, by their zenoh.Priority /
# zenoh.CongestionControl member names: the catalog is data, services.common.bus maps it to
# zenoh, so a library that reads the catalog needs no zenoh.
PRIORITIES = ("REAL_TIME", "INTERACTIVE_HIGH", "INTERACTIVE_LOW", "DATA_HIGH", "DATA",
              "DATA_LOW", "BACKGROUND")
CONGESTION = ("DROP", "BLOCK")


@dataclass(frozen=True)
class QoS:
    priority: str
    congestion: str
    express: bool = False

    def __post_init__(self):
        if self.priority not in PRIORITIES or self.congestion not in CONGESTION:
            raise ValueError(f"QoS({self.priority!r}, {self.congestion!r}): priority one of "
                             f"{PRIORITIES}, congestion one of {CONGESTION}")

    def describe(self) -> str:
        return f"{self.priority}/{self.congestion}" + ("/express" if self.express else "")


CONTROL = QoS("REAL_TIME", "DROP", True)
STATE = QoS("INTERACTIVE_HIGH", "DROP", True)
COMMAND = QoS("INTERACTIVE_LOW", "BLOCK")
RESULT = QoS("DATA_HIGH", "BLOCK")
# Persons: express, never held for a batch. In lockstep the planner takes a person at the
# tick its frame's capture + detection_latency_s reaches, whose clock (a higher priority) can
# go out right after the detector's ack: a batched report would reach the planner after it.
PERSON = QoS("DATA_HIGH", "BLOCK", True)
# Lockstep progress: on the results' priority and FIFO behind them, so that a detector's
# persons reach the bus before the ack that lets time move past their frame; express (no
# batching delay: every lockstep tick waits for some ack)
LOCKSTEP = QoS("DATA_HIGH", "BLOCK", True)
# A router's queue to a link has one lane per priority, and a message that waits for room in
# its lane holds the lane for every sender of that priority: a DROP message queued behind a
# waiting BLOCK one would stall the session that sent it (and that session's state or
# setpoints) for as long as a congested radio link takes. So no priority carries both, and
# DATA, zenoh's own for queries and their replies (the caches' catch-up), carries no DROP
# topic of ours: the status the ground hears shares the state's lane (DROP only), ahead of
# the catch-up. tests/test_common_bus.py keeps the rule, tests/test_field_link_blocking.py
# ("history") measures it.
ZENOH_QUERY_PRIORITY = "DATA"
STATUS = QoS("INTERACTIVE_HIGH", "DROP")
BULK = QoS("DATA_LOW", "DROP")
HEALTH = QoS("BACKGROUND", "DROP")


@dataclass(frozen=True)
class Topic:
    name: str            # the part after sar/<vehicle>/
    msg: type            # message class from services.common.messages
    qos: QoS
    scope: str           # "vehicle" | "fleet"
    publisher: str
    subscribers: str
    rate: str
    frame: str
    # > 0: durable across link outages and late joiners: an AdvancedPublisher keeps the last
    # `cache` samples, subscribers take the history on joining and recover missed samples
    # (zenoh.ext; services/common/bus.py). 0: plain best-effort / reliable pub/sub.
    cache: int = 0

    def key(self, vehicle: str | None = None) -> str:
        if self.scope == FLEET:
            return f"sar/{FLEET}/{self.name}"
        if vehicle is None:
            raise ValueError(f"topic {self.name} is per vehicle: give a vehicle id")
        return f"sar/{check_vehicle_id(vehicle)}/{self.name}"

    def wildcard(self) -> str:
        return f"sar/{FLEET}/{self.name}" if self.scope == FLEET else f"sar/*/{self.name}"


TOPICS: dict[str, Topic] = {t.name: t for t in [
    Topic("state", m.VehicleStateMsg, STATE, "vehicle", "sim | mavlink_gateway",
          "controller, executor, coordinator, detector, ground_station", "100 Hz", "ENU / FLU"),
    Topic("setpoint/attitude", m.AttitudeSetpointMsg, CONTROL, "vehicle", "controller",
          "mavlink_gateway | sim", "100 Hz", "ENU / FLU"),
    Topic("reference", m.ReferenceMsg, STATE, "vehicle", "executor", "controller", "50 Hz", "ENU"),
    Topic("camera/frame", m.CameraFrameMsg, BULK, "vehicle", "sim",
          "detector, ground_station (mosaic)", "by distance (10 Hz max)",
          "optical (x right, y down, z fwd) -> ENU"),
    # the ground's copies over a radio link (run.ground_link = "field"), thinned on board
    Topic("downlink/state", m.VehicleStateMsg, STATUS, "vehicle", "downlink",
          "ground_station, coordinator (field link)", "downlink.state_hz (5 Hz wall)",
          "ENU / FLU"),
    Topic("downlink/frame", m.CameraFrameMsg, BULK, "vehicle", "downlink",
          "ground_station (mosaic, field link)", "downlink.frame_hz (0.5 Hz wall)",
          "optical -> ENU"),
    Topic("detections", m.DetectionBatchMsg, RESULT, "vehicle", "detector",
          "ground_station", "per frame", "image px; ENU"),
    Topic("persons", m.ConfirmedPersonMsg, PERSON, "vehicle", "detector",
          "executor, coordinator, ground_station", "on confirmation", "ENU + WGS-84",
          cache=1000),
    Topic("mission/status", m.MissionStatusMsg, STATUS, "vehicle", "executor",
          "coordinator, ground_station", "2 Hz", "-"),
    Topic("mission/plan", m.MissionPlanMsg, RESULT, "vehicle", "executor",
          "ground_station, coordinator (the assignment, after a restart)",
          "on change", "ENU", cache=4),
    Topic("mission/command", m.MissionCommandMsg, COMMAND, "fleet", "ground_station",
          "coordinator, mavlink_gateway", "on demand", "-"),
    Topic("mission/fleet", m.FleetStatusMsg, STATUS, "fleet", "coordinator",
          "executors (the ground link's heartbeat), ground_station", "1 Hz wall", "-"),
    Topic("executor/command", m.MissionCommandMsg, COMMAND, "vehicle", "coordinator",
          "executor", "on demand, resent 1 Hz until acked", "-"),
    Topic("executor/ack", m.CommandAckMsg, COMMAND, "vehicle", "executor", "coordinator",
          "per order (again for a resent one)", "-"),
    Topic("events", m.EventMsg, COMMAND, "fleet", "every service", "ground_station",
          "on demand", "-", cache=1000),
    Topic("autopilot/command", m.AutopilotCommandMsg, COMMAND, "vehicle", "executor, ground_station",
          "mavlink_gateway", "on demand", "-"),
    Topic("autopilot/ack", m.CommandAckMsg, COMMAND, "vehicle", "mavlink_gateway",
          "executor, ground_station", "on demand", "-"),
    Topic("autopilot/status", m.AutopilotStatusMsg, STATUS, "vehicle", "mavlink_gateway | sim",
          "executor, ground_station", "2 Hz", "WGS-84 home"),
    # Simulator ground truth, for metrics and scoring only: no controller, planner or detector
    # may subscribe to these (they would see what a real vehicle cannot).
    Topic("truth", m.VehicleStateMsg, STATUS, "vehicle", "sim", "benches, demo scoring (never "
          "controllers)", "50 Hz", "ENU / FLU"),
    Topic("world/truth", m.WorldTruthMsg, RESULT, "fleet", "sim", "demo scoring only",
          "on start + zenoh get", "ENU"),
    # Lockstep time (run.clock = "lockstep"): the sim owns the clock; the members that hold it
    # back report how far they got. The clock on CONTROL QoS (each tick supersedes the last,
    # and a late one holds the whole run back; on a BLOCK priority a slow subscriber, the
    # ground station, would hold every tick back).
    Topic("clock", m.ClockMsg, CONTROL, "fleet", "sim", "every service",
          "50 Hz sim and when a member is due (the sim of sim.lockstep.owner)", "-"),
    Topic("lockstep/ack", m.LockstepAckMsg, LOCKSTEP, "vehicle", "detector, executor, sim",
          "sim (clock owner: its vehicle's and the other sims')",
          "per frame / tick, 1 Hz wall idle", "-"),
]}


def health_key(vehicle: str, service: str) -> str:
    return f"sar/{vehicle}/health/{service}"


def alive_key(vehicle: str, service: str) -> str:
    return f"sar/{vehicle}/alive/{service}"


HEALTH_WILDCARD = "sar/*/health/*"
ALIVE_WILDCARD = "sar/*/alive/*"


def topic_for_key(key: str) -> Topic | None:
    """The catalog entry a concrete key belongs to (None for health/bench/unknown keys)."""
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != "sar":
        return None
    t = TOPICS.get(parts[2])
    if t is None or (t.scope == FLEET) != (parts[1] == FLEET):
        return None
    return t


def qos_for_key(key: str) -> QoS:
    if "/health/" in key:
        return HEALTH
    t = topic_for_key(key)
    return t.qos if t else STATUS


def markdown_table() -> str:
    rows = ["| key | message | publisher | subscribers | rate | QoS | frame |",
            "|---|---|---|---|---|---|---|"]
    for t in TOPICS.values():
        key = t.wildcard().replace("/*/", "/<vehicle>/")
        qos = t.qos.describe() + (f" + cache {t.cache}" if t.cache else "")
        rows.append(f"| `{key}` | {t.msg.TYPE} | {t.publisher} | {t.subscribers} | {t.rate} | "
                    f"{qos} | {t.frame} |")
    rows.append(f"| `sar/<vehicle>/health/<service>` | ServiceHealth | bus layer of every service"
                f" | sar status, ground_station | 1 Hz | {HEALTH.describe()} | - |")
    rows.append("| `sar/<vehicle>/alive/<service>` | liveliness token | every service | "
                "sar status, launcher, executor | lease 1 s | - | - |")
    return "\n".join(rows)
