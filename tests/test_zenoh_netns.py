"""Hosts as network namespaces (the issue's section 6, partly): two SITL hosts and a ground-station host joined by
veth pairs to the ground station's namespace, where swarm-router runs; every process talks only to the veth
addresses this test assigns.  paper-s1-d1 flies with the leader on host A and its followers on host B; host A's
SITL is SIGKILLed in flight: the ground station reports its vehicle lost within 50 ms of wall time (its liveliness
token), promotes a follower of host B, and the formation flies on to the landing.  ArduPilot personalities: a
PX4 vehicle in OFFBOARD refuses to arm (TEMPORARILY_REJECTED) when its setpoint stream has paused for
COM_OF_LOSS_T, which a heavily loaded machine did once at 5x; that is the mission's, not the link's, to handle.

Namespaces (and with them the veths) are removed in `finally`, processes stopped first; the test skips with the
kernel's reason where namespaces cannot be made (not root, no CAP_SYS_ADMIN)."""
from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import time

import pytest

from scenarios.mission import build_plan
from scenarios.spec import load
from tests.zenoh_support import ROOT
from tests.processes import stop

pytestmark = pytest.mark.network


def _ip(*args: str) -> None:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if r.returncode:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")


class Hosts:
    """Namespaces <tag>-g (ground station + router), <tag>-a, <tag>-b; host X's veth is 10.<k>.<i>.2/24 facing
    10.<k>.<i>.1 in the ground station's namespace."""

    def __init__(self) -> None:
        self.tag = "qs" + secrets.token_hex(3)
        self.k = 200 + secrets.randbelow(50)
        self.made: list[str] = []

    def ns(self, host: str) -> str:
        return f"{self.tag}-{host}"

    def gw(self, i: int) -> str:
        return f"10.{self.k}.{i}.1"

    def __enter__(self) -> "Hosts":
        try:
            for h in ("g", "a", "b"):
                _ip("netns", "add", self.ns(h))
                self.made.append(self.ns(h))
                _ip("-n", self.ns(h), "link", "set", "lo", "up")
            for i, h in enumerate(("a", "b"), start=1):
                ga, hb = f"{self.tag}g{h}", f"{self.tag}{h}"  # veth names, unique on this machine
                _ip("link", "add", ga, "netns", self.ns("g"), "type", "veth", "peer", "name", hb, "netns", self.ns(h))
                _ip("-n", self.ns("g"), "addr", "add", f"{self.gw(i)}/24", "dev", ga)
                _ip("-n", self.ns(h), "addr", "add", f"10.{self.k}.{i}.2/24", "dev", hb)
                _ip("-n", self.ns("g"), "link", "set", ga, "up")
                _ip("-n", self.ns(h), "link", "set", hb, "up")
        except (RuntimeError, FileNotFoundError, PermissionError) as exc:
            self.__exit__()
            pytest.skip(f"cannot make network namespaces here: {exc}")
        return self

    def __exit__(self, *exc) -> None:
        for n in reversed(self.made):  # deleting a namespace deletes its veth ends
            subprocess.run(["ip", "netns", "del", n], capture_output=True, timeout=30)
        self.made.clear()

    def popen(self, host: str, args: list[str], **kw) -> subprocess.Popen:
        return subprocess.Popen(["ip", "netns", "exec", self.ns(host), sys.executable, *args], cwd=ROOT, **kw)

    def router(self) -> tuple[subprocess.Popen, list[str]]:
        """swarm-router in the ground station's namespace on its two veth addresses: (the process, whose first
        line says it listens; the endpoints, host A's first)."""
        eps = [f"tcp/{self.gw(i)}:7447" for i in (1, 2)]
        return self.popen("g", ["-m", "link.zenoh_router", "--listen", ",".join(eps)], stdout=subprocess.PIPE,
                          text=True), eps


@pytest.mark.timeout(120)
@pytest.mark.skipif(os.geteuid() != 0, reason="network namespaces need root")
def test_two_sitl_hosts_and_a_gcs_host_through_swarm_router(tmp_path):
    spec = load("paper-s1-d1")
    pads = tmp_path / "pads.json"
    pads.write_text(json.dumps(build_plan(spec).spawn_ned_m.tolist()))
    procs: list[subprocess.Popen] = []
    with Hosts() as hosts:
        try:
            router, eps = hosts.router()
            procs.append(router)
            assert router.stdout.readline().startswith("swarm-router: listening on")
            for host, first, count, ep in (("a", 0, 1, eps[0]), ("b", 1, 2, eps[1])):
                procs.append(hosts.popen(host, [
                    "-m", "agents.cli", "-n", str(count), "--sysid-base", str(first + 1), "--index-offset",
                    str(first), "--layout", str(pads), "--speedup", "5", "--personality", "ardupilot",
                    "--quiet", "--duration", "400", "--zenoh", ep, "--group", "hosts"],
                    stdout=open(tmp_path / f"{host}.log", "w"), stderr=subprocess.STDOUT))
            out = tmp_path / "run"
            gcs = hosts.popen("g", ["-m", "gcs.cli", "run", "paper-s1-d1", "--out", str(out), "--no-plots",
                                    "--connect", f"zenoh:hosts@{eps[0]}", "--wait-timeout", "30"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            procs.append(gcs)
            killed = lost = None
            for line in gcs.stdout:  # progress lines once a second, events at once (bounded by the timeout)
                if killed is None and "leader 1 err" in line and float(line.split("t=")[1].split("s")[0]) > 6:
                    killed = time.monotonic()
                    procs[1].send_signal(signal.SIGKILL)
                if killed is not None and "vehicle 1 lost" in line:
                    lost = time.monotonic()
                    break
            _rest, err = gcs.communicate(timeout=90)
        finally:
            for p in reversed(procs):
                stop(p)
    logs = "".join((tmp_path / f"{h}.log").read_text()[-800:] for h in "ab")
    metrics = (out / "metrics.json").read_text() if (out / "metrics.json").exists() else ""
    assert killed is not None and lost is not None, err + metrics + logs
    assert gcs.returncode == 1 and "Traceback" not in err  # a vehicle was lost: not a clean success
    m = json.loads((out / "metrics.json").read_text())
    assert m["lost"] == [1], m["events"]  # no false loss of host B's vehicles
    assert [p["lost"] for p in m["promotions"]] == [1] and m["promotions"][0]["promoted"] in (2, 3), m["events"]
    assert any("phase done" in e for e in m["events"]), m["events"]
    assert lost - killed < 0.050, f"reported lost {1e3 * (lost - killed):.1f} ms after the kill"
    print(f"across namespaces, kill -> lost line: {1e3 * (lost - killed):.1f} ms wall")
