"""`make compose-test`: docker-compose.yml run for real under podman, judged like `swarm run`.

    python scripts/compose_test.py [--out DIR] [--kill-agent I --kill-at-s T] [--timeout S]

Steps, each skipped when already done (so a second run reuses everything it can):
  1. podman, podman-compose, netavark, aardvark-dns, runc, iptables from apt when missing (root only),
     and /etc/containers/containers.conf: default_ulimits (podman run fails on this VM without
     them: it lacks CAP_SYS_RESOURCE), network_backend = "netavark" (service names resolve) and
     runtime = "runc" (crun refuses the VM's hybrid cgroups).
  2. The Dockerfile's base image, when missing: no container registry is reachable here, so it
     is made with debootstrap (bookworm minbase + python3 3.11, python3-venv) and `podman
     import`ed under the name the Dockerfile starts FROM.
  3. wheelhouse/: the dependency wheels, `pip wheel`ed on the host pinned to this venv's
     versions, so the image build needs no network (and its layers are reused).
  4. `podman build` of the project's image (cached layers: seconds when nothing changed).
  5. `podman-compose up -d` with docker-compose.yml + docker-compose.local-router.yml (the
     router's stand-in for the eclipse/zenoh image), wait for the ground station to finish the
     mission, stop the recorder (SIGTERM: it finishes run.mcap), copy run.mcap and every log
     out of the containers, and always `down -v` (containers, pod, network, volume), also on
     failure or Ctrl-C.
  6. `swarm report run.mcap --json` on the host, printed; exit 0 only when the fleet converged
     (steady-state max |e| < 0.05 m, judged by convergence_failure as `swarm run` judges).

With --kill-agent I the agent's container is `podman kill`ed once the mission time reaches
--kill-at-s, the recorder is stopped --hold-s later, and the exit code says only whether the run
and run.mcap were complete (tests/test_compose.py judges the hold from the MCAP); the kill
instant goes to DIR/compose.json. With --prepare it does steps 1-4 and exits: `make test` starts
that in the background when the suite begins (tests/conftest.py), so that on a fresh machine the
engine and the images are built while the first tests run, not in test_compose's own time.
"""

from __future__ import annotations

import argparse
import calendar
import json
import os
import re
import selectors
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parent.parent
COMPOSE_FILES = (REPO / "docker-compose.yml", REPO / "docker-compose.local-router.yml")
# One project (so one network) per run: podman 4.3's aardvark-dns was seen answering a name
# with an address of the previous run's network for half a minute (vehicle 1's telemetry went
# nowhere); a fresh network name has no such past. Leftovers are found by the prefix.
PROJECT_PREFIX = "swarm-compose-"
PROJECT = f"{PROJECT_PREFIX}{os.getpid()}"
# iptables: netavark 1.4 sets up every container network (build steps too) with it; a minimal
# Debian has none, and netavark then fails with "No such file or directory".
PACKAGES = ("podman", "podman-compose", "netavark", "aardvark-dns", "runc", "iptables")
CONTAINERS_CONF = Path("/etc/containers/containers.conf")
# section -> (key, value): what this VM needs, each set only when the key is absent.
CONF_SETTINGS = {
    # Without them every container fails to start: setrlimit EPERM (no CAP_SYS_RESOURCE).
    "containers": ("default_ulimits", '["nofile=20000:20000", "nproc=32768:32768"]'),
    # Service names resolve through aardvark-dns (CNI without the dnsname plugin has no DNS).
    "network": ("network_backend", '"netavark"'),
    # Debian's default crun refuses this VM's hybrid cgroups ("cgroups in hybrid mode not
    # supported": hugetlb on cgroup2, the other controllers on v1); runc runs them.
    "engine": ("runtime", '"runc"'),
}
DEBIAN_SUITE = "bookworm"  # its python3 is 3.11, the Dockerfile's FROM python:3.11-slim
DEBIAN_MIRROR = os.environ.get("SWARM_DEBIAN_MIRROR", "http://deb.debian.org/debian")
IMAGE_LABEL = "io.github.swarm-scaling.image=swarm-scaling"
CONVERGED_TOL_M = 0.05
WHEELHOUSE = REPO / "wheelhouse"
STAMP = WHEELHOUSE / ".requirements"

