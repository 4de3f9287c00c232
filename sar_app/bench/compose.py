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

Here: the mission, the comparison and the bench; engines and images in compose_engine.py,
compose projects and healthchecks in compose_projects.py.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from sar_app.bench.compose_engine import (CONTAINER_UID, IMAGE, Engine, build_image,
                                          ensure_bases, image_against_lock, say, sh)
from sar_app.bench.compose_projects import (PROJECT, Compose, ComposeFailure, HealthTicker,
                                            up_and_wait_healthy)
from sar_app.bench.harness import REPO, register

RADIO_NETWORK = "sar-smoke-radio"


# --------------------------------------------------------------------------- the mission

def env_lines(sets: list[str]) -> str:
    """`section.field=value` settings as the env file's SAR_<SECTION>__<FIELD>=value lines."""
    from services.common.config import ENV_PREFIX
    out = []
    for s in sets:
        key, _, val = s.partition("=")
        out.append(ENV_PREFIX + "__".join(p.upper() for p in key.split(".")) + "=" + val)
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


def compare_persons(reference: dict, persons: list[dict], radius_m: float) -> dict:
    """Which of the reference's persons (truth positions) the containers' verified reports
    found (sar_app.demo_scoring's matching), against those the demo found."""
    from sar_app.demo_scoring import match_persons
    truth = [p["truth_xy"] for p in reference["per_person"]]
    found = [p["world_pos"] for p in persons if p.get("verified")
             and p.get("world_pos") and None not in p["world_pos"][:2]]
    matches, false_alarms = match_persons(truth, found, radius_m)
    in_containers = sorted(i for i, _, _ in matches)
    demo_found = sorted(i for i, p in enumerate(reference["per_person"]) if p["found"])
    return {"persons": len(truth), "found_by_demo": demo_found,
            "found_in_containers": in_containers,
            "false_alarms_in_containers": len(false_alarms),
            "same_as_demo": in_containers == demo_found}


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
            raise ComposeFailure(["executor", "sim", "controller"],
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
    from sar_app.demo import demo_area, demo_world_sets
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
        (out / "smoke.env").write_text(env_lines(demo_world_sets(area)))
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
            fig["persons"] = compare_persons(reference, persons, MATCH_RADIUS_M)
        ground, vehicle = hosts[-1], hosts[0]
        vols = volume_contents(ground, "ground-station")
        fig["volumes"] = vols
        if "ground_station.sqlite3" not in vols["gs"]:
            raise ComposeFailure(["ground-station"], f"no database on the gs volume: {vols['gs']}")
        logs = set(vols["logs"]) | set(volume_contents(vehicle, "controller")["logs"])
        fig["volumes"]["logs"] = sorted(logs)
        missing = [s for s in ("controller-v0.log", "detector-v0.log", "executor-v0.log",
                               "sim-v0.log", "ground_station-fleet.log",
                               "coordinator-fleet.log") if s not in logs]
        if missing:
            raise ComposeFailure(["ground-station"],
                                 f"the logs volumes lack {missing}: {sorted(logs)}")
        # the main deployment must fly the demo's flight; the field one runs on the wall clock
        # (its flight may differ from the lockstep demo's), so its persons are reported only
        if reference is not None and args.topology == "single" and \
                not fig["persons"]["same_as_demo"]:
            raise ComposeFailure(["detector", "executor"], f"persons differ from sar demo: "
                          f"{fig['persons']}")
    except ComposeFailure as exc:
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
    return (f"{f['engine']}, {f['topology']} topology, base {f['base']}: base images "
            f"{f['base_s']} s, build {f['build_s']} s, image {f['image_bytes'] / 1e9:.2f} GB; "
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
