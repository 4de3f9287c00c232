"""The config pieces every process uses: the bus and run sections, and the loader that merges
defaults, a TOML file, SAR_* environment variables and --set overrides into a pydantic model.

Loaded, in increasing precedence, from: the defaults written in the section models (each
service's own `config.py`), a TOML file (`--config FILE` or `SAR_CONFIG`), environment
variables `SAR_<SECTION>__<FIELD>[__<SUBFIELD>]=value` (values parsed as TOML scalars/arrays when
they parse, else taken as strings), and `--set section.field=value` overrides from the CLI.
The whole config (every section) is composed by the application (sar_app/config.py); the
launcher hands the merged result to each child as SAR_CONFIG_JSON so every process of a run
sees the same config.
"""
from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path
from typing import Any, Literal, Protocol, TypeVar

from pydantic import BaseModel, ConfigDict, Field, model_validator

from services.common.security import SecurityConfig

ModelT = TypeVar("ModelT", bound=BaseModel)


class ProcessConfig(Protocol):
    """What every process reads of the composed config (sar_app.config.SarConfig)."""
    run: "RunConfig"
    bus: "BusConfig"


# zenoh's transmit queue lanes (one per priority), as its config names them
ZENOH_LANES = ("control", "real_time", "interactive_high", "interactive_low", "data_high",
               "data", "data_low", "background")


def tx_queue_sizes(batches: int) -> dict[str, int]:
    """zenoh's `transport.link.tx.queue.size`: `batches` in every lane."""
    return {lane: int(batches) for lane in ZENOH_LANES}


class BusConfig(BaseModel):
    """How a process opens its Zenoh session (services.common.bus)."""
    model_config = ConfigDict(extra="forbid")
    mode: str = Field("client", description="zenoh mode of services: client | peer | router")
    # Services connect to the launcher's router by explicit endpoint; scouting stays off so a
    # run never wanders onto another run's (or another machine's) bus.
    connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    listen: list[str] = Field(default_factory=list, description="endpoints to listen on (peer/router)")
    router_listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    multicast_scouting: bool = False
    # A dead peer is dropped after lease_ms; keep-alives go out lease/keep_alive often. 1 s makes
    # a SIGSTOPped service vanish from liveliness within about a second.
    lease_ms: int = 1000
    keep_alive: int = 4
    # Zenoh shared memory does not cross containers and leaves /dev/shm segments behind a
    # SIGKILL: off by default.
    shared_memory: bool = False
    drop_log_interval_s: float = 1.0
    # A DROP publication waits this long for a full transmit queue before it is dropped
    # (zenoh's default is 1 ms). On a loaded machine zenoh's transmit thread can miss 1 ms; a
    # dropped state or setpoint costs far more than the wait (a lockstep tick waits for it),
    # and a dead link is still noticed by the lease.
    drop_wait_us: int = Field(20000, ge=0, le=1_000_000)
    # A router forwards each message on the thread that read it, and a BLOCK message waits
    # there for room on the link it goes to. Over a congested radio link every service's
    # BLOCK traffic (events, acks, the caches' catch-up after an outage) waits at once, and
    # with zenoh's 2 reading threads the router stops reading every session, the state's and
    # setpoints' too. One thread per waiting session keeps one free (ZENOH_RUNTIME set by the
    # user wins).
    router_rx_threads: int = Field(16, ge=2, le=256,
                                   description="a router's threads reading its links (zenoh rx)")
    # zenoh runs every link's transmit task on one thread by default (its tx runtime). A task
    # writing to a congested radio link holds it, and the router's local links (the state to
    # the controller on the same host) wait behind: in tests/test_field_link_blocking.py the
    # on-board state stream stopped for 3-9 s in 19 of 46 runs with 1 thread, in none of 32
    # with 8 (a user-set ZENOH_RUNTIME wins).
    router_tx_threads: int = Field(8, ge=1, le=256,
                                   description="a router's threads writing its links (zenoh tx)")
    # A router's queue to each link, per priority lane, in 64 kB batches (zenoh's default 2,
    # its most 16). A message that finds its lane full waits in the router, and holds the lane
    # for every other sender of that priority meanwhile (the ground-bound status behind the
    # caches' catch-up): 16 lets a vehicle's whole catch-up wait in the queue instead.
    router_tx_queue_batches: int = Field(16, ge=1, le=16,
                                         description="a router's queue per link and priority, "
                                                     "in batches")
    health_period_s: float = 1.0
    # A client's first connect gives up after this long (a refused login looks like a timeout
    # to zenoh, so it must end); once open, a session still reconnects to a restarted router.
    connect_timeout_ms: int = Field(5000, ge=100, description="first-connect timeout (client)")
    # TLS / mTLS / user-password / ACL profiles: services/common/security.py, docs/DEPLOYMENT.md
    security: SecurityConfig = Field(default_factory=SecurityConfig)


