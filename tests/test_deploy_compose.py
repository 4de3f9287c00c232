"""docker-compose.yml without a Docker engine: validated by the static Docker Compose v2 binary
that PyPI's compose-go ships (called directly: its Python wrapper always exits 0), and kept in
step with sar_app/launcher.py SERVICES (names, modules, vehicles) and the one config."""
from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
from pathlib import Path

import pytest

from conftest import REPO
from services.common import topics as tp
from sar_app.config import load_config
from sar_app.launcher import SERVICES
from services.common.security import PROFILES

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)

INFRA = {"zenoh", "run-epoch"}  # compose services that are not launcher services
PROFILE_SETS = {"default": None, "sim": "sim", "px4": "px4", "fleet": "sim,fleet"}
# a real autopilot runs in wall time (docker-compose.yml's header, docs/DEPLOYMENT.md)
PROFILE_ENV = {"px4": {"SAR_CLOCK": "wall"}}


def compose_binary() -> Path:
    spec = importlib.util.find_spec("compose")
    assert spec and spec.submodule_search_locations, "compose-go is not installed (dev deps)"
    path = Path(list(spec.submodule_search_locations)[0]) / "docker-compose"
    assert path.is_file() and os.access(path, os.X_OK), path
    return path


def compose(*args: str, profiles: str | None = None, **env_over) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("COMPOSE_", "SAR_", "DOCKER_", "GS_", "PX4_", "ZENOH_"))}
    if profiles is not None:
        env["COMPOSE_PROFILES"] = profiles
    env.update(env_over)
    return subprocess.run([str(compose_binary()), "--project-directory", str(REPO),
                           "-f", str(REPO / "docker-compose.yml"), *args],
                          capture_output=True, text=True, env=env, timeout=60)


def model(profiles: str | None = None, **env) -> dict:
    r = compose("config", "--format", "json", profiles=profiles, **env)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.mark.parametrize("name", list(PROFILE_SETS))
def test_compose_config_is_valid(name):
    r = compose("config", "-q", profiles=PROFILE_SETS[name])
    assert r.returncode == 0, r.stderr


