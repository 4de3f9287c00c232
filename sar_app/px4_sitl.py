"""A real PX4 beside the stack: build PX4's SIH SITL from a PX4 source tree, and run it.

PX4 is built with its own build system from its own source (the user's tree, `PX4_DIR`); nothing
of PX4 ships here. SIH ("simulation in hardware") is PX4's built-in rigid-body quadrotor model,
so no Gazebo is needed: `PX4_SIM_MODEL=sihsim_quadx PX4_SIMULATOR=sihsim`.

    sar px4 build [--px4-dir DIR]     board edits + cmake + ninja (docs/PX4_SITL.md)
    sar px4 sitl  [--px4-dir DIR] [--speed X] [--fresh]

Ports of instance 0 (PX4's rcS for SITL): the offboard / API link listens on 14580 and sends to
127.0.0.1:14540 (the gateway's `udpin:0.0.0.0:14540`); the GCS link listens on 18570 and sends
to 14550 (QGroundControl's default).
"""
from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

BUILD_DIR = "build/px4_sitl_default"
BOARD_FILE = "boards/px4/sitl/default.px4board"
# Modules switched off: gyro_fft needs CMSIS tables (large files a partial checkout often lacks)
# and neither it nor the ROS 2 (uXRCE-DDS) client is used by SIH.
BOARD_OFF = ("CONFIG_MODULES_GYRO_FFT", "CONFIG_MODULES_UXRCE_DDS_CLIENT")
# PX4's own Python build requirements (Tools/setup/requirements.txt, the part a SITL build needs);
# empy must be 3.x (PX4's templates do not run on empy 4)
BUILD_PYTHON_PACKAGES = ("empy==3.3.4", "jinja2", "pyyaml", "kconfiglib", "pyros-genmsg",
                         "packaging", "jsonschema", "future", "lxml", "numpy", "toml")
SUBMODULES = ("src/modules/mavlink/mavlink", "src/drivers/gps/devices",
              "src/lib/events/libevents", "src/lib/heatshrink/heatshrink")
OFFBOARD_CONNECTION = "udpin:0.0.0.0:14540"
READY_TEXT = "Ready for takeoff"


class Px4NotFound(RuntimeError):
    pass


def px4_dir(given: str | None = None) -> Path:
    """The PX4 source tree: --px4-dir, else $PX4_DIR."""
    d = given or os.environ.get("PX4_DIR")
    if not d:
        raise Px4NotFound("no PX4 tree: set PX4_DIR (or --px4-dir) to a PX4-Autopilot checkout "
                          "(docs/PX4_SITL.md)")
    p = Path(d).expanduser().resolve()
    if not (p / BOARD_FILE).is_file():
        raise Px4NotFound(f"{p} is not a PX4-Autopilot tree (no {BOARD_FILE})")
    return p


def binary(tree: Path) -> Path:
    return tree / BUILD_DIR / "bin" / "px4"


def find_binary(given: str | None = None) -> Path:
    """The built SITL binary, or Px4NotFound saying what is missing (tests skip on it)."""
    tree = px4_dir(given)
    b = binary(tree)
    if not b.is_file():
        raise Px4NotFound(f"{tree} has no SITL build ({b} missing): run `sar px4 build`")
    return b


# ------------------------------------------------------------------------------------ build
def board_edits(text: str) -> str:
    """The board config with BOARD_OFF switched off (idempotent)."""
    for key in BOARD_OFF:
        text = re.sub(rf"^{key}=y$", f"{key}=n", text, flags=re.M)
    return text


def missing_submodules(tree: Path) -> list[str]:
    return [s for s in SUBMODULES if not (tree / s).is_dir() or not any((tree / s).iterdir())]