class RunConfig(BaseModel):
    """What a run is: vehicles, sim time, seed, where logs go.

    clock (services/common/clock.py): "lockstep" (default): the sim owns sim time and advances
    a control tick only when the controller, detector and planner have done their part, so a
    slow machine runs slower, never differently; `speed` is a ceiling (sim seconds per wall
    second at most, 0 = as fast as the machine goes). "wall": sim time = (wall - epoch) *
    speed in every process, for a real autopilot (`sar up --autopilot`), where nothing can
    hold time back."""
    model_config = ConfigDict(extra="forbid")
    vehicles: int = Field(1, ge=1, le=32)
    clock: Literal["lockstep", "wall"] = "lockstep"
    # what the ground hears of each vehicle: "full" (one machine, or a wired link: every topic
    # at its rate) or "field" (a radio link: telemetry and mosaic frames from the vehicle's
    # downlink service, thinned; docs/DEPLOYMENT.md "Field topology")
    ground_link: Literal["full", "field"] = "full"
    speed: float = Field(1.0, ge=0.0, le=100.0,
                         description="sim s per wall s (lockstep: at most; 0 = no ceiling)")
    seed: int = 0
    log_dir: str = "logs"
    # Wall clock only: sim time = (wall time - epoch) * speed. The launcher fixes epoch for all
    # its children so their clocks agree; 0 means "now" when the process starts.
    epoch: float = 0.0

    @model_validator(mode="after")
    def _check(self):
        if self.clock == "wall" and self.speed <= 0:
            raise ValueError("run.speed must be > 0 with run.clock = 'wall' (0 = no ceiling "
                             "is for lockstep only)")
        return self


class MavlinkLinkFacts(BaseModel):
    """The onboard MAVLink link both of its ends agree on: the gateway, whose section
    ([mavlink_gateway]) sets it, and the sim's PX4-like endpoint at the other end."""
    model_config = ConfigDict(extra="forbid", frozen=True)
    host: str
    gateway_port: int
    autopilot_port: int
    gcs_port: int
    gcs_bind_port: int
    system_id: int
    signing_key: str
    signing_key_file: str
    # telemetry rates [Hz] by message name: what the gateway asks for, the endpoint's defaults
    rates: dict[str, float]


class SharedFacts(BaseModel):
    """The few facts of a run that more than one service needs, copied by the application
    (sar_app.config.shared_facts) from the section that owns each, so that no service reads
    another service's section. No defaults: the owner's section sets each."""
    model_config = ConfigDict(extra="forbid", frozen=True)
    # the world ENU frame's origin: the autopilot's home ([sim.px4] home_lat / lon / alt_m)
    home_lat: float
    home_lon: float
    home_alt_m: float
    # sim timing: the lockstep tick ([sim] control_hz), how long a frame may take from the
    # camera to a detection in lockstep ([sim.lockstep] detection_latency_s), the planner's
    # reference rate ([planner.service] tick_hz)
    control_hz: float
    detection_latency_s: float
    reference_hz: float
    # the vehicle flown ([sim] airframe, thr_min, tilt_max_deg)
    airframe: str
    thr_min: float
    tilt_max_deg: float
    mavlink: MavlinkLinkFacts


class ServiceConfig:
    """What one service process sees of the run's config: `run`, `bus`, `shared` (SharedFacts)
    and its own sections, each under its section name (`cfg.planner`). Reading any other
    section raises AttributeError; tests/test_config_sections.py checks the source as well."""

    def __init__(self, run: RunConfig, bus: BusConfig, shared: SharedFacts,
                 sections: dict[str, BaseModel]):
        self.run, self.bus, self.shared = run, bus, shared
        self._sections = dict(sections)

    @classmethod
    def of(cls, cfg: Any, sections: tuple[str, ...]) -> "ServiceConfig":
        """The view of the composed config `cfg` (run, bus, shared and the named sections)."""
        return cls(cfg.run, cfg.bus, cfg.shared, {name: getattr(cfg, name) for name in sections})

    @property
    def sections(self) -> tuple[str, ...]:
        return tuple(self._sections)

    def __getattr__(self, name: str) -> Any:
        sections = self.__dict__.get("_sections", {})
        if name in sections:
            return sections[name]
        raise AttributeError(f"config section {name!r} is not this service's: it reads "
                             f"{', '.join(sorted(sections)) or 'no section'}, run, bus and shared")


ENV_PREFIX = "SAR_"
_RESERVED_ENV = {"SAR_CONFIG", "SAR_CONFIG_JSON", "SAR_VEHICLE", "SAR_SERVICE"}


def _parse_scalar(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _set_path(tree: dict, path: list[str], value: Any) -> None:
    node = tree
    for part in path[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ValueError(f"config path {'.'.join(path)} crosses a non-table value")
    node[path[-1]] = value


def _deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def load_model(model: type[ModelT], path: str | os.PathLike | None = None,
               overrides: list[str] | None = None, env: dict[str, str] | None = None) -> ModelT:
    """Build `model` from the layers above. Raises ValueError naming the bad key or value."""
    env = dict(os.environ if env is None else env)
    tree: dict = {}
    if "SAR_CONFIG_JSON" in env:  # set by the launcher: the parent's merged config, verbatim
        tree = json.loads(env["SAR_CONFIG_JSON"])
    path = path or env.get("SAR_CONFIG")
    if path:
        p = Path(path)
        if not p.is_file():
            raise ValueError(f"config file not found: {p}")
        with p.open("rb") as f:
            tree = _deep_merge(tree, tomllib.load(f))
    for key, text in sorted(env.items()):
        if not key.startswith(ENV_PREFIX) or key in _RESERVED_ENV or "__" not in key:
            continue
        parts = [p.lower() for p in key[len(ENV_PREFIX):].split("__")]
        _set_path(tree, parts, _parse_scalar(text))
    for item in overrides or []:
        if "=" not in item:
            raise ValueError(f"--set expects section.field=value, got {item!r}")
        k, v = item.split("=", 1)
        _set_path(tree, k.strip().split("."), _parse_scalar(v.strip()))
    try:
        return model.model_validate(tree)
    except Exception as exc:  # pydantic.ValidationError: re-raise with a short message
        raise ValueError(f"invalid config: {exc}") from exc