__all__ = ["main"]


class ComposeTestError(Exception):
    """A step of the compose test failed; the message names the step and what to look at."""


def say(text: str) -> None:
    print(f"[compose-test {time.strftime('%H:%M:%S')}] {text}", flush=True)


def sh(*argv: str | Path, check: bool = True, capture: bool = False, timeout: float | None = None,
       **kw) -> subprocess.CompletedProcess:
    cmd = [str(a) for a in argv]
    proc = subprocess.run(cmd, text=True, capture_output=capture, timeout=timeout, **kw)
    if check and proc.returncode != 0:
        detail = f": {proc.stderr.strip()[-2000:]}" if capture else ""
        raise ComposeTestError(f"`{' '.join(cmd)}` exited {proc.returncode}{detail}")
    return proc


def compose(*args: str, **kw) -> subprocess.CompletedProcess:
    files = [a for f in COMPOSE_FILES for a in ("-f", str(f))]
    return sh("podman-compose", "-p", PROJECT, *files, *args, cwd=REPO, **kw)


# --- 1. the container engine -------------------------------------------------------------------


def _installed(package: str) -> bool:
    proc = sh("dpkg-query", "-W", "-f=${Status}", package, check=False, capture=True)
    return proc.returncode == 0 and proc.stdout.strip() == "install ok installed"


def apt_install(packages: list[str]) -> None:
    missing = [p for p in packages if not _installed(p)]
    if not missing:
        return
    if os.geteuid() != 0:
        raise ComposeTestError(f"{', '.join(missing)} not installed and not root: apt-get install -y {' '.join(missing)}")
    say(f"apt-get install {' '.join(missing)}")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    cmd = ["apt-get", "install", "-y", "-qq", "--no-install-recommends", *missing]
    if sh(*cmd, check=False, capture=True, env=env).returncode != 0:
        sh("apt-get", "update", "-qq", capture=True, env=env)  # a fresh machine: no or stale lists
        sh(*cmd, capture=True, env=env)


def configure_containers_conf(path: Path = CONTAINERS_CONF) -> None:
    text = path.read_text() if path.exists() else ""
    lines = text.splitlines()
    changed = False
    for section, (key, value) in CONF_SETTINGS.items():
        if re.search(rf"^\s*{key}\s*=", text, re.M):
            continue
        header = next((k for k, line in enumerate(lines) if line.strip() == f"[{section}]"), None)
        if header is None:
            lines += ["", f"[{section}]"]
            header = len(lines) - 1
        lines.insert(header + 1, f"{key} = {value}  # set by scripts/compose_test.py")
        changed = True
    if changed:
        if os.geteuid() != 0:
            raise ComposeTestError(f"{path} needs {CONF_SETTINGS} and this is not root")
        say(f"{path}: {', '.join(k for k, _ in CONF_SETTINGS.values())} set")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("\n".join(lines).lstrip("\n") + "\n")
        tomllib.loads(path.read_text())  # a broken file would break every podman command


# --- 2. the base image -------------------------------------------------------------------------


def dockerfile_base() -> str:
    """The Dockerfile's FROM, fully qualified as podman resolves a Docker Hub short name."""
    base = next(line.split()[1] for line in (REPO / "Dockerfile").read_text().splitlines()
                if line.startswith("FROM "))
    return base if "/" in base else f"docker.io/library/{base}"


def image_exists(name: str) -> bool:
    return sh("podman", "image", "exists", name, check=False).returncode == 0


def make_base_image(name: str) -> None:
    if image_exists(name):
        return
    apt_install(["debootstrap"])
    say(f"{name} missing (no registry reachable): debootstrap {DEBIAN_SUITE} + podman import")
    with tempfile.TemporaryDirectory(prefix="swarm-base-", dir="/var/tmp") as root:
        sh("debootstrap", "--variant=minbase", "--include=python3,python3-venv,ca-certificates",
           DEBIAN_SUITE, root, DEBIAN_MIRROR, capture=True)
        tar = subprocess.Popen(["tar", "-C", root, "-c", "."], stdout=subprocess.PIPE)
        sh("podman", "import", "--change", "CMD=/usr/bin/python3", "-", name, stdin=tar.stdout,
           capture=True)
        if tar.wait() != 0:
            raise ComposeTestError(f"tar of the debootstrap tree {root} failed")


