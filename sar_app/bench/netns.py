"""Hosts of a field deployment as Linux network namespaces (tests, `sar bench link`): each namespace is one host (its own loopback, its own
router and services), joined to the ground host by a veth link the test creates, rate-limits
(tc tbf: this kernel has no netem), cuts (ip link set down) and removes. Root only; every
address lives on the test's own veth links (10.77.<n>.0/24 inside its namespaces)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def unavailable() -> str:
    """Why network namespaces cannot be made here ('' when they can)."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            return f"`{tool}` (iproute2) is not installed"
    probe = f"sarprobe{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return ""


def sh(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(list(args), capture_output=True, text=True)
    if check and r.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: {r.stderr.strip()}")
    return r


@dataclass
class VethLink:
    """A veth pair between the ground namespace and a vehicle's."""
    n: int
    ground_dev: str
    vehicle_dev: str
    ground_ns: str
    vehicle_ns: str

    @property
    def ground_ip(self) -> str:
        return f"10.77.{self.n}.1"

    @property
    def vehicle_ip(self) -> str:
        return f"10.77.{self.n}.2"

    def set_up(self, up: bool) -> None:
        """Cut (or restore) the link at both ends, as a radio out of range."""
        state = "up" if up else "down"
        sh("ip", "-n", self.ground_ns, "link", "set", self.ground_dev, state)
        sh("ip", "-n", self.vehicle_ns, "link", "set", self.vehicle_dev, state)

    def rate_limit(self, rate: str = "1mbit") -> None:
        """A token bucket on both ends: `rate` each way."""
        for ns, dev in ((self.ground_ns, self.ground_dev), (self.vehicle_ns, self.vehicle_dev)):
            sh("tc", "-n", ns, "qdisc", "replace", "dev", dev, "root", "tbf", "rate", rate,
               "burst", "32kbit", "latency", "400ms")

    def tx_bytes(self, vehicle_side: bool = True) -> int:
        ns, dev = (self.vehicle_ns, self.vehicle_dev) if vehicle_side else \
            (self.ground_ns, self.ground_dev)
        out = sh("ip", "-n", ns, "-s", "link", "show", dev).stdout.splitlines()
        i = next(k for k, line in enumerate(out) if line.strip().startswith("TX:"))
        return int(out[i + 1].split()[0])


@dataclass
class Hosts:
    """One ground namespace and one per vehicle; `close()` removes them all (and everything
    running inside dies with its namespace's processes, which the caller stops first)."""
    tag: str = field(default_factory=lambda: f"{os.getpid() % 100000}")
    ground: str = ""
    vehicles: dict[str, str] = field(default_factory=dict)
    links: dict[str, VethLink] = field(default_factory=dict)

    def __post_init__(self):
        self.ground = f"sarg{self.tag}"
        sh("ip", "netns", "add", self.ground)
        sh("ip", "-n", self.ground, "link", "set", "lo", "up")

    def add_vehicle(self, vehicle: str) -> VethLink:
        n = len(self.vehicles) + 1
        ns = f"sar{vehicle}{self.tag}"
        sh("ip", "netns", "add", ns)
        self.vehicles[vehicle] = ns
        sh("ip", "-n", ns, "link", "set", "lo", "up")
        link = VethLink(n, f"g{vehicle}{self.tag}"[:15], f"v{vehicle}{self.tag}"[:15], self.ground, ns)
        sh("ip", "link", "add", link.ground_dev, "netns", self.ground, "type", "veth", "peer",
           "name", link.vehicle_dev, "netns", ns)
        sh("ip", "-n", self.ground, "addr", "add", f"{link.ground_ip}/24", "dev", link.ground_dev)
        sh("ip", "-n", ns, "addr", "add", f"{link.vehicle_ip}/24", "dev", link.vehicle_dev)
        link.set_up(True)
        self.links[vehicle] = link
        return link

    def popen(self, ns: str, args: list[str], log: Path, env: dict | None = None
              ) -> subprocess.Popen:
        """A process inside namespace `ns` (the repository as its working directory)."""
        e = {k: v for k, v in os.environ.items() if not k.startswith("SAR_")}
        e.update(env or {})
        e["PYTHONUNBUFFERED"] = "1"
        f = open(log, "ab")
        return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, *args], cwd=REPO,
                                env=e, stdout=f, stderr=subprocess.STDOUT,
                                stdin=subprocess.PIPE, start_new_session=True)

    def run(self, ns: str, args: list[str], timeout: float = 60.0, env: dict | None = None
            ) -> subprocess.CompletedProcess:
        e = {k: v for k, v in os.environ.items() if not k.startswith("SAR_")}
        e.update(env or {})
        return subprocess.run(["ip", "netns", "exec", ns, sys.executable, *args], cwd=REPO,
                              env=e, capture_output=True, text=True, timeout=timeout)

    def close(self) -> None:
        for ns in [*self.vehicles.values(), self.ground]:
            stop_in(ns)      # whatever still runs inside (a process the caller did not stop)
            sh("ip", "netns", "del", ns, check=False)


def stop_in(ns: str) -> None:
    """SIGKILL every process of namespace `ns` (a host losing its power)."""
    for pid in sh("ip", "netns", "pids", ns, check=False).stdout.split():
        try:
            os.kill(int(pid), 9)
        except (ProcessLookupError, ValueError):
            pass


class Probe:
    """sar_app/bench/field_probe.py inside a namespace: one JSON request, one JSON answer."""

    def __init__(self, hosts, ns: str, args: list[str], cfg_json: str, log):
        self.p = hosts.popen(ns, ["-m", "sar_app.bench.field_probe", *args], log,
                             {"SAR_CONFIG_JSON": cfg_json})
        self.log = log
        self.out = open(log, "rb")

    def _line(self, deadline: float) -> bytes | None:
        """The next whole line the probe wrote (the file grows while it is read: a line read
        before its end was written is completed, not taken half)."""
        buf = b""
        while time.monotonic() < deadline:
            chunk = self.out.readline()
            if not chunk:
                time.sleep(0.02)
                continue
            buf += chunk
            if buf.endswith(b"\n"):
                return buf
        return None

    def ask(self, **req):
        self.p.stdin.write((json.dumps(req) + "\n").encode())
        self.p.stdin.flush()
        deadline = time.monotonic() + 60
        while (line := self._line(deadline)) is not None:
            try:
                return json.loads(line)
            except ValueError:
                continue          # a log line of the probe's
        raise TimeoutError(f"no answer to {req}")

    def wait_ready(self, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while (line := self._line(deadline)) is not None:
            if b'"ready"' in line:
                return
        raise TimeoutError(f"probe not ready: {self.log.read_text()[-2000:]}")

    def close(self) -> None:
        if self.p.poll() is None:
            self.p.stdin.close()
            try:
                self.p.wait(10)
            except Exception:
                self.p.kill()