def test_compose_binary_rejects_a_broken_file(tmp_path):
    """The validation can fail: a reference to an undefined service is an error."""
    bad = tmp_path / "docker-compose.yml"
    bad.write_text("services:\n  a:\n    image: x\n    depends_on: [nope]\n")
    r = subprocess.run([str(compose_binary()), "-f", str(bad), "config", "-q"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "nope" in r.stderr


def sar_services(m: dict) -> dict[tuple[str, str], tuple[str, dict]]:
    out = {}
    for name, svc in m["services"].items():
        labels = svc.get("labels") or {}
        if "sar.service" not in labels:
            assert name in INFRA, f"compose service {name} is neither infrastructure nor " \
                                  f"labelled with sar.service"
            continue
        key = (labels["sar.service"], labels["sar.vehicle"])
        assert key not in out, f"{key} twice in one profile set ({name})"
        out[key] = (name, svc)
    return out


@pytest.mark.parametrize("name", ["default", "px4", "fleet"])
def test_compose_matches_launcher_services(name):
    m = model(PROFILE_SETS[name])
    found = sar_services(m)
    vehicles = tp.vehicle_ids(3 if name == "fleet" else 1)
    expected = {(s.name, v) for s in SERVICES for v in (vehicles if s.per_vehicle else [tp.FLEET])}
    assert set(found) == expected
    modules = {s.name: s.module for s in SERVICES}
    for (svc, vehicle), (cname, c) in found.items():
        # the same command the launcher runs (python -m sar_app.service <module> --vehicle <id>)
        assert c["command"] == ["python", "-m", "sar_app.service", modules[svc], "--vehicle",
                                vehicle], cname
        assert c["environment"].get("SAR_VEHICLE", vehicle) == vehicle, cname


@pytest.mark.parametrize("name", ["default", "px4", "fleet"])
def test_compose_services_are_deployable(name):
    m = model(PROFILE_SETS[name], **PROFILE_ENV.get(name, {}))
    for (svc, vehicle), (cname, c) in sar_services(m).items():
        env = c["environment"]
        assert json.loads(env["SAR_BUS__CONNECT"]) == ["tcp/zenoh:7447"], cname
        assert env["SAR_BUS__SHARED_MEMORY"] == "false", cname
        # the container's environment is a valid config (no misspelt SAR_<SECTION>__<FIELD>)
        cfg = load_config(env={k: v for k, v in env.items() if k.startswith("SAR_")})
        assert cfg.bus.shared_memory is False
        # healthcheck: the service's liveliness token through the router, not `true`
        test = c["healthcheck"]["test"]
        assert test[:4] == ["CMD", "sar", "health-check", svc], cname
        if vehicle != tp.FLEET:
            assert test[4:6] == ["--vehicle", vehicle], cname
        assert c["restart"] == "unless-stopped", cname
        deps = c["depends_on"]
        assert deps["zenoh"]["condition"] == "service_healthy", cname
        assert deps["run-epoch"]["condition"] == "service_completed_successfully", cname
        assert any(v["target"] == "/data/logs" for v in c["volumes"]), cname
    router = m["services"]["zenoh"]
    assert "health-check" not in json.dumps(router["healthcheck"]["test"])
    assert "/@/" in " ".join(router["healthcheck"]["test"])  # an admin-space query


@pytest.mark.parametrize("name", ["default", "px4", "fleet"])
def test_each_container_mounts_only_its_own_identity(name):
    """No container holds another's certificate or password, nor the CA key: each mounts its
    own `sar certs` bundle, read-only, where bus.security.identities_dir looks for it."""
    from services.common.security import identity
    m = model(PROFILE_SETS[name], **PROFILE_ENV.get(name, {}))
    for (svc, vehicle), (cname, c) in sar_services(m).items():
        ident = identity(svc, vehicle)
        binds = [v for v in c["volumes"] if v["type"] == "bind"]
        assert [(Path(v["source"]).relative_to(REPO).as_posix(), v["target"],
                 v.get("read_only")) for v in binds] == [
            (f"deploy/identities/{ident}", f"/app/deploy/identities/{ident}", True)], cname
        env = {k: v for k, v in c["environment"].items() if k.startswith("SAR_")}
        assert load_config(env=env).bus.security.identities_dir == "deploy/identities"
    router = m["services"]["zenoh"]
    assert sorted(Path(v["source"]).relative_to(REPO).as_posix() for v in router["volumes"]) \
        == ["deploy/identities/router", "deploy/zenoh"]


def test_px4_profile_refuses_the_lockstep_clock():
    """Without SAR_CLOCK=wall the camera-only sim's config is invalid, with a message that
    says what to set (rather than services waiting for a clock nobody publishes)."""
    env = model("px4")["services"]["sim-px4"]["environment"]
    assert env["SAR_RUN__CLOCK"] == "lockstep"
    with pytest.raises(ValueError, match="run.clock = 'wall'"):
        load_config(env={k: v for k, v in env.items() if k.startswith("SAR_")})
    m = model("sim")["services"]
    assert m["sim"]["environment"]["SAR_RUN__CLOCK"] == "lockstep"


def test_compose_profiles_specifics():
    sim = model("sim")["services"]
    assert sim["mavlink-gateway"]["network_mode"] == "service:sim"
    gs = sim["ground-station"]
    assert {p["target"] for p in gs["ports"]} == {8000}
    # reachable from every container: no development tokens, HTTPS, tokens from its bundle
    gs_cfg = load_config(env={k: v for k, v in gs["environment"].items()
                              if k.startswith("SAR_")}).ground_station
    assert gs_cfg.dev_tokens is False and gs_cfg.serves_https
    assert gs_cfg.tokens_file.startswith("/app/deploy/identities/ground_station/")
    assert gs_cfg.tls_cert_file == "deploy/identities/ground_station/https.pem"
    assert any(v["target"] == "/data/gs" for v in gs["volumes"])
    assert gs["environment"]["SAR_GROUND_STATION__DB_PATH"].startswith("/data/gs/")
    px4 = model("px4")["services"]
    assert px4["sim-px4"]["environment"]["SAR_SIM__LINK"] == "camera_only"
    gw = px4["mavlink-gateway-px4"]
    assert gw["environment"]["SAR_MAVLINK_GATEWAY__CONNECTION"].startswith("udpin:")
    assert {(p["target"], p["protocol"]) for p in gw["ports"]} == {(14540, "udp")}
    # signing on by default, from the key file in the gateway's own bundle; off on request
    gw_cfg = load_config(env={k: v for k, v in gw["environment"].items()
                              if k.startswith("SAR_")}).mavlink_gateway
    assert gw_cfg.signing_key_file == \
        "deploy/identities/mavlink_gateway.v0/mavlink-signing.key" and not gw_cfg.signing_key
    off = model("px4", MAVLINK_SIGNING_KEY_FILE="")["services"]["mavlink-gateway-px4"]
    assert off["environment"]["SAR_MAVLINK_GATEWAY__SIGNING_KEY_FILE"] == ""
    fleet = model("sim,fleet", SAR_VEHICLES="3")["services"]
    assert fleet["coordinator"]["environment"]["SAR_RUN__VEHICLES"] == "3"
    assert fleet["executor-v2"]["environment"]["SAR_VEHICLE"] == "v2"


@pytest.mark.parametrize("profile", PROFILES)
def test_router_config_per_security_profile(profile):
    m = model("sim", SAR_SECURITY=profile, SAR_BUS_PROTO="tls" if "tls" in profile else "tcp")
    router = m["services"]["zenoh"]
    cfg_path = router["command"][router["command"].index("-c") + 1]
    mounted = {v["target"]: v["source"] for v in router["volumes"]}
    host_file = Path(mounted["/etc/zenoh"]) / Path(cfg_path).name
    assert host_file.is_file(), host_file
    assert host_file.parent.resolve() == (REPO / "deploy" / "zenoh").resolve()
    sim = m["services"]["sim"]["environment"]
    assert sim["SAR_BUS__SECURITY__PROFILE"] == profile


def test_zenoh_image_pinned_to_the_python_zenoh_line():
    from importlib.metadata import version
    m = model("sim")
    image = m["services"]["zenoh"]["image"]
    match = re.fullmatch(r"eclipse/zenoh:(\d+)\.(\d+)\.(\d+)", image)
    assert match, f"router image {image!r} is not pinned to a release"
    major, minor = version("eclipse-zenoh").split(".")[:2]
    assert match.group(1, 2) == (major, minor)


def test_dockerfile_base_and_lock():
    """The image installs from the same lock as `make venv` (as constraints), pip and the build
    backend at their locked versions too."""
    text = (REPO / "docker" / "Dockerfile").read_text()
    # every base image is a build argument, Docker Hub's by default
    assert re.search(r"^ARG PYTHON_BASE=python:3\.11-slim$", text, re.M)
    assert re.search(r"^ARG WEB_BASE=node:20-slim$", text, re.M)
    assert re.findall(r"^FROM (\S+)", text, re.M) == ["${WEB_BASE}", "${PYTHON_BASE}"]
    # the package-index settings come in as build secrets, never as files in the image
    assert "COPY pip.conf" not in text and "--mount=type=secret,id=pip_conf" in text
    assert re.search(r"^USER sar$", text, re.M)
    assert "COPY requirements/lock.txt" in text
    assert re.search(r"pip install [^\n]*-c requirements/lock\.txt \.", text)
    assert "grep -E '^pip==' requirements/lock.txt" in text
    assert "torch==" not in text   # torch's version is the lock's, not a second pin
    entry = REPO / "docker" / "entrypoint.sh"
    assert entry.is_file() and os.access(entry, os.X_OK)


def test_entrypoint_shares_the_run_epoch(tmp_path):
    """docker/entrypoint.sh exports the epoch run-epoch wrote, unless one is set explicitly."""
    entry = REPO / "docker" / "entrypoint.sh"
    epoch = tmp_path / "epoch"
    epoch.write_text("1765700000.25")
    env = {"PATH": os.environ["PATH"], "SAR_EPOCH_FILE": str(epoch)}
    show = ["sh", "-c", 'echo "$SAR_RUN__EPOCH"']
    r = subprocess.run(["sh", str(entry), *show], env=env, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "1765700000.25"
    r = subprocess.run(["sh", str(entry), *show], env={**env, "SAR_RUN__EPOCH": "5"},
                       capture_output=True, text=True)
    assert r.stdout.strip() == "5"
    cfg = load_config(env={"SAR_RUN__EPOCH": "1765700000.25"})
    assert cfg.run.epoch == 1765700000.25
    # the compose one-shot writes exactly that file, where the services mount it
    m = model("sim")
    cmd = m["services"]["run-epoch"]["command"]
    assert "/data/run/epoch" in " ".join(cmd)
    for name in ("sim", "executor", "coordinator"):
        assert any(v["target"] == "/data/run" for v in m["services"][name]["volumes"])


FIELD_FILES = {"vehicle": REPO / "deploy" / "compose" / "vehicle.yml",
               "ground": REPO / "deploy" / "compose" / "ground.yml"}


def field_model(role: str, profiles: str | None = None, **env) -> dict:
    e = {k: v for k, v in os.environ.items()
         if not k.startswith(("COMPOSE_", "SAR_", "DOCKER_", "GS_", "PX4_", "ZENOH_"))}
    if profiles is not None:
        e["COMPOSE_PROFILES"] = profiles
    e.update(env)
    r = subprocess.run([str(compose_binary()), "--project-directory", str(REPO), "-f",
                        str(FIELD_FILES[role]), "config", "--format", "json"],
                       capture_output=True, text=True, env=e, timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_field_compose_files_split_the_services_by_host():
    """The vehicle file holds one vehicle's per-vehicle services and a router linked to the
    ground's; the ground file the fleet-level ones: together, the launcher's SERVICES."""
    veh = field_model("vehicle", "sim", SAR_VEHICLE_ID="v1",
                      GROUND_ROUTER="tcp/192.168.1.10:7447")["services"]
    gnd = field_model("ground")["services"]
    labels = lambda svcs: {s["command"][3] for n, s in svcs.items()  # noqa: E731
                           if n not in INFRA and s.get("command", [""])[0] == "python"}
    modules = {s.module: s for s in SERVICES}
    assert {modules[m].name for m in labels(veh)} == {s.name for s in SERVICES if s.per_vehicle}
    assert {modules[m].name for m in labels(gnd)} == {s.name for s in SERVICES
                                                      if not s.per_vehicle}
    assert "tcp/192.168.1.10:7447" in veh["zenoh"]["command"]
    for svcs in (veh, gnd):
        # on the wall clock a host's processes share the epoch the one-shot writes
        for name, svc in svcs.items():
            if name in INFRA:
                continue
            assert svc["depends_on"]["run-epoch"]["condition"] == \
                "service_completed_successfully", name
            assert any(v["target"] == "/data/run" for v in svc["volumes"]), name
    for name, svc in veh.items():
        if name in INFRA:
            continue
        assert svc["command"][-1] == "v1", (name, svc["command"])
        env = svc["environment"]
        cfg = load_config(env={k: v for k, v in env.items() if k.startswith("SAR_")})
        assert cfg.run.clock == "wall" and cfg.run.ground_link == "field"
        mine = [v["source"] for v in svc.get("volumes", []) if "identities" in v["source"]]
        assert all(src.endswith(".v1") for src in mine), (name, mine)
    # each host's zenohd reads and writes its links with as many threads as `sar router` does
    from sar_app.router import router_runtime
    from services.common.config import BusConfig
    want = router_runtime(BusConfig().router_rx_threads, BusConfig().router_tx_threads)
    for host in (veh, gnd):
        assert host["zenoh"]["environment"]["ZENOH_RUNTIME"] == want
    for name, svc in gnd.items():
        if name not in INFRA:
            cfg = load_config(env={k: v for k, v in svc["environment"].items()
                                   if k.startswith("SAR_")})
            assert cfg.run.ground_link == "field"
    # the vehicle file names the ground router or refuses to start
    e = {k: v for k, v in os.environ.items() if not k.startswith(("COMPOSE_", "SAR_", "GROUND"))}
    r = subprocess.run([str(compose_binary()), "--project-directory", str(REPO), "-f",
                        str(FIELD_FILES["vehicle"]), "config", "-q"], capture_output=True,
                       text=True, env=e, timeout=60)
    assert r.returncode != 0 and "ground host's router" in r.stderr


def test_router_from_the_project_image():
    """deploy/compose/router-sar.yml: the router is `sar router` from the sar-stack image, its
    healthcheck a session through it; every service still waits for it to be healthy."""
    r = subprocess.run([str(compose_binary()), "--project-directory", str(REPO),
                        "-f", str(REPO / "docker-compose.yml"),
                        "-f", str(REPO / "deploy" / "compose" / "router-sar.yml"),
                        "config", "--format", "json"], capture_output=True, text=True,
                       timeout=60, env={"PATH": os.environ.get("PATH", ""),
                                        "SAR_IMAGE": "localhost/sar-stack:test"})
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    z = m["services"]["zenoh"]
    assert z["image"] == "localhost/sar-stack:test"
    assert z["command"][:3] == ["python", "-m", "sar_app.router"]
    assert z["healthcheck"]["test"] == ["CMD", "sar", "health-check", "router"]
    assert json.loads(z["environment"]["SAR_BUS__CONNECT"]) == ["tcp/127.0.0.1:7447"]
    for name, svc in m["services"].items():
        if (svc.get("labels") or {}).get("sar.service"):
            assert svc["depends_on"]["zenoh"]["condition"] == "service_healthy", name


def test_services_env_file_reaches_every_service(tmp_path):
    """SAR_ENV_FILE: more of the one config for every service (what `sar bench compose` uses
    for its world); without it the shipped, comment-only file adds nothing."""
    extra = tmp_path / "run.env"
    extra.write_text("SAR_SIM__WORLD__N_PERSONS=3\n")
    m = model("sim", SAR_ENV_FILE=str(extra))
    plain = model("sim")
    for (svc, vehicle), (cname, c) in sar_services(m).items():
        assert c["environment"]["SAR_SIM__WORLD__N_PERSONS"] == "3", cname
        assert "SAR_SIM__WORLD__N_PERSONS" not in plain["services"][cname]["environment"]


def test_field_files_with_the_project_router_on_a_shared_network():
    """`sar bench compose --topology field`: each host's file with router-sar.yml (the vehicle's
    router linked to the ground's) and radio.yml (both routers on one external network); the
    paths stay relative to the field files' folder."""
    def config(role: str, **env) -> dict:
        e = {"PATH": os.environ.get("PATH", ""), "SAR_IDENTITIES_DIR": "../identities",
             "SAR_RADIO_NETWORK": "radio-test", **env}
        files = [FIELD_FILES[role], REPO / "deploy" / "compose" / "router-sar.yml",
                 REPO / "deploy" / "compose" / "radio.yml"]
        r = subprocess.run([str(compose_binary()), *[a for f in files for a in ("-f", str(f))],
                            "config", "--format", "json"], capture_output=True, text=True,
                           env=e, timeout=60)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout)
    veh = config("vehicle", COMPOSE_PROFILES="sim", SAR_VEHICLE_ID="v0",
                 GROUND_ROUTER="tcp/router-ground:7447", SAR_RADIO_ALIAS="router-v0")
    gnd = config("ground", SAR_RADIO_ALIAS="router-ground")
    vz, gz = veh["services"]["zenoh"], gnd["services"]["zenoh"]
    assert vz["command"][-2:] == ["--connect", "tcp/router-ground:7447"]
    assert gz["command"][-2:] == ["--connect", ""]     # the ground links to nobody
    assert gz["networks"]["radio"]["aliases"] == ["router-ground"]
    radio = veh["networks"]["radio"]
    assert radio["name"] == "radio-test" and radio["external"] is True
    ident = [v["source"] for v in vz["volumes"] if v["target"].endswith("identities/router")]
    assert ident == [str(REPO / "deploy" / "identities" / "router")]