# --- 3. wheels ---------------------------------------------------------------------------------


def requirements() -> list[str]:
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    return pyproject["build-system"]["requires"] + pyproject["project"]["dependencies"]


def host_pins() -> list[str]:
    """This venv's versions (pip freeze, without the editable project): the image runs what the
    host tests, and the same wheel files from run to run keep the image's layers cached. The
    build backend is not pinned: the venv's own setuptools is ensurepip's, older than the
    project's build-system requires."""
    out = sh(sys.executable, "-m", "pip", "freeze", capture=True).stdout
    return sorted(line for line in out.splitlines()
                  if line and not line.startswith(("#", "-e")) and " @ " not in line
                  and line.split("==")[0].lower() not in ("setuptools", "wheel"))


def _dist(name: str) -> str:
    return re.sub(r"[-_.]+", "_", name).lower()


def _stamp() -> str:
    """The requirements and the host's versions of the wheels the wheelhouse holds: another
    package installed into the venv does not make the wheels (or the image layer) stale."""
    held = {_dist(w.name.split("-")[0]) for w in WHEELHOUSE.glob("*.whl")}
    pins = [p for p in host_pins() if _dist(p.split("==")[0]) in held]
    return "\n".join(requirements() + ["# pins"] + pins) + "\n"


def build_wheelhouse() -> None:
    if STAMP.exists() and any(WHEELHOUSE.glob("*.whl")) and STAMP.read_text() == _stamp():
        return
    say("pip wheel: the dependencies' wheels into wheelhouse/")
    for old in WHEELHOUSE.glob("*.whl"):
        old.unlink()
    with tempfile.NamedTemporaryFile("w", suffix=".txt") as pins:
        pins.write("\n".join(host_pins()) + "\n")
        pins.flush()
        sh(sys.executable, "-m", "pip", "wheel", "-q", "--wheel-dir", WHEELHOUSE,
           "--constraint", pins.name, *requirements(), capture=True)
    STAMP.write_text(_stamp())


# --- 4./5. the image and the run ---------------------------------------------------------------


def project_image() -> str:
    spec = yaml.safe_load(COMPOSE_FILES[0].read_text())
    return spec["x-swarm"]["image"]


def build_image() -> None:
    sh("podman", "build", "-q", "-t", project_image(), REPO, capture=True)
    # The image a rebuild replaced (~1 GB each): only ours, by the Dockerfile's label.
    sh("podman", "image", "prune", "-f", "--filter", f"label={IMAGE_LABEL}", capture=True, check=False)


def container(service: str) -> str:
    """The container of a compose service (podman-compose names it <project>_<service>_1)."""
    out = sh("podman", "ps", "-a", "--format", "{{.Names}}",
             "--filter", f"label=io.podman.compose.project={PROJECT}",
             "--filter", f"label=com.docker.compose.service={service}", capture=True).stdout.split()
    if len(out) != 1:
        raise ComposeTestError(f"service {service}: expected one container, found {out or 'none'}")
    return out[0]


def wait_exit(name: str, timeout_s: float) -> int:
    try:
        proc = sh("podman", "wait", name, capture=True, timeout=timeout_s)
    except subprocess.TimeoutExpired as exc:
        raise ComposeTestError(f"container {name} still running after {timeout_s:g} s") from exc
    return int(proc.stdout.strip().splitlines()[-1])


_SUMMARY = re.compile(rb"(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d)(\.\d+)?Z t (-?\d+(?:\.\d+)?)/")


def mission_t0_from_log(text: bytes) -> float | None:
    """The mission's t0 on this machine's clock (s since the epoch) from `podman logs
    --timestamps` of the ground station: each one-line-per-second summary ("t 10.1/20 s | ...")
    carries the time conmon wrote it down and the mission time it shows. The latest line wins
    (a ground hold would move t0)."""
    found = None
    for m in _SUMMARY.finditer(text):
        stamp = calendar.timegm(time.strptime(m.group(1).decode(), "%Y-%m-%dT%H:%M:%S"))
        found = stamp + float(m.group(2) or 0.0) - float(m.group(3))
    return found


