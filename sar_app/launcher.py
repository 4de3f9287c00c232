"""`sar up`: start a Zenoh router and every service as its own OS process, and supervise them.

- Each child runs `python -m <module> --vehicle <id>` in its own process group, with the run's
  merged config in SAR_CONFIG_JSON (so --config/--set/--speed/--seed/--vehicles reach every
  service) and PR_SET_PDEATHSIG so it dies with the launcher even if the launcher is SIGKILLed.
- Output of each child goes to <log_dir>/<run>/<service>-<vehicle>.log; warnings and errors, and
  the launcher's own events (started, exited, restarting in Xs) go to the console.
- A child that exits is restarted with exponential backoff (launcher.restart_backoff_s); the
  backoff resets once it has stayed up restart_reset_after_s.
- stop(): SIGTERM to every group (services first, router last), SIGKILL after stop_timeout_s.
Services whose module does not exist yet are simply not started.
"""
from __future__ import annotations

import ctypes
import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from services.common import topics as tp
from sar_app.config import SarConfig

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class ServiceSpec:
    name: str
    module: str
    per_vehicle: bool

    def available(self) -> bool:
        try:
            return importlib.util.find_spec(self.module) is not None
        except ModuleNotFoundError:
            return False


# The stack, in start order. docker-compose.yml mirrors this list (a test keeps them in step).
SERVICES: list[ServiceSpec] = [
    ServiceSpec("sim", "services.sim.service", True),
    ServiceSpec("mavlink_gateway", "services.mavlink_gateway.service", True),
    ServiceSpec("controller", "services.controller.service", True),
    ServiceSpec("detector", "services.detector.service", True),
    ServiceSpec("executor", "services.planner.service_executor", True),
    ServiceSpec("downlink", "services.downlink.service", True),
    ServiceSpec("coordinator", "services.planner.service_coordinator", False),
    ServiceSpec("ground_station", "ground_station.service", False),
]
ROUTER = ServiceSpec("router", "sar_app.router", False)
# A deployment's hosts (docs/DEPLOYMENT.md, "Field topology"): "all" on one machine (the
# default: `sar up`, `make run`), else one host per vehicle (its per-vehicle services and its
# own router, linked to the ground's) and one ground host (the fleet-level services).
ROLES = ("all", "vehicle", "ground")


def role_services(specs: list[ServiceSpec], role: str) -> list[ServiceSpec]:
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}, not {role!r}")
    if role == "all":
        return list(specs)
    return [s for s in specs if s.per_vehicle == (role == "vehicle")]


def stack_services(cfg: SarConfig, only: list[str] | None = None) -> list[ServiceSpec]:
    """The stack's services plus launcher.extra_services, optionally restricted to `only`."""
    specs = list(SERVICES)
    for item in cfg.launcher.extra_services:
        name, sep, module = item.partition("=")
        if not sep or not name or not module:
            raise ValueError(f"launcher.extra_services entry {item!r}: expected name=module")
        module, _, scope = module.partition(":")
        specs.append(ServiceSpec(name.strip(), module.strip(), scope.strip() != "fleet"))
    if only:
        known = {s.name for s in specs}
        unknown = set(only) - known
        if unknown:
            raise ValueError(f"unknown service(s) {sorted(unknown)}; known: {sorted(known)}")
        specs = [s for s in specs if s.name in only]
    return specs


def _pdeathsig():
    """Runs in the child before exec: die with the parent; own process group."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def endpoint_host_port(endpoint: str) -> tuple[str, int]:
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    return host.strip("[]"), int(port.split("#")[0])


def wait_port(host: str, port: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


_HANDED_OUT: set[int] = set()
_HANDED_OUT_LOCK = threading.Lock()


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A loopback port nothing holds now (TCP by default), for a bench's or a test's own router.
    Never the same port twice in one process: the OS may give a just-closed port out again, so
    four calls for one test's MAVLink ports could return a port twice (both ends then bind it),
    or a port an earlier test's socket is still closing."""
    for _ in range(1000):
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        with _HANDED_OUT_LOCK:
            if port not in _HANDED_OUT:
                _HANDED_OUT.add(port)
                return port
    raise RuntimeError("no loopback port left that this process has not handed out")


def free_udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


