"""Signing over real UDP: swarm-sitl (its own process, --signing-key) and swarm-gcs run (--signing-key) fly a
signed paper-s1; a ground station with the wrong key first gets nothing accepted and exits non-zero with one
clear line within its discovery timeout; the vehicles persist their signing timestamps at exit."""
from __future__ import annotations

import json
import os
import time

import pytest

from gcs.cli import main
from link.signing import key_from_text, load_state, timestamp_at
from link.transport import free_udp_port
from tests.test_gcs_e2e import check_thresholds, paper_s1_checks, start_sitl
from tests.processes import stop

pytestmark = pytest.mark.network


@pytest.mark.timeout(150)
def test_signed_paper_s1_over_udp_and_a_wrong_key_gets_nothing(tmp_path, capsys):
    key, wrong = tmp_path / "swarm.key", tmp_path / "wrong.key"
    key.write_text("a passphrase for the swarm\n")
    wrong.write_text(os.urandom(32).hex() + "\n")
    gcs_port = free_udp_port()
    t_start = time.time()
    # 3x, not the e2e tests' 5x: this test is about signing; a slower pace leaves a loaded host more headroom
    sitl = start_sitl(tmp_path, "paper-s1", gcs_port, 3.0, "ardupilot", ("--signing-key", str(key)))
    connect = ["--connect", f"udpin:127.0.0.1:{gcs_port}", "--quiet", "--no-plots"]
    try:
        code = main(["run", "paper-s1", "--out", str(tmp_path / "wrong"), *connect, "--wait-timeout", "4",
                     "--signing-key", str(wrong)])
        err = capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.startswith("swarm-gcs: error:")]
        assert code == 1 and len(lines) == 1, err
        assert "no vehicle heard" in lines[0] and "signing refused" in lines[0] and "bad_signature" in lines[0]
        assert "a wrong key?" in lines[0]
        assert not (tmp_path / "wrong" / "flight.tlog").exists()  # nothing accepted, nothing committed
        # `swarm-gcs watch` of the signed swarm: with the wrong key it shows nothing and says what it refused,
        # with the right one every vehicle (1.5 wall seconds each, listen-only)
        watch = ["watch", "--connect", f"udpin:127.0.0.1:{gcs_port}", "--web", "127.0.0.1:0", "--duration", "1.5"]
        for k, heard in ((wrong, 0), (key, 3)):
            assert main([*watch, "--signing-key", str(k)]) == 0
            text = capsys.readouterr().out
            assert f"watch: {heard} vehicles heard" in text, text
            assert ("refused 0 " in text) == (heard == 3) and "signing: on (key " in text, text

        out = tmp_path / "run"
        code = main(["run", "paper-s1", "--out", str(out), *connect, "--wait-timeout", "30",
                     "--signing-key", str(key)])
        text = capsys.readouterr()
    finally:
        stop(sitl)
    m = json.loads((out / "metrics.json").read_text())
    assert code == 0, text.err + (tmp_path / "sitl.log").read_text()[-2000:]
    assert m["outcome"] == "COMPLETE"
    sig = m["signing"]
    assert sig["active"] and sig["signed_vehicles"] == [1, 2, 3] and sig["accepted"] > 1000
    assert sig["rejected"] == 0  # the boot HEARTBEATs are signed too
    assert "signing: on (key " in text.out
    check_thresholds(m, out / "flight.tlog", paper_s1_checks(m))
    # every frame in the tlog is signed (the 13-byte block after the CRC: incompat flag 0x01)
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(out / "flight.tlog"))
    n = unsigned = 0
    while (msg := log.recv_match()) is not None:
        n += 1
        unsigned += not msg.get_msgbuf()[2] & 1
    log.close()
    assert n > 1000 and unsigned == 0
    # SIGTERM: the vehicles saved their timestamps next to the key (reloaded + 60 s at the next start)
    state = load_state(tmp_path / "swarm.key.state.json")
    assert sorted(state) == [1, 2, 3]
    for e in state.values():
        assert timestamp_at(t_start) <= e["timestamp"] <= timestamp_at(time.time()) + 10**6
        assert "key" not in e  # the key file's key is not copied into the state
        assert e["clean"]  # saved at exit (SIGTERM): the next start resumes + 1
    assert os.stat(tmp_path / "swarm.key.state.json").st_mode & 0o077 == 0
    assert key_from_text("a passphrase for the swarm") not in (tmp_path / "swarm.key.state.json").read_bytes()