def wait_mission_time(ground: str, at_s: float, timeout_s: float) -> float:
    """Return when the mission time reaches at_s, the mission time then. One `podman logs -f
    --timestamps` (podman calls are not free) gives the mission's t0 on this clock; the wait is
    for t0 + at_s, not for a line to arrive: the S9 rehearsal (2026-12-22) killed agent 2 five
    seconds after the mission had ended, on a line the follower read long after it was written.
    A mission already more than 1 s past at_s when its log is first read is an error saying so."""
    follow = subprocess.Popen(["podman", "logs", "-f", "--timestamps", ground], stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT)
    deadline = time.monotonic() + timeout_s
    seen = b""
    t0 = None
    try:
        with selectors.DefaultSelector() as sel:
            sel.register(follow.stdout, selectors.EVENT_READ)
            while time.monotonic() < deadline and t0 is None:
                if not sel.select(timeout=1.0):
                    continue
                chunk = os.read(follow.stdout.fileno(), 65536)
                if not chunk:
                    break  # the ground station exited
                seen = (seen + chunk)[-65536:]
                t0 = mission_t0_from_log(seen)
    finally:
        follow.kill()
        follow.wait()
    if t0 is None:
        raise ComposeTestError(f"the ground station showed no mission time within {timeout_s:g} s; see {ground}'s log")
    late = time.time() - (t0 + at_s)
    if late > 1.0:
        raise ComposeTestError(
            f"the mission was already at {at_s + late:.1f} s, past {at_s:g} s, when {ground}'s log was first read"
        )
    time.sleep(max(0.0, -late))
    return round(time.time() - t0, 2)


def kill_agent_mid_run(agent: int, at_s: float, hold_s: float, timeout_s: float) -> dict:
    ground, victim = container("ground"), container(f"agent{agent}")
    t = wait_mission_time(ground, at_s, timeout_s)
    # One kernel, one CLOCK_REALTIME: the containers stamp with it too. The agent died between
    # the two instants (podman kill returns once the signal is delivered; a podman call on a
    # loaded machine takes a few hundred ms).
    kill_ns = time.time_ns()
    sh("podman", "kill", victim, capture=True)
    killed_ns = time.time_ns()
    say(f"podman kill {victim} at mission time ~{t:g} s (returned after {(killed_ns - kill_ns) / 1e9:.3f} s)")
    time.sleep(hold_s)
    return {"killed_agent": agent, "kill_ns": kill_ns, "killed_ns": killed_ns, "kill_mission_t_s": t}


def collect_logs(out: Path) -> None:
    """Every service's log into out/logs (also after a failure: they say why)."""
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    for service in yaml.safe_load(COMPOSE_FILES[0].read_text())["services"]:
        try:
            log = sh("podman", "logs", container(service), capture=True, check=False)
        except ComposeTestError as exc:
            (logs / f"{service}.log").write_text(f"{exc}\n")
            continue
        (logs / f"{service}.log").write_text(log.stdout + log.stderr)


def collect_mcap(out: Path) -> Path:
    """run.mcap from the recorder's volume (copied, so `down -v` may remove the volume)."""
    logs = out / "logs"
    recorder = container("recorder")
    mounts = json.loads(sh("podman", "inspect", "--format", "{{json .Mounts}}", recorder,
                           capture=True).stdout)
    runs = next((m["Source"] for m in mounts if m["Destination"] == "/runs"), None)
    if runs is None:
        raise ComposeTestError(f"{recorder} has no volume on /runs: {mounts}")
    src = Path(runs) / "run.mcap"
    if not src.exists():
        raise ComposeTestError(f"no run.mcap in the recorder's volume ({runs}); see {logs / 'recorder.log'}")
    shutil.copy2(src, out / "run.mcap")
    return out / "run.mcap"