def build(tree: Path, jobs: int = 2, say=print) -> Path:
    """Board edits, a Python venv with PX4's build requirements (tree/build/sar-venv), cmake and
    ninja. Returns the binary."""
    for tool in ("cmake", "ninja", "g++"):
        if shutil.which(tool) is None:
            raise RuntimeError(f"{tool} not found (Debian: apt-get install cmake ninja-build g++)")
    missing = missing_submodules(tree)
    if missing:
        raise RuntimeError("PX4 submodules not checked out: " + ", ".join(missing)
                           + " (git submodule update --init " + " ".join(missing) + ")")
    board = tree / BOARD_FILE
    text = board.read_text()
    edited = board_edits(text)
    if edited != text:
        board.write_text(edited)
        say(f"{BOARD_FILE}: " + ", ".join(f"{k}=n" for k in BOARD_OFF))
    venv = tree / "build" / "sar-venv"
    py = venv / "bin" / "python"
    if not py.exists():
        say(f"python venv for PX4's build: {venv}")
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        subprocess.run([str(py), "-m", "pip", "install", "-q", *BUILD_PYTHON_PACKAGES],
                       check=True)
    env = {**os.environ, "PATH": f"{venv / 'bin'}:{os.environ.get('PATH', '')}"}
    out = tree / BUILD_DIR
    t0 = time.monotonic()
    subprocess.run(["cmake", "-S", str(tree), "-B", str(out), "-G", "Ninja",
                    "-DCONFIG=px4_sitl_default", f"-DPYTHON_EXECUTABLE={py}"],
                   check=True, env=env)
    subprocess.run(["ninja", "-C", str(out), f"-j{jobs}"], check=True, env=env)
    say(f"built {binary(tree)} in {time.monotonic() - t0:.0f} s")
    return binary(tree)


# ------------------------------------------------------------------------------------ run
class Px4Sitl:
    """One PX4 SIH SITL process (instance 0), started fresh (default parameters) or not.

    with Px4Sitl(find_binary(), speed=1.0, log_path=...) as px4:
        ...  # fly it through mavlink_gateway.connection = OFFBOARD_CONNECTION
    """

    def __init__(self, px4_binary: Path, speed: float = 1.0, fresh: bool = True,
                 log_path: Path | None = None, model: str = "sihsim_quadx"):
        self.binary = Path(px4_binary)
        self.rootfs = self.binary.parent.parent / "rootfs"
        self.speed, self.fresh, self.model = speed, fresh, model
        self.log_path = log_path or (self.rootfs / "sar-px4.log")
        self.proc: subprocess.Popen | None = None
        self._lines: list[str] = []
        self._lock = threading.Lock()

    def start(self, ready_timeout_s: float = 60.0) -> "Px4Sitl":
        self.rootfs.mkdir(parents=True, exist_ok=True)
        if self.fresh:   # PX4 keeps changed parameters here: a fresh start is default PX4
            for f in self.rootfs.glob("parameters*.bson"):
                f.unlink()
            shutil.rmtree(self.rootfs / "dataman", ignore_errors=True)
        env = {**os.environ, "PX4_SIM_MODEL": self.model, "PX4_SIMULATOR": "sihsim",
               "PX4_SIM_SPEED_FACTOR": f"{self.speed:g}"}
        self.proc = subprocess.Popen([str(self.binary), "-d"], cwd=self.rootfs, env=env,
                                     stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True,
                                     start_new_session=True)
        threading.Thread(target=self._pump, daemon=True).start()
        deadline = time.monotonic() + ready_timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"PX4 exited ({self.proc.returncode}): {self.tail()}")
            if self.has(READY_TEXT):
                return self
            time.sleep(0.2)
        self.stop()
        raise RuntimeError(f"PX4 not ready within {ready_timeout_s:g} s: {self.tail()}")

    def _pump(self) -> None:
        with open(self.log_path, "w") as log:
            for line in self.proc.stdout:
                log.write(line)
                log.flush()
                with self._lock:
                    self._lines.append(line.rstrip())

    def has(self, text: str) -> bool:
        with self._lock:
            return any(text in ln for ln in self._lines)

    def tail(self, n: int = 15) -> str:
        with self._lock:
            return "\n".join(self._lines[-n:])

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(5)

    def __enter__(self) -> "Px4Sitl":
        return self.start() if self.proc is None else self

    def __exit__(self, *exc) -> None:
        self.stop()


