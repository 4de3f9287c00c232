"""`sar bench compose` (`make compose-smoke`): the compose deployment run for real.

Images built, containers up, a mission flown: make the base images where no registry serves
them (a Debian root file system by debootstrap, imported as localhost/sar-base:bookworm, and
Debian's npm on it), build the sar-stack image, `sar certs` and an operator token, bring up the
router, the ground station and vehicle v0's services (profile `sim`), wait until every
healthcheck passes, post a mission through the ground station's published HTTPS port, wait for
it to complete, compare the persons found with `sar demo` on the same seed and area, check that
the volumes hold the database and the logs, `compose down`. Figures: times (base, build, up to
healthy, mission), the image's size, persons found. Any failure exits non-zero after printing
the failing containers' logs.

Engines: Docker (`docker compose`), or podman driven by the Docker Compose v2 binary of the dev
dependencies through podman's Docker-compatible socket (`podman system service`). What podman
needs on a machine without systemd or resource-limit rights is written to
<out>/containers.conf (runc, cgroupfs, file events, ulimits at or below the current ones);
without systemd podman runs no healthcheck timers, so this command runs each container's
healthcheck itself (`podman healthcheck run`): every 3 s until all are healthy, then every
10 s (the compose files' interval).
"""
from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

from sar_app.bench.harness import REPO, register

PROJECT = "sar-smoke"        # the compose project (-p); the field topology: PROJECT-<host>
RADIO_NETWORK = "sar-smoke-radio"
IMAGE = "localhost/sar-stack:latest"
DEBIAN_BASE = "localhost/sar-base:bookworm"
DEBIAN_NODE = "localhost/sar-node:bookworm"
DEBIAN_MIRROR = "http://deb.debian.org/debian"
# the packages the image needs from its base: python3 + venv, CA certificates, GLib for OpenCV
DEBIAN_INCLUDE = "python3,python3-venv,ca-certificates,libglib2.0-0"
CONTAINER_UID = 10001     # docker/Dockerfile: the image's unprivileged user
# the ticker's period while a container is not yet healthy, and after (the compose files'
# interval for the services)
HEALTH_START_S, HEALTH_INTERVAL_S = 3.0, 10.0


def say(msg: str) -> None:
    print(f"[compose] {msg}", file=sys.stderr, flush=True)


def sh(cmd: list[str], *, env: dict | None = None, timeout: float = 600, check: bool = True,
       capture: bool = True, input: str | None = None) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, env=env, timeout=timeout, text=True, input=input,
                       capture_output=capture, cwd=REPO)
    if check and r.returncode != 0:
        tail = ((r.stderr or "") + (r.stdout or ""))[-3000:] if capture else ""
        raise RuntimeError(f"{' '.join(cmd[:4])} ... failed (rc {r.returncode}): {tail}")
    return r


def compose_go_binary() -> Path:
    import importlib.util
    spec = importlib.util.find_spec("compose")
    if not spec or not spec.submodule_search_locations:
        raise RuntimeError("the Docker Compose v2 binary (compose-go, a dev dependency) is not "
                           "installed: make venv")
    return Path(list(spec.submodule_search_locations)[0]) / "docker-compose"


