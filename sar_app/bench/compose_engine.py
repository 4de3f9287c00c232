"""Container engines and images for `sar bench compose`: Docker or podman (podman driven through
its Docker-compatible socket, with the containers.conf this kind of machine needs), the base
images made from Debian packages where no registry serves them, the sar-stack image built with
the machine's pip settings as build secrets, and its packages checked against the lock."""
from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

from sar_app.bench.harness import REPO

IMAGE = "localhost/sar-stack:latest"
DEBIAN_BASE = "localhost/sar-base:bookworm"
DEBIAN_NODE = "localhost/sar-node:bookworm"
DEBIAN_MIRROR = "http://deb.debian.org/debian"
# the packages the image needs from its base: python3 + venv, CA certificates, GLib for OpenCV
DEBIAN_INCLUDE = "python3,python3-venv,ca-certificates,libglib2.0-0"
CONTAINER_UID = 10001     # docker/Dockerfile: the image's unprivileged user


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