# ------------------------------------------------------------------------------------ mission
def fly_mission(px4_binary: Path, work: Path, area_m: tuple[float, float] = (40.0, 30.0),
                timeout_s: float = 600.0, say=print) -> dict:
    """A full mission against PX4 SITL, as a user runs it: PX4 fresh, `sar up --autopilot` (the
    sim renders the camera from PX4's state), the mission created and started through the
    ground station's API, watched until the stored mission is complete. Returns what happened:
    states seen, events, the time from reaching home to disarmed, 'controller silent' count."""
    import httpx

    from sar_app.launcher import REPO, free_port

    work.mkdir(parents=True, exist_ok=True)
    gs_port, ep = free_port(), f"tcp/127.0.0.1:{free_port()}"
    out: dict = {"complete": False, "states": [], "events": []}
    with Px4Sitl(px4_binary, log_path=work / "px4.log") as px4:
        sets = [f"ground_station.port={gs_port}", f'bus.connect=["{ep}"]',
                f'bus.router_listen=["{ep}"]', f'ground_station.db_path="{work / "gs.sqlite3"}"',
                f'run.log_dir="{work / "logs"}"',
                # the controller's nominal model (mass, limits, drag) is SIH's quadrotor
                'sim.airframe="px4_sih_quadx"']
        cmd = [sys.executable, "-m", "sar_app.cli", "up", "--speed", "1",
               "--autopilot", OFFBOARD_CONNECTION] + [a for s in sets for a in ("--set", s)]
        up = subprocess.Popen(cmd, cwd=REPO, stdout=open(work / "sar-up.log", "w"),
                              stderr=subprocess.STDOUT, start_new_session=True)
        t0 = time.monotonic()
        base, h = f"http://127.0.0.1:{gs_port}/api/v1", {"Authorization": "Bearer dev-operator"}
        try:
            with httpx.Client(base_url=base, headers=h, timeout=10) as c:
                while time.monotonic() - t0 < 120:
                    try:
                        if c.get("/health").status_code == 200:
                            break
                    except httpx.HTTPError:
                        pass
                    time.sleep(0.5)
                w, d = area_m
                area = {"type": "Polygon", "frame": "enu",
                        "coordinates": [[[0, 0], [w, 0], [w, d], [0, d], [0, 0]]]}
                r = c.post("/missions", json={"name": "px4-sitl", "area": area,
                                              "altitude_m": 15.0})
                r.raise_for_status()
                mid = r.json()["id"]
                c.post(f"/missions/{mid}/start").raise_for_status()
                say(f"mission {mid} started on PX4 SITL ({w:g} x {d:g} m at 15 m)")
                while time.monotonic() - t0 < timeout_s:
                    time.sleep(1.0)
                    try:
                        vs = c.get("/vehicles").json()
                        state = c.get(f"/missions/{mid}").json()["state"]
                    except httpx.HTTPError:
                        continue
                    for v in vs:
                        s = (v.get("mission") or {}).get("state")
                        if s and (not out["states"] or out["states"][-1] != s):
                            out["states"].append(s)
                            say(f"  {time.monotonic() - t0:5.0f} s  {v['vehicle']} {s}")
                        out["armed"] = (v.get("telemetry") or {}).get("armed")
                    if state == "complete":
                        out["complete"] = True
                        break
                out["wall_s"] = round(time.monotonic() - t0, 1)
                out["events"] = [(e["stamp"], e["level"], e["text"]) for e in
                                 reversed(c.get("/events", params={"limit": 1000}).json())]
        finally:
            os.killpg(up.pid, signal.SIGINT)
            try:
                up.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(up.pid, signal.SIGKILL)
        out["px4_disarmed"] = px4.has("Disarmed by")   # by landing, or by command
    texts = [e[2] for e in out["events"]]
    home = next((e[0] for e in out["events"] if "-> LAND (home reached)" in e[2]), None)
    down = next((e[0] for e in out["events"] if "landed and disarmed" in e[2]), None)
    out["home_to_disarmed_s"] = round(down - home, 1) if home is not None and down else None
    up_at = next((e[0] for e in out["events"] if "-> TAKEOFF" in e[2]), None)
    out["flight_s"] = round(down - up_at, 1) if up_at is not None and down else None
    out["controller_silent"] = sum("controller silent" in t for t in texts)
    out["persons_found"] = sum(" found by " in t for t in texts)
    return out