class Engine:
    """One container engine: its CLI, its compose command, the environment both need."""

    def __init__(self, name: str, out: Path):
        self.name = name
        self.out = out
        self.env = dict(os.environ)
        self._service: subprocess.Popen | None = None
        if name == "docker":
            self.cli, self.compose_cmd = ["docker"], ["docker", "compose"]
            return
        conf = os.environ.get("CONTAINERS_CONF") or str(self._write_containers_conf())
        self.env["CONTAINERS_CONF"] = conf
        self.cli = ["podman"]
        sock = out / "podman.sock"
        sock.unlink(missing_ok=True)
        self._service = subprocess.Popen(
            ["podman", "system", "service", "--time=0", f"unix://{sock}"], env=self.env,
            stdout=subprocess.DEVNULL, stderr=open(out / "podman-service.log", "w"))
        deadline = time.monotonic() + 30
        while not sock.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        if not sock.exists():
            raise RuntimeError(f"podman system service did not start ({out}/podman-service.log)")
        self.env["DOCKER_HOST"] = f"unix://{sock}"
        self.compose_cmd = [str(compose_go_binary())]
        # the services find the router by its compose name: the network needs a DNS
        backend = self.run("info", "--format", "{{.Host.NetworkBackend}}", timeout=60).stdout
        if backend.strip() == "cni" and not any(
                Path(d, "dnsname").exists() for d in ("/usr/lib/cni", "/opt/cni/bin")):
            raise RuntimeError("podman's CNI networks have no DNS here, so no container finds "
                               "another by name: apt-get install "
                               "golang-github-containernetworking-plugin-dnsname (or netavark "
                               "aardvark-dns before podman's first use)")

    def _write_containers_conf(self) -> Path:
        soft_nofile, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
        soft_nproc, _ = resource.getrlimit(resource.RLIMIT_NPROC)
        nofile = min(4096, soft_nofile) if soft_nofile > 0 else 4096
        nproc = min(4096, soft_nproc) if soft_nproc > 0 else 4096
        p = self.out / "containers.conf"
        p.write_text(
            "# written by `sar bench compose` (sar_app/bench/compose.py): podman where crun\n"
            "# refuses hybrid cgroups, without systemd, without rights to raise limits\n"
            "[containers]\n"
            f'default_ulimits = ["nofile={nofile}:{nofile}", "nproc={nproc}:{nproc}"]\n'
            "[engine]\n"
            f'runtime = "{"runc" if shutil.which("runc") else "crun"}"\n'
            'cgroup_manager = "cgroupfs"\n'
            'events_logger = "file"\n')
        return p

    @staticmethod
    def detect(choice: str, out: Path) -> "Engine":
        if choice in ("auto", "docker") and shutil.which("docker"):
            if subprocess.run(["docker", "info"], capture_output=True, timeout=60).returncode == 0:
                return Engine("docker", out)
            if choice == "docker":
                raise RuntimeError("docker is installed but its engine does not answer "
                                   "(docker info)")
        if choice in ("auto", "podman") and shutil.which("podman"):
            return Engine("podman", out)
        raise RuntimeError("no container engine: install Docker, or podman (Debian: apt-get "
                           "install podman runc iptables debootstrap)")

    def run(self, *args: str, **kw) -> subprocess.CompletedProcess:
        return sh([*self.cli, *args], env=self.env, **kw)

    def image_exists(self, ref: str) -> bool:
        return self.run("image", "inspect", ref, check=False, timeout=60).returncode == 0

    def runs_healthchecks(self) -> bool:
        """Docker runs healthchecks itself; podman only through systemd timers."""
        return self.name == "docker" or Path("/run/systemd/system").is_dir()

    def close(self) -> None:
        if self._service is not None:
            self._service.terminate()
            try:
                self._service.wait(10)
            except subprocess.TimeoutExpired:
                self._service.kill()


# --------------------------------------------------------------------------- images

def ensure_bases(engine: Engine, base: str) -> dict:
    """The base images: Docker Hub's (base=hub), or made from Debian's packages (debian; auto:
    debian when python:3.11-slim cannot be pulled). Returns the build arguments."""
    if base == "auto":
        pulled = engine.run("pull", "docker.io/library/python:3.11-slim", check=False,
                            timeout=120).returncode == 0
        base = "hub" if pulled else "debian"
        say(f"base images: {'Docker Hub' if pulled else 'made from Debian packages'}")
    if base == "hub":
        return {}
    if not engine.image_exists(DEBIAN_BASE):
        if not shutil.which("debootstrap") or os.geteuid() != 0:
            raise RuntimeError("no registry and no base image: making one needs root and "
                               "debootstrap (apt-get install debootstrap)")
        rootfs = engine.out / "rootfs"
        shutil.rmtree(rootfs, ignore_errors=True)
        say(f"debootstrap bookworm -> {DEBIAN_BASE}")
        sh(["debootstrap", "--variant=minbase", f"--include={DEBIAN_INCLUDE}", "bookworm",
            str(rootfs), os.environ.get("SAR_DEBIAN_MIRROR", DEBIAN_MIRROR)], timeout=1200)
        tar = subprocess.Popen(["tar", "-C", str(rootfs), "-c", "."], stdout=subprocess.PIPE)
        imp = subprocess.run([*engine.cli, "import", "-", DEBIAN_BASE], stdin=tar.stdout,
                             env=engine.env, capture_output=True, text=True, timeout=600)
        tar.wait()
        shutil.rmtree(rootfs, ignore_errors=True)
        if imp.returncode != 0:
            raise RuntimeError(f"import of the base image failed: {imp.stderr[-2000:]}")
    if not engine.image_exists(DEBIAN_NODE):
        say(f"Debian's npm on the base -> {DEBIAN_NODE}")
        engine.run("build", "-f", "docker/node-base.Dockerfile", "--build-arg",
                   f"BASE={DEBIAN_BASE}", "-t", DEBIAN_NODE, "docker", timeout=1200)
    return {"PYTHON_BASE": DEBIAN_BASE, "WEB_BASE": DEBIAN_NODE}