def remove_leftovers() -> None:
    """Containers, volumes and networks of earlier runs that died before their `down`."""
    for kind, ls in (("container", ["ps", "-a"]), ("volume", ["volume", "ls"]), ("network", ["network", "ls"])):
        listing = sh("podman", *ls, "--format", "json", capture=True, check=False).stdout
        stale = []
        for item in json.loads(listing or "[]"):  # podman 4.3 spells the keys per kind
            labels = item.get("Labels") or item.get("labels") or {}
            name = (item.get("Names") or [None])[0] or item.get("Name") or item.get("name")
            if labels.get("io.podman.compose.project", "").startswith(PROJECT_PREFIX):
                stale.append(name)
        if stale:
            say(f"removing {kind}s left by an earlier run: {' '.join(stale)}")
            rm = ["rm", "-f", "-t", "0"] if kind == "container" else [kind, "rm", "-f"]
            sh("podman", *rm, *stale, capture=True, check=False)


def name_check(services: list[str]) -> dict:
    """What the plant's resolver answers for each agent against the agent's real address."""
    plant = container("plant")
    seen = {}
    for service in services:
        got = sh("podman", "exec", plant, "getent", "hosts", service, capture=True, check=False).stdout.split()[:1]
        real = sh("podman", "inspect", "--format", "{{range .NetworkSettings.Networks}}{{.IPAddress}}{{end}}",
                  container(service), capture=True, check=False).stdout.strip()
        seen[service] = {"resolved": got[0] if got else None, "address": real}
    return seen


def run_fleet(out: Path, args: argparse.Namespace) -> dict:
    notes: dict = {"project": PROJECT}
    remove_leftovers()
    t = time.monotonic()
    compose("up", "-d", "--no-build", capture=True)
    notes["up_s"] = round(time.monotonic() - t, 2)
    say(f"up in {notes['up_s']} s: {', '.join(yaml.safe_load(COMPOSE_FILES[0].read_text())['services'])}")
    agents = [name for name in yaml.safe_load(COMPOSE_FILES[0].read_text())["services"] if name.startswith("agent")]
    notes["names"] = name_check(agents)
    wrong = {k: v for k, v in notes["names"].items() if v["resolved"] != v["address"]}
    if wrong:
        say(f"the plant resolves agent names to other addresses than theirs: {wrong}")
    if args.kill_agent:
        notes |= kill_agent_mid_run(args.kill_agent, args.kill_at_s, args.hold_s, args.timeout)
    else:
        notes["ground_exit"] = wait_exit(container("ground"), args.timeout)
        say(f"ground station exited {notes['ground_exit']}")
    t = time.monotonic()
    sh("podman", "stop", "-t", "10", container("recorder"), capture=True)
    notes["recorder_stop_s"] = round(time.monotonic() - t, 2)
    notes["recorder_exit"] = wait_exit(container("recorder"), 20)
    say(f"recorder stopped in {notes['recorder_stop_s']} s, exit {notes['recorder_exit']}")
    notes["mcap"] = str(collect_mcap(out))
    return notes


def down(notes: dict, out: Path) -> None:
    label = f"label=io.podman.compose.project={PROJECT}"
    t = time.monotonic()
    # The fleet first, all at once (podman stops the containers it is given in parallel), the
    # router last: a Zenoh client whose router is gone can hang in its session's close until
    # the SIGKILL. Each service's exit code is kept: 137 = it outlived the 10 s SIGTERM timeout.
    running = sh("podman", "ps", "--filter", label, "--format",
                 '{{.Names}} {{index .Labels "com.docker.compose.service"}}', capture=True,
                 check=False).stdout.splitlines()
    fleet = [line.split()[0] for line in running if line.split()[1:] != ["router"]]
    router = [line.split()[0] for line in running if line.split()[1:] == ["router"]]
    for group in (fleet, router):
        if group:
            sh("podman", "stop", "-t", "10", *group, capture=True, check=False)
    notes["stop_s"] = round(time.monotonic() - t, 2)
    collect_logs(out)
    notes["exit_codes"] = dict(
        line.split() for line in sh(
            "podman", "ps", "-a", "--filter", label, "--format",
            '{{index .Labels "com.docker.compose.service"}} {{.ExitCode}}', capture=True, check=False,
        ).stdout.splitlines() if line.strip()
    )
    proc = compose("down", "-v", "-t", "10", capture=True, check=False)
    # podman-compose 1.0.3's down removes containers, pod and volumes, not the network it made.
    for net in sh("podman", "network", "ls", "-q", "--filter", label, capture=True).stdout.split():
        sh("podman", "network", "rm", net, capture=True, check=False)
    notes["down_s"] = round(time.monotonic() - t, 2)
    left = sh("podman", "ps", "-a", "-q", "--filter", label, capture=True, check=False).stdout.split()
    nets = sh("podman", "network", "ls", "-q", "--filter", label, capture=True, check=False).stdout.split()
    say(f"exit codes {notes['exit_codes']}; stopped in {notes['stop_s']} s")
    say(f"down in {notes['down_s']} s (exit {proc.returncode}); left behind: "
        f"{len(left)} containers, networks {nets or 'none'}")
    if left or nets:
        raise ComposeTestError(f"`down` left containers {left} and networks {nets}")


