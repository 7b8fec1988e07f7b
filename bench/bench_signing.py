"""Signing's cost per frame: pymavlink's encode and decode of the setpoint and the telemetry a swarm carries most
(SET_ATTITUDE_TARGET, LOCAL_POSITION_NED), unsigned (the baseline, measured in the same run) and signed
(link.signing: pymavlink's signature on send; our acceptance rules, SHA-256 included, on receive).

Rows: encode (``MAVLink.send``), encode signed (``Signing.send``), decode (``parse_buffer`` of one frame), decode +
verify (``parse_buffer`` + ``Signing.check``), verify alone.  Then the ground station's whole receive path
(``GcsLink.receive`` on an in-memory network: parse, checks, routing) for 100 vehicles' telemetry, unsigned and
signed.  Each figure is the median of REPEATS runs of FRAMES
frames, in CPU microseconds per frame (``time.process_time``: on a shared machine wall time measures the
neighbours); `x unsigned` is the ratio to the unsigned encode or decode of the same message in the same run.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from bench import write_json
from link.signing import Signing, key_from_text, timestamp_at
from link.transport import LastWrite

REPEATS = 5
FRAMES = 20_000
CLOCK = time.process_time
KEY = key_from_text("bench")


def _messages(mav) -> dict[str, object]:
    return {"SET_ATTITUDE_TARGET": mav.set_attitude_target_encode(1000, 1, 1, 7, [0.99, 0.01, 0.02, 0.03], 0.0,
                                                                  0.0, 0.0, 0.55),
            "LOCAL_POSITION_NED": mav.local_position_ned_encode(1000, 1.5, -2.5, -3.0, 0.1, 0.2, -0.05)}


def _median_us(fn, n: int) -> float:
    runs = []
    for _ in range(REPEATS):
        t0 = CLOCK()
        fn(n)
        runs.append((CLOCK() - t0) / n * 1e6)
    return float(np.median(runs))


def measure(frames: int = FRAMES) -> list[dict]:
    rows = []
    t0_unix = 1.75e9
    for name in _messages(mavlink.MAVLink(LastWrite())):
        sink = LastWrite()
        mav = mavlink.MAVLink(sink, srcSystem=1, srcComponent=1)
        msg = _messages(mav)[name]
        tx = Signing(KEY, timestamp=timestamp_at(t0_unix))

        def encode(n):
            for _ in range(n):
                mav.send(msg)

        def encode_signed(n):
            for _ in range(n):
                tx.send(mav, msg)

        mav.send(msg)
        plain = bytes(sink.buf)
        signed_frames = []
        for _ in range(frames):
            tx.send(mav, msg)
            signed_frames.append(bytes(sink.buf))
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True

        def decode(n):
            for _ in range(n):
                parser.parse_buffer(plain)

        holder = {}

        def decode_verify(n):
            rx = Signing(KEY, timestamp=timestamp_at(t0_unix))
            for f in signed_frames[:n]:
                for m in parser.parse_buffer(f):
                    rx.check(m.get_msgbuf(), m.get_msgId())
            holder["rx"] = rx

        def verify(n):
            rx = Signing(KEY, timestamp=timestamp_at(t0_unix))
            for f in signed_frames[:n]:
                rx.check(f)

        enc = _median_us(encode, frames)
        dec = _median_us(decode, frames)
        figures = {"encode": (enc, enc), "encode signed": (_median_us(encode_signed, frames), enc),
                   "decode": (dec, dec), "decode + verify": (_median_us(decode_verify, frames), dec),
                   "verify alone": (_median_us(verify, frames), dec)}
        assert holder["rx"].counters["accepted"] == frames  # every genuine frame accepted: the rules were measured
        for row, (us, base) in figures.items():
            rows.append({"message": name, "operation": row, "us_per_frame": round(us, 3),
                         "x_unsigned": round(us / base, 3), "frame_bytes": len(signed_frames[0]) if "sign" in row
                         or "verify" in row else len(plain)})
    return rows


def measure_gcs_receive(n_vehicles: int = 100, ticks: int = 60) -> list[dict]:
    """GcsLink.receive of `ticks` rounds of 3 frames per vehicle (one datagram each), unsigned and signed."""
    from gcs.link import GcsLink
    from link.transport import MemoryNetwork

    rows = []
    base = None
    for signed in (False, True):
        sinks = [LastWrite() for _ in range(n_vehicles)]
        mavs = [mavlink.MAVLink(s, srcSystem=1 + i, srcComponent=1) for i, s in enumerate(sinks)]
        tx = [Signing(KEY if signed else bytes(32), timestamp=timestamp_at(1.75e9)) for _ in range(n_vehicles)]
        datagrams = []
        for k in range(ticks):
            for i, mav in enumerate(mavs):
                frames = b""
                for msg in (mav.local_position_ned_encode(k, 1.0, 2.0, -3.0, 0.1, 0.2, 0.0),
                            mav.attitude_encode(k, 0.01, 0.02, 0.03, 0.0, 0.0, 0.0),
                            mav.heartbeat_encode(2, 3, 0x89, 4, 4)):
                    tx[i].send(mav, msg)
                    frames += bytes(sinks[i].buf)
                datagrams.append((frames, i))
        runs = []
        for _ in range(REPEATS):
            net = MemoryNetwork()
            link = GcsLink.open(["mem:gcs:14550"], network=net,
                                signing=Signing(KEY, timestamp=timestamp_at(1.75e9)) if signed else None)
            senders = [net.endpoint(("veh", 18570 + i)) for i in range(n_vehicles)]
            n = 0
            t0 = CLOCK()
            for j in range(0, len(datagrams), n_vehicles):
                for frames, i in datagrams[j:j + n_vehicles]:
                    senders[i].send(frames, ("gcs", 14550))
                n += len(link.receive())
            runs.append((CLOCK() - t0) / n * 1e6)
            assert n == 3 * n_vehicles * ticks and link.counters.refused["signing"] == 0
            link.close()
        us = float(np.median(runs))
        base = base or us
        rows.append({"message": f"{n_vehicles} vehicles' telemetry", "operation": "GcsLink.receive"
                     + (" signed" if signed else ""), "us_per_frame": round(us, 3), "x_unsigned": round(us / base, 3),
                     "frame_bytes": 0})
    return rows


def table(rows: list[dict]) -> str:
    out = [f"{'message':<26} {'operation':<22} {'us/frame':>9} {'x unsigned':>10} {'bytes':>6}"]
    for r in rows:
        out.append(f"{r['message']:<26} {r['operation']:<22} {r['us_per_frame']:9.2f} {r['x_unsigned']:10.2f} "
                   f"{r['frame_bytes'] or '':>6}")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bench_signing")
    p.add_argument("--out", type=Path, default=Path("bench/results/signing.json"))
    p.add_argument("--frames", type=int, default=FRAMES)
    args = p.parse_args(argv)
    rows = measure(args.frames) + measure_gcs_receive()
    print(table(rows))
    write_json(args.out, {"repeats": REPEATS, "frames": args.frames, "clock": "process_time", "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