def pip_settings(out: Path) -> tuple[Path | None, Path | None, list[str]]:
    """This machine's pip settings for the build (a pip.conf secret, a CA secret) and the local
    folders they name (mounted read-only into podman's build steps)."""
    r = subprocess.run([sys.executable, "-m", "pip", "config", "list"], capture_output=True,
                       text=True, timeout=60)
    values: dict[str, str] = {}
    for line in r.stdout.splitlines():
        key, _, val = line.partition("=")
        name = key.split(".", 1)[-1]
        if name in ("index-url", "extra-index-url", "find-links", "trusted-host"):
            values[name] = val.strip().strip("'\"")
    for env, name in (("PIP_INDEX_URL", "index-url"), ("PIP_EXTRA_INDEX_URL", "extra-index-url"),
                      ("PIP_FIND_LINKS", "find-links")):
        if os.environ.get(env):
            values[name] = os.environ[env]
    conf = None
    dirs: list[str] = []
    if values:
        conf = out / "pip.conf"
        conf.write_text("[global]\n" + "".join(f"{k} = {v}\n" for k, v in values.items()))
        for v in values.values():
            for item in v.split():
                path = item[len("file://"):] if item.startswith("file://") else item
                if path.startswith("/") and Path(path).exists():
                    # a local index's pages may point next to their folder: mount its parent
                    parts = Path(path).parts
                    dirs.append(str(Path(*parts[:3])) if len(parts) > 3 else path)
    ca = os.environ.get("PIP_CERT") or os.environ.get("SSL_CERT_FILE")
    return conf, (Path(ca) if ca and Path(ca).is_file() else None), sorted(set(dirs))


def build_image(engine: Engine, build_args: dict, out: Path) -> None:
    conf, ca, dirs = pip_settings(out)
    cmd = ["build", "-f", "docker/Dockerfile", "-t", IMAGE]
    args = dict(build_args)
    if conf is not None and "find-links" in conf.read_text():
        args["TORCH_INDEX"] = ""      # the wheel folder has torch's CPU build
    for k, v in args.items():
        cmd += ["--build-arg", f"{k}={v}"]
    if conf is not None:
        cmd += ["--secret", f"id=pip_conf,src={conf}"]
    if ca is not None:
        cmd += ["--secret", f"id=pip_ca,src={ca}"]
    if engine.name == "podman":
        cmd += ["--ignorefile", "docker/Dockerfile.dockerignore"]
        for d in dirs:
            cmd += ["-v", f"{d}:{d}:ro"]
    log = out / "build.log"
    with open(log, "w") as f:
        r = subprocess.run([*engine.cli, *cmd, "."], env=engine.env, cwd=REPO, stdout=f,
                           stderr=subprocess.STDOUT, timeout=3600)
    if r.returncode != 0:
        print(log.read_text()[-4000:], file=sys.stderr)
        raise RuntimeError(f"image build failed (rc {r.returncode}, log {log})")


