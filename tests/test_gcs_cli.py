"""swarm-gcs bad input: every mistake ends with one line on stderr and a non-zero exit code, never a traceback."""
from __future__ import annotations

import socket

import pytest

from gcs.cli import main


def one_line_error(capsys, code: int, fragment: str) -> str:
    err = capsys.readouterr().err.strip()
    assert code != 0
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("swarm-gcs: error: ")
    assert fragment in lines[0], lines[0]
    return lines[0]


def closed_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.timeout(20)
def test_usage_errors(capsys, tmp_path):
    one_line_error(capsys, main([]), "a command is required")
    one_line_error(capsys, main(["fly"]), "invalid choice")
    one_line_error(capsys, main(["run", "paper-s1"]), "--out")
    one_line_error(capsys, main(["run", "paper-s1", "--out", str(tmp_path), "--rate", "500"]), "--rate")
    one_line_error(capsys, main(["run", "paper-s1", "--out", str(tmp_path), "--connect", "tcp:1.2.3.4:0"]),
                   "bad connection")


@pytest.mark.timeout(20)
def test_scenario_errors(capsys, tmp_path):
    assert one_line_error(capsys, main(["run", "paper-s9", "--out", str(tmp_path)]), "unknown scenario")
    bad = tmp_path / "bad.toml"
    bad.write_text("n_vehicles = [3\nshape = 'triangle'\n")
    one_line_error(capsys, main(["run", str(bad), "--out", str(tmp_path / "o")]), "not valid TOML")
    wrong = tmp_path / "wrong.toml"
    wrong.write_text("base = 'paper-s1'\nshape = 'hexagon'\n")
    one_line_error(capsys, main(["run", str(wrong), "--out", str(tmp_path / "o")]), "unknown shape")
    one_line_error(capsys, main(["run", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")]),
                   "does not exist")


@pytest.mark.timeout(20)
def test_link_errors(capsys, tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        one_line_error(capsys, main(["run", "paper-s1", "--out", str(tmp_path), "--connect",
                                     f"udpin:127.0.0.1:{port}"]), "cannot bind")
    one_line_error(capsys, main(["run", "paper-s1", "--out", str(tmp_path), "--connect",
                                 "udpout:no-such-host.invalid:14550"]), "cannot resolve")


@pytest.mark.timeout(20)
def test_no_vehicle_and_unreachable_address(capsys, tmp_path):
    # nobody sends to our udpin port
    one_line_error(capsys, main(["run", "paper-s1", "--out", str(tmp_path / "a"), "--quiet", "--connect",
                                 f"udpin:127.0.0.1:{closed_udp_port()}", "--wait-timeout", "1"]),
                   "no vehicle heard")
    # a udpout address with nothing listening (the kernel answers port unreachable)
    one_line_error(capsys, main(["run", "paper-s1", "--out", str(tmp_path / "b"), "--quiet", "--connect",
                                 f"udpout:127.0.0.1:{closed_udp_port()}", "--wait-timeout", "1.5"]),
                   "no vehicle heard")


@pytest.mark.timeout(30)
def test_fewer_vehicles_than_the_scenario_needs(capsys, tmp_path):
    """Two vehicles of the real firmware (agents.SwarmSitl, no GCS address: they answer who talks to them) reached
    by udpout; paper-s1 needs three."""
    import threading

    from agents.personality import PERSONALITIES
    from agents.swarm import SwarmConfig, SwarmSitl, build_specs
    from link.transport import UdpTransport

    specs = build_specs(2, [PERSONALITIES["ardupilot"]], 1, lambda i: UdpTransport(("127.0.0.1", 0)))
    swarm = SwarmSitl(specs, config=SwarmConfig(gcs_address=None), log=lambda line: None)
    stop = threading.Event()
    period_s = 1.0 / swarm.config.control_hz

    def serve() -> None:  # the vehicles' side, paced at their control rate; bounded by the test's timeout
        while not stop.wait(period_s):
            swarm.step()

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        args = ["run", "paper-s1", "--out", str(tmp_path), "--quiet", "--wait-timeout", "2"]
        for s in specs:
            args += ["--connect", f"udpout:127.0.0.1:{s.transport.local_address[1]}"]
        code = main(args)
    finally:
        stop.set()
        th.join(timeout=5)
        swarm.close()
    one_line_error(capsys, code, "needs 3 vehicles, found 2 (sysids 1, 2)")