def stop_process(proc: subprocess.Popen, timeout: float = 5.0) -> None:
    """SIGTERM, then SIGKILL if it is still running after `timeout` s."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class RouterProcess:
    """A real zenoh router (`python -m sar_app.router`) in its own process on its own loopback
    port: what the benches and the tests start when they need a bus without the launcher."""

    def __init__(self, port: int | None = None, env: dict[str, str] | None = None):
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.env = env
        self.proc: subprocess.Popen | None = None

    def start(self, timeout_s: float = 15.0) -> "RouterProcess":
        env = self.env or {k: v for k, v in os.environ.items() if not k.startswith("SAR_")}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sar_app.router", "--listen", self.endpoint],
            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        if not wait_port("127.0.0.1", self.port, timeout_s):
            self.stop()
            raise RuntimeError(f"router did not listen on {self.endpoint} within {timeout_s} s")
        return self

    def stop(self) -> None:
        if self.proc:
            stop_process(self.proc)

    def __enter__(self) -> "RouterProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def port_in_use(host: str, port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
            return False
        except OSError:
            return True


@dataclass
class Child:
    spec: ServiceSpec
    vehicle: str
    log_path: Path
    proc: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    backoff_i: int = 0
    restart_at: float | None = None
    reader: threading.Thread | None = None
    extra_args: list[str] = field(default_factory=list)

    @property
    def label(self) -> str:
        return self.spec.name if self.vehicle == tp.FLEET else f"{self.spec.name}[{self.vehicle}]"


class Launcher:
    def __init__(self, cfg: SarConfig, services: list[ServiceSpec] | None = None,
                 log_dir: str | Path | None = None, console: Callable[[str], None] | None = None,
                 with_router: bool = True, extra_args: dict[str, list[str]] | None = None,
                 vehicles: list[str] | None = None, router_connect: list[str] | None = None):
        """vehicles: the per-vehicle services' vehicles (default: the run's v0..vN-1; a vehicle
        host: its own); router_connect: routers this host's router links to (the ground's)."""
        if not cfg.run.epoch:
            cfg = cfg.model_copy(deep=True)
            cfg.run.epoch = time.time()
        self.cfg = cfg
        self.services = [s for s in (stack_services(cfg) if services is None else services)
                         if s.available()]
        stamp = time.strftime("%Y%m%d-%H%M%S")
        self.log_dir = Path(log_dir or cfg.run.log_dir) / f"run-{stamp}-{os.getpid()}"
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.console = console or (lambda s: print(s, flush=True))
        self.with_router = with_router
        self.extra_args = extra_args or {}
        self.vehicles = vehicles or tp.vehicle_ids(cfg.run.vehicles)
        for v in self.vehicles:
            tp.check_vehicle_id(v)
        self.router_connect = list(router_connect or [])
        self.children: list[Child] = []
        self._lock = threading.Lock()
        self._stopping = False
        self.t0 = time.monotonic()

    def say(self, text: str) -> None:
        self.console(f"[{time.monotonic() - self.t0:7.1f}s] {text}")

    # ------------------------------------------------------------------ start
    def _env(self, child: Child) -> dict:
        env = dict(os.environ)
        env["SAR_CONFIG_JSON"] = self.cfg.model_dump_json()
        env["SAR_VEHICLE"] = child.vehicle
        env["PYTHONUNBUFFERED"] = "1"
        env.pop("SAR_CONFIG", None)  # already merged into SAR_CONFIG_JSON
        for k in [k for k in env if k.startswith("SAR_") and "__" in k]:
            env.pop(k)  # env overrides are already merged too; don't apply twice
        return env

    def _spawn(self, child: Child) -> None:
        # the router is its own program; every service runs through the service entry point
        entry = ["-m", ROUTER.module] if child.spec is ROUTER else \
            ["-m", "sar_app.service", child.spec.module]
        cmd = [sys.executable, *entry, "--vehicle", child.vehicle,
               *child.extra_args, *self.extra_args.get(child.spec.name, [])]
        logf = open(child.log_path, "ab", buffering=0)
        child.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, env=self._env(child),
                                      start_new_session=True, preexec_fn=_pdeathsig)
        child.started_at = time.monotonic()
        child.restart_at = None
        child.reader = threading.Thread(target=self._pump, args=(child, child.proc, logf),
                                        daemon=True)
        child.reader.start()
        self.say(f"started {child.label} (pid {child.proc.pid})")

    def _pump(self, child: Child, proc: subprocess.Popen, logf) -> None:
        """Copy a child's output to its log file; echo warnings and errors to the console."""
        try:
            for line in iter(proc.stdout.readline, b""):
                logf.write(line)
                text = line.decode(errors="replace").rstrip()
                if " WARNING " in text or " ERROR " in text or "Traceback" in text:
                    self.console(f"  {child.label}: {text}")
        finally:
            logf.close()

    def start(self) -> None:
        if self.with_router:
            host, port = endpoint_host_port(self.cfg.bus.router_listen[0])
            if port_in_use(host, port):
                raise RuntimeError(f"router endpoint {host}:{port} is already in use (another "
                                   f"`sar up`?): stop it or set bus.router_listen")
            router = Child(ROUTER, tp.FLEET, self.log_dir / "router.log",
                           extra_args=[a for ep in self.router_connect for a in ("--connect", ep)])
            self.children.append(router)
            self._spawn(router)
            if not wait_port(host, port, 15.0):
                self.stop()
                raise RuntimeError(f"zenoh router did not listen on {host}:{port} within 15 s; "
                                   f"see {router.log_path}")
        for spec in self.services:
            for v, args in self.instances(spec):
                child = Child(spec, v, self.log_dir / f"{spec.name}-{v}.log", extra_args=args)
                self.children.append(child)
                self._spawn(child)
        self.say(f"logs in {self.log_dir}")

    def instances(self, spec: ServiceSpec) -> list[tuple[str, list[str]]]:
        """(vehicle id, extra arguments) of each process of a service: one per vehicle, one for
        a fleet-level service, or the detector's shared pool (detector.pool_workers > 0:
        worker k is `poolk --serve` the vehicles i with i % K == k)."""
        vehicles = self.vehicles
        if not spec.per_vehicle:
            return [(tp.FLEET, [])]
        k_workers = self.cfg.detector.pool_workers if spec.name == "detector" else 0
        if k_workers <= 0:
            return [(v, []) for v in vehicles]
        k_workers = min(k_workers, len(vehicles))
        return [(f"pool{k}", ["--serve", ",".join(vehicles[k::k_workers])])
                for k in range(k_workers)]

    # ------------------------------------------------------------------ supervise
    def poll(self) -> None:
        now = time.monotonic()
        with self._lock:
            if self._stopping:
                return
            for child in self.children:
                if child.proc is None:
                    continue
                if child.restart_at is not None:
                    if now >= child.restart_at:
                        child.restarts += 1
                        self._spawn(child)
                    continue
                rc = child.proc.poll()
                if rc is None:
                    if now - child.started_at > self.cfg.launcher.restart_reset_after_s:
                        child.backoff_i = 0
                    continue
                backoffs = self.cfg.launcher.restart_backoff_s
                delay = backoffs[min(child.backoff_i, len(backoffs) - 1)]
                child.backoff_i += 1
                child.restart_at = now + delay
                how = f"signal {-rc}" if rc < 0 else f"code {rc}"
                self.say(f"{child.label} exited ({how}); restarting in {delay:g}s "
                         f"(restart #{child.restarts + 1}, log {child.log_path})")

    def run(self, stop: threading.Event) -> None:
        while not stop.wait(0.1):
            self.poll()

    def child(self, name: str, vehicle: str = tp.FLEET) -> Child:
        for c in self.children:
            if c.spec.name == name and c.vehicle == vehicle:
                return c
        raise KeyError(f"{name}[{vehicle}] is not part of this run")

    # ------------------------------------------------------------------ stop
    def cpu_seconds(self) -> dict[str, float]:
        """CPU seconds (user + system) each running child has used, by label: where a run's
        time went. Linux only (/proc); {} elsewhere. Read before stop()."""
        out: dict[str, float] = {}
        for c in self.children:
            if c.proc is None or c.proc.poll() is not None:
                continue
            s = process_cpu_s(c.proc.pid)
            if s is not None:
                out[c.label] = round(s, 1)
        return out

    def stop(self) -> None:
        with self._lock:
            self._stopping = True
        order = [c for c in self.children if c.spec is not ROUTER] + \
                [c for c in self.children if c.spec is ROUTER]
        for group in (order[:-1] if self.with_router else order, order[-1:] if self.with_router else []):
            live = [c for c in group if c.proc and c.proc.poll() is None]
            for c in live:
                _signal_group(c.proc, signal.SIGTERM)
            deadline = time.monotonic() + self.cfg.launcher.stop_timeout_s
            for c in live:
                try:
                    c.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    self.say(f"{c.label} ignored SIGTERM; killing")
                    _signal_group(c.proc, signal.SIGKILL)
                    c.proc.wait(timeout=5)
            for c in group:
                if c.proc:
                    _signal_group(c.proc, signal.SIGKILL)  # stragglers in the group
                if c.reader:
                    c.reader.join(timeout=2)
        self.say("all services stopped")


_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def process_cpu_s(pid: int) -> float | None:
    """utime + stime of a live process from /proc/<pid>/stat (fields 14 and 15), or None."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()   # after "pid (comm) ": field 3 onwards
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def describe(cfg: SarConfig) -> str:
    return json.dumps({"vehicles": cfg.run.vehicles, "speed": cfg.run.speed, "seed": cfg.run.seed})