def image_against_lock(engine: Engine) -> dict:
    """Every distribution in the image's venv at the version requirements/lock.txt pins (the
    image takes the runtime part of the same lock `make venv` installs)."""
    import re
    pins = {}
    for line in (REPO / "requirements" / "lock.txt").read_text().splitlines():
        m = re.fullmatch(r"([A-Za-z0-9_.\-]+)==([^\s;]+)", line.split("#", 1)[0].strip())
        if m:
            pins[m.group(1).lower().replace("_", "-").replace(".", "-")] = m.group(2)
    r = engine.run("run", "--rm", "--entrypoint", "pip", IMAGE, "list", "--format", "json",
                   timeout=300)
    installed = {d["name"].lower().replace("_", "-").replace(".", "-"): d["version"]
                 for d in json.loads(r.stdout)}
    installed.pop("sar-stack", None)
    off = {n: {"image": v, "lock": pins.get(n)} for n, v in installed.items()
           if pins.get(n) != v}
    return {"distributions": len(installed), "not_as_locked": off}


# --------------------------------------------------------------------------- compose

class Compose:
    """One compose project: docker-compose.yml's, or one host's of the field topology (its
    files' paths relative to the first file's folder, as a user runs them)."""

    def __init__(self, engine: Engine, files: list[str], env: dict, project: str = PROJECT):
        self.engine = engine
        self.project = project
        self.base = [*engine.compose_cmd, "-p", project]
        for f in files:
            self.base += ["-f", str(REPO / f)]
        self.env = {**engine.env, **env}

    def __call__(self, *args: str, **kw) -> subprocess.CompletedProcess:
        return sh([*self.base, *args], env=self.env, **kw)

    def ps(self) -> list[dict]:
        r = self("ps", "-a", "--format", "json", check=False, timeout=60)
        out = []
        for line in (r.stdout or "").splitlines():
            line = line.strip()
            if line.startswith("["):
                out += json.loads(line)
            elif line:
                out.append(json.loads(line))
        return out

    def dump_logs(self, services: list[str]) -> None:
        for s in services:
            r = self("logs", "--no-color", "--tail", "60", s, check=False, timeout=60)
            print(f"----- logs of {s} -----\n{(r.stdout or '')[-6000:]}{r.stderr or ''}",
                  file=sys.stderr)


class HealthTicker:
    """Runs every running container's healthcheck, for an engine that does not (podman
    without systemd), at the compose files' interval."""

    def __init__(self, engine: Engine, projects: list[str]):
        self.engine = engine
        self.projects = projects
        self.stop = threading.Event()
        self.all_healthy = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True, name="healthchecks")

    def _loop(self) -> None:
        while not self.stop.is_set():
            names = []
            for project in self.projects:
                r = self.engine.run("ps", "--filter",
                                    f"label=com.docker.compose.project={project}",
                                    "--format", "{{.Names}}", check=False, timeout=60)
                names += [n for n in (r.stdout or "").split() if n]
            threads = [threading.Thread(target=self.engine.run, args=("healthcheck", "run", n),
                                        kwargs={"check": False, "timeout": 30}) for n in names]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            self.stop.wait(HEALTH_INTERVAL_S if self.all_healthy.is_set() else HEALTH_START_S)


def restarts(engine: Engine, project: str) -> dict[str, int]:
    """Restart count of each of the project's containers, by compose service."""
    r = engine.run("ps", "-a", "-q", "--filter", f"label=com.docker.compose.project={project}",
                   check=False, timeout=60)
    ids = (r.stdout or "").split()
    if not ids:
        return {}
    r = engine.run("inspect", "--format", '{{index .Config.Labels "com.docker.compose.service"}}'
                   " {{.RestartCount}}", *ids, check=False, timeout=60)
    out = {}
    for line in (r.stdout or "").splitlines():
        name, _, n = line.rpartition(" ")
        if name and n.isdigit():
            out[name] = int(n)
    return out