# --- 6. the judgement --------------------------------------------------------------------------


def convergence_failure(form: dict, tol_m: float) -> str:
    """swarm run's judgement, wherever it lives now (recording/report.py, formerly commands/run.py)."""
    try:
        from swarm.recording.report import convergence_failure as judge
    except ImportError:
        from swarm.commands.run import convergence_failure as judge
    return judge(form, tol_m)


def report(mcap: Path) -> dict:
    proc = sh(sys.executable, "-m", "swarm", "report", mcap, "--json", capture=True)
    print(proc.stdout, flush=True)
    return json.loads(proc.stdout)


def _interrupt(signum: int, _frame: object) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="compose_test.py", description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog="\n".join(__doc__.splitlines()[2:]))
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "compose",
                        help="where run.mcap, logs/ and compose.json go (default runs/compose)")
    parser.add_argument("--kill-agent", type=int, default=0, metavar="I")
    parser.add_argument("--kill-at-s", type=float, default=10.0, metavar="T", help="mission time of the kill")
    parser.add_argument("--hold-s", type=float, default=3.0, metavar="S", help="recording after the kill")
    parser.add_argument("--timeout", type=float, default=240.0, metavar="S", help="for the mission")
    parser.add_argument("--prepare", action="store_true",
                        help="steps 1-4 only (engine, base image, wheels, image), then exit: make test"
                        " starts it in the background at the start of the suite")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # A SIGTERM (a test's timeout, CI cancelling) unwinds like Ctrl-C, through `down`.
    signal.signal(signal.SIGTERM, _interrupt)
    args.out.mkdir(parents=True, exist_ok=True)
    notes: dict = {}
    timings = notes.setdefault("timings_s", {})

    def timed(name: str, fn, *a) -> None:
        t = time.monotonic()
        fn(*a)
        timings[name] = round(time.monotonic() - t, 2)

    code = 1
    try:
        timed("engine", apt_install, list(PACKAGES))
        timed("containers_conf", configure_containers_conf)
        timed("base_image", make_base_image, dockerfile_base())
        timed("wheelhouse", build_wheelhouse)
        say(f"podman build -t {project_image()}")
        timed("image", build_image)
        say(f"engine, base image, wheels and image ready: {timings}")
        if args.prepare:
            return 0
        try:
            t = time.monotonic()
            notes |= run_fleet(args.out, args)
            timings["run"] = round(time.monotonic() - t, 2)
        finally:
            down(notes, args.out)
        rep = report(Path(notes["mcap"]))
        if args.kill_agent:
            code = 0 if notes["recorder_exit"] == 0 else 1
        else:
            why = convergence_failure(rep.get("formation", {}), CONVERGED_TOL_M)
            notes["converged"] = not why
            say("converged" if not why else f"NOT converged: {why}")
            code = 0 if not why and notes["ground_exit"] == 0 else 1
    except ComposeTestError as exc:
        say(f"FAILED: {exc}")
    finally:
        (args.out / "compose.json").write_text(json.dumps(notes, indent=2) + "\n")
        say(f"timings {timings}; notes in {args.out / 'compose.json'}")
    return code


if __name__ == "__main__":
    raise SystemExit(main())