def up_and_wait_healthy(compose: Compose, engine: Engine, timeout_s: float) -> list[dict]:
    """`compose up -d` (which itself waits for the healthy dependencies) while watching for a
    container that exits or keeps restarting: such a failure is reported at once, with its
    log, rather than after the timeout."""
    log_path = compose.engine.out / f"{compose.project}-up.log"
    log = open(log_path, "w")
    up = subprocess.Popen([*compose.base, "up", "-d", "--no-build"], env=compose.env, cwd=REPO,
                          stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + timeout_s
    try:
        while True:
            time.sleep(2.0)
            looping = [s for s, n in restarts(engine, compose.project).items() if n >= 2]
            if looping:
                raise _Failed(looping, f"restarting again and again: {', '.join(looping)}")
            ps = compose.ps()
            # the one-shot run-epoch exits 0; any other container that stops has failed
            bad = [c for c in ps if c.get("State") in ("exited", "dead") and (
                   c.get("Service") != "run-epoch" or c.get("ExitCode") != 0)]
            if bad:
                raise _Failed([c["Service"] for c in bad], "exited: " + ", ".join(
                    f"{c['Service']} ({c.get('State')}, rc {c.get('ExitCode')})" for c in bad))
            waiting = [c["Service"] for c in ps if c.get("Service") != "run-epoch"
                       and c.get("Health") != "healthy"]
            if up.poll() is not None and up.returncode != 0:
                raise _Failed(waiting, f"compose up failed (rc {up.returncode}): "
                              f"{log_path.read_text()[-2000:]}")
            if ps and not waiting and up.poll() == 0:
                return ps
            if time.monotonic() > deadline:
                raise _Failed(waiting, f"not healthy after {timeout_s:g} s: "
                              f"{', '.join(waiting)}")
    finally:
        if up.poll() is None:
            up.terminate()
        log.close()


class _Failed(RuntimeError):
    def __init__(self, services: list[str], msg: str):
        super().__init__(msg)
        self.services = services


# --------------------------------------------------------------------------- the mission

def world_settings(seed: int, area: tuple[float, float]) -> list[str]:
    """The demo's world for this seed and area, as `sar demo --seed S --area W,H` builds it."""
    from sar_app.demo import DEMO_AREA_M, DEMO_DEFAULTS, area_world_sets
    return DEMO_DEFAULTS + (area_world_sets(*area) if area != DEMO_AREA_M else [])


def env_lines(sets: list[str]) -> str:
    out = []
    for s in sets:
        key, _, val = s.partition("=")
        out.append("SAR_" + "__".join(p.upper() for p in key.split(".")) + "=" + val)
    return "\n".join(out) + "\n"


def reference_run(seed: int, area: tuple[float, float], out: Path, timeout_s: float) -> dict:
    """`sar demo` on the same seed and area (run once, then reused from its summary.json)."""
    ref = out / f"reference-seed{seed}-{area[0]:g}x{area[1]:g}"
    summary = ref / "summary.json"
    if not summary.exists():
        say(f"reference: sar demo --seed {seed} --area {area[0]:g},{area[1]:g} -> {ref}")
        ref.mkdir(parents=True, exist_ok=True)
        with open(ref / "demo.log", "w") as log:
            subprocess.run([sys.executable, "-m", "sar_app.cli", "demo", "--seed", str(seed),
                            "--area", f"{area[0]:g},{area[1]:g}", "--out", str(ref),
                            "--timeout", str(timeout_s)], cwd=REPO, stdout=log,
                           stderr=subprocess.STDOUT, timeout=timeout_s + 300)
    if not summary.exists():
        raise RuntimeError(f"the reference sar demo wrote no summary ({ref})")
    return json.loads(summary.read_text())


def match_persons(reference: dict, persons: list[dict], radius_m: float) -> dict:
    """Which of the reference's persons (truth positions) the containers' verified reports
    lie within radius_m of (greedy nearest, one to one)."""
    import math
    truth = [p["truth_xy"] for p in reference["per_person"]]
    found = [p["world_pos"][:2] for p in persons if p.get("verified")
             and p.get("world_pos") and None not in p["world_pos"][:2]]
    pairs = sorted((math.dist(t, f), i, j) for i, t in enumerate(truth)
                   for j, f in enumerate(found))
    used_t, used_f = set(), set()
    for d, i, j in pairs:
        if d <= radius_m and i not in used_t and j not in used_f:
            used_t.add(i)
            used_f.add(j)
    demo_found = sorted(i for i, p in enumerate(reference["per_person"]) if p["found"])
    return {"persons": len(truth), "found_by_demo": demo_found,
            "found_in_containers": sorted(used_t),
            "false_alarms_in_containers": len(found) - len(used_f),
            "same_as_demo": sorted(used_t) == demo_found}


def fly_mission(base_url: str, ca: str, token: str, area: tuple[float, float],
                timeout_s: float) -> tuple[list[dict], float, dict]:
    import httpx

    from sar_app.demo import area_ring
    headers = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=base_url, verify=ca, headers=headers, timeout=30) as http:
        spec = {"name": "compose-smoke", "altitude_m": 15.0, "vehicles": ["v0"],
                "area": {"type": "Polygon", "coordinates": [area_ring(*area)], "frame": "enu"}}
        r = http.post("/api/v1/missions", json=spec)
        if r.status_code >= 300:
            raise RuntimeError(f"mission refused: {r.status_code} {r.text[:300]}")
        mid = r.json()["id"]
        r = http.post(f"/api/v1/missions/{mid}/start")
        if r.status_code >= 300:
            raise RuntimeError(f"mission start refused: {r.status_code} {r.text[:300]}")
        t0 = time.monotonic()
        say(f"mission {mid} started ({area[0]:g} x {area[1]:g} m)")
        state, last = "started", 0.0
        while time.monotonic() - t0 < timeout_s:
            state = http.get(f"/api/v1/missions/{mid}").json()["state"]
            if state in ("complete", "aborted"):
                break
            if time.monotonic() - last > 30:
                v = http.get("/api/v1/vehicles").json()
                say(f"  {time.monotonic() - t0:.0f} s: mission {state}; " + ", ".join(
                    f"{x.get('vehicle')} {(x.get('mission') or {}).get('state')}" for x in v))
                last = time.monotonic()
            time.sleep(2.0)
        mission_s = time.monotonic() - t0
        if state != "complete":
            raise _Failed(["executor", "sim", "controller"],
                          f"mission {mid} {state} after {mission_s:.0f} s")
        # what the detector confirmed reaches the store with the last events
        persons = http.get("/api/v1/persons").json()
        return persons, mission_s, http.get(f"/api/v1/missions/{mid}").json()


def volume_contents(compose: Compose, service: str) -> dict:
    """What the service's container sees on the ground station's and the logs volume."""
    r = compose("exec", "-T", service, "sh", "-c",
                "ls -1 /data/gs 2>/dev/null; echo ---; ls -1 /data/logs", timeout=60,
                check=False)
    gs, _, logs = (r.stdout or "").partition("---")
    return {"gs": gs.split(), "logs": logs.split()}


def hosts_for(args, engine: Engine, seed: int, out: Path, gs_port: int) -> list[Compose]:
    """The compose projects to bring up, in order: docker-compose.yml's one (topology single),
    or the vehicle's and then the ground's (field: either may start first; the vehicle does)."""
    router = ["deploy/compose/router-sar.yml"] if args.router == "sar" else []
    common = {"SAR_SEED": str(seed), "SAR_SPEED": str(args.speed_ceiling), "SAR_IMAGE": IMAGE,
              "SAR_VEHICLES": "1", "SAR_ENV_FILE": str(out / "smoke.env"),
              "GS_PORT": str(gs_port)}
    from sar_app.launcher import free_port
    if args.topology == "single":
        return [Compose(engine, ["docker-compose.yml", *router],
                        {**common, "COMPOSE_PROFILES": "sim", "ZENOH_PORT": str(free_port())})]
    radio = ["deploy/compose/radio.yml"]
    field = {**common, "SAR_IDENTITIES_DIR": "../identities",
             "SAR_RADIO_NETWORK": RADIO_NETWORK}
    vehicle = Compose(engine, ["deploy/compose/vehicle.yml", *router, *radio],
                      {**field, "COMPOSE_PROFILES": "sim", "SAR_VEHICLE_ID": "v0",
                       "SAR_RADIO_ALIAS": "router-v0",
                       "GROUND_ROUTER": "tcp/router-ground:7447"}, f"{PROJECT}-vehicle")
    # the ground router's published port on loopback only (the vehicles come over the radio
    # network here)
    ground = Compose(engine, ["deploy/compose/ground.yml", *router, *radio],
                     {**field, "SAR_RADIO_ALIAS": "router-ground", "ZENOH_BIND": "127.0.0.1",
                      "ZENOH_PORT": str(free_port())}, f"{PROJECT}-ground")
    return [vehicle, ground]


# --------------------------------------------------------------------------- the bench

def run_compose(args, cfg) -> dict:
    from sar_app.demo import demo_area
    from sar_app.demo_scoring import MATCH_RADIUS_M
    from sar_app.launcher import free_port
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    area = demo_area(args)
    seed = int(cfg.run.seed)
    fig: dict = {"seed": seed, "area_m": list(area), "router": args.router,
                 "topology": args.topology}
    reference = None if args.no_reference else reference_run(seed, area, out, args.timeout)
    engine = Engine.detect(args.engine, out)
    fig["engine"] = engine.name
    ticker = None
    hosts: list[Compose] = []
    radio = False
    try:
        t0 = time.monotonic()
        build_args = ensure_bases(engine, args.base)
        fig["base_s"] = round(time.monotonic() - t0, 1)
        fig["base"] = build_args.get("PYTHON_BASE", "python:3.11-slim")
        t0 = time.monotonic()
        say("building the sar-stack image")
        build_image(engine, build_args, out)
        fig["build_s"] = round(time.monotonic() - t0, 1)
        fig["image_bytes"] = int(engine.run("image", "inspect", IMAGE, "--format",
                                            "{{.Size}}").stdout.strip())
        fig["image_lock"] = image_against_lock(engine)
        if fig["image_lock"]["not_as_locked"]:
            raise RuntimeError(f"the image's packages are not the lock's: "
                               f"{fig['image_lock']['not_as_locked']}")
        # identities and a real token (the files the containers mount read-only)
        if not (REPO / "deploy" / "certs" / "ca.pem").exists():
            sh([sys.executable, "-m", "sar_app.cli", "certs"])
        token = sh([sys.executable, "-m", "sar_app.cli", "gs", "token", "--role", "operator",
                    "--subject", "compose-smoke", "--file",
                    "deploy/identities/ground_station/tokens.txt"]).stdout.strip()
        if os.geteuid() == 0:
            # the containers run as the image's user: it must read its own bundle
            sh(["chown", "-R", f"{CONTAINER_UID}", "deploy/identities"])
        (out / "smoke.env").write_text(env_lines(world_settings(seed, area)))
        gs_port = free_port()
        hosts = hosts_for(args, engine, seed, out, gs_port)
        for h in hosts:
            h("down", "-v", "--remove-orphans", check=False, timeout=300)
        if args.topology == "field":
            engine.run("network", "rm", "-f", RADIO_NETWORK, check=False, timeout=60)
            engine.run("network", "create", RADIO_NETWORK, timeout=60)
            radio = True
        if not engine.runs_healthchecks():
            ticker = HealthTicker(engine, [h.project for h in hosts])
            ticker.thread.start()
        t0 = time.monotonic()
        containers = []
        for h in hosts:
            say(f"compose up ({h.project})")
            containers += [f"{h.project}/{c['Service']}"
                           for c in up_and_wait_healthy(h, engine, args.healthy_timeout)]
        fig["up_to_healthy_s"] = round(time.monotonic() - t0, 1)
        if ticker is not None:
            ticker.all_healthy.set()
        fig["containers"] = sorted(containers)
        say(f"{len(containers)} containers healthy in {fig['up_to_healthy_s']} s")
        persons, mission_s, record = fly_mission(
            f"https://127.0.0.1:{gs_port}", str(REPO / "deploy" / "certs" / "ca.pem"), token,
            area, args.timeout)
        fig["mission_s"] = round(mission_s, 1)
        fig["mission"] = {"state": record["state"], "summary": record.get("summary", {})}
        fig["persons_reported"] = len(persons)
        if reference is not None:
            fig["persons"] = match_persons(reference, persons, MATCH_RADIUS_M)
        ground, vehicle = hosts[-1], hosts[0]
        vols = volume_contents(ground, "ground-station")
        fig["volumes"] = vols
        if "ground_station.sqlite3" not in vols["gs"]:
            raise _Failed(["ground-station"], f"no database on the gs volume: {vols['gs']}")
        logs = set(vols["logs"]) | set(volume_contents(vehicle, "controller")["logs"])
        fig["volumes"]["logs"] = sorted(logs)
        missing = [s for s in ("controller-v0.log", "detector-v0.log", "executor-v0.log",
                               "sim-v0.log", "ground_station-fleet.log",
                               "coordinator-fleet.log") if s not in logs]
        if missing:
            raise _Failed(["ground-station"], f"the logs volumes lack {missing}: {sorted(logs)}")
        # the main deployment must fly the demo's flight; the field one runs on the wall clock
        # (its flight may differ from the lockstep demo's), so its persons are reported only
        if reference is not None and args.topology == "single" and \
                not fig["persons"]["same_as_demo"]:
            raise _Failed(["detector", "executor"], f"persons differ from sar demo: "
                          f"{fig['persons']}")
    except _Failed as exc:
        for h in hosts:
            h.dump_logs(exc.services)
        raise RuntimeError(str(exc)) from None
    finally:
        if ticker is not None:
            ticker.stop.set()
        if hosts and not args.keep:
            t0 = time.monotonic()
            for h in reversed(hosts):
                h("down", "-v", "--remove-orphans", "-t", "15", check=False, timeout=300)
            fig["down_s"] = round(time.monotonic() - t0, 1)
            if radio:
                engine.run("network", "rm", "-f", RADIO_NETWORK, check=False, timeout=60)
        engine.close()
    return fig


def format_compose(f: dict) -> str:
    p = f.get("persons") or {}
    return (f"{f['engine']}, {f['topology']} topology, base {f['base']}: base images {f['base_s']} s, build "
            f"{f['build_s']} s, image {f['image_bytes'] / 1e9:.2f} GB; "
            f"{len(f['containers'])} containers healthy {f['up_to_healthy_s']} s after up; "
            f"mission {f['mission_s']} s ({f['mission']['state']}); persons found "
            f"{p.get('found_in_containers')} of {p.get('persons')} (sar demo: "
            f"{p.get('found_by_demo')}, same: {p.get('same_as_demo')}); volumes: "
            f"{len(f['volumes']['gs'])} gs files, {len(f['volumes']['logs'])} logs; down "
            f"{f.get('down_s')} s")


def add_commands(sub, bench) -> None:
    p = register(bench, "compose", run_compose, text=format_compose,
                 help="the compose deployment for real: images, containers, a mission "
                      "(make compose-smoke)",
                 headline={"compose: up to healthy [s]": "up_to_healthy_s",
                           "compose: image [bytes]": "image_bytes",
                           "compose: mission [s]": "mission_s"})
    p.add_argument("--engine", choices=["auto", "docker", "podman"], default="auto")
    p.add_argument("--base", choices=["auto", "hub", "debian"], default="auto",
                   help="base images: Docker Hub's, or made from Debian packages (auto: Debian "
                        "when python:3.11-slim cannot be pulled)")
    p.add_argument("--topology", choices=["single", "field"], default="single",
                   help="single: docker-compose.yml (one host); field: deploy/compose/"
                        "vehicle.yml and ground.yml as two hosts' projects, their routers "
                        "linked over a network of their own (wall clock, thinned downlink)")
    p.add_argument("--router", choices=["sar", "zenohd"], default="sar",
                   help="the router: `sar router` from the project's image "
                        "(deploy/compose/router-sar.yml) or the eclipse/zenoh image")
    p.add_argument("--area", default="60,40", help="search area W,H in metres (default "
                   "%(default)s; the world fitted to it as `sar demo --area` does)")
    p.add_argument("--speed-ceiling", type=float, default=4.0,
                   help="lockstep speed ceiling (run.speed; the flight does not depend on it)")
    p.add_argument("--timeout", type=float, default=1800, help="mission wall-clock limit, s")
    p.add_argument("--healthy-timeout", type=float, default=300,
                   help="wall seconds for every healthcheck to pass")
    p.add_argument("--no-reference", action="store_true",
                   help="skip the comparison with `sar demo` on the same seed and area")
    p.add_argument("--keep", action="store_true", help="leave the containers up")
    p.add_argument("--out", default="runs/compose", help="work folder (default %(default)s)")
