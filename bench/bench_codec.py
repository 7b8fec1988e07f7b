"""The batch MAVLink codec (link.batch_codec) against pymavlink's per-message path, measured in the same run.

Encode: one telemetry tick of N vehicles - LOCAL_POSITION_NED, ATTITUDE_QUATERNION, ATTITUDE, SERVO_OUTPUT_RAW
per vehicle (4N frames) - by ``FleetEncoder.encode`` (split into each vehicle's bytes, as a SITL would send them)
against N pymavlink ``MAVLink`` objects' ``*_encode`` + ``send``; then the GCS's SET_ATTITUDE_TARGET to N vehicles.
Decode: a buffer of one tick of the GCS's hot telemetry from N vehicles (LOCAL_POSITION_NED, ATTITUDE_QUATERNION,
SERVO_OUTPUT_RAW, HEARTBEAT: 4N frames) by ``decode_buffer`` against pymavlink's ``parse_buffer``.
The frame walks (link/framing.py), on the same tick as N datagrams (one per vehicle, its four frames and an
ATTITUDE): the GCS's whole batch decode of a poll (``gcs.link.decode_batch``: the walk, the batch, the pymavlink
objects) against ``decode_datagram`` of each datagram (pymavlink, what the GCS does below 24 datagrams); the
bridge's ``FrameSplitter`` (CRC checked, sysid and target read) of each datagram, and of the same bytes as a
stream cut into 100-byte samples, against pymavlink's ``parse_buffer`` of each.

Each figure is the median of REPEATS runs, in CPU microseconds (``time.process_time``: on a shared machine wall
time measures the neighbours) per frame; `x pymavlink` is pymavlink's time over the batch codec's for the same
frames in the same run (above 1: the batch codec is faster).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from bench import write_json
from gcs.link import decode_batch, decode_datagram
from link.batch_codec import LAYOUTS, FleetEncoder, decode_buffer
from link.bridge import FRAME_FAULTS, FrameSplitter, _crc_function, _dialect_table
from link.counts import Counts
from link.transport import LastWrite

REPEATS = 5
SIZES = (3, 100, 250, 1000)
CLOCK = time.process_time
TELEMETRY = ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "ATTITUDE", "SERVO_OUTPUT_RAW")
GCS_HOT = ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "SERVO_OUTPUT_RAW", "HEARTBEAT")


def _fields(name: str, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Plausible values: floats of order one, integers in their field's range (PWM-like for servos)."""
    layout = LAYOUTS[name]
    out = {}
    for f in layout.fields:
        ftype = layout.dtype.fields[f][0]
        shape = (n,) + ftype.shape
        if ftype.base.kind == "f":
            out[f] = rng.normal(size=shape)
        else:
            hi = min(int(np.iinfo(ftype.base).max), 2000)
            out[f] = rng.integers(0, hi + 1, size=shape)
    return out


def _records(fields: dict[str, np.ndarray], i: int, klass) -> list:
    return [fields[f][i].tolist() for f in klass.fieldnames]


def _median_us(fn, frames: int) -> float:
    runs = []
    for _ in range(REPEATS):
        t0 = CLOCK()
        fn()
        runs.append((CLOCK() - t0) / frames * 1e6)
    return float(np.median(runs))


def measure_encode(n: int, names: tuple[str, ...], rng: np.random.Generator) -> dict:
    fields = {name: _fields(name, n, rng) for name in names}
    enc = FleetEncoder(np.arange(1, n + 1) % 256, 1)
    sinks = [LastWrite() for _ in range(n)]
    mavs = [mavlink.MAVLink(s, srcSystem=(i + 1) % 256, srcComponent=1) for i, s in enumerate(sinks)]
    klasses = {name: mavlink.mavlink_map[LAYOUTS[name].msgid] for name in names}
    args = {name: [_records(fields[name], i, klasses[name]) for i in range(n)] for name in names}

    def batch():
        for name in names:
            enc.encode(name, **fields[name]).split()

    def pymav():
        for name in names:
            klass = klasses[name]
            for mav, a in zip(mavs, args[name]):
                mav.send(klass(*a))

    return _row(n, len(names) * n, batch, pymav)


def measure_decode(n: int, rng: np.random.Generator) -> dict:
    enc = FleetEncoder(np.arange(1, n + 1) % 256, 1)
    buf = b"".join(enc.encode(name, **_fields(name, n, rng)).data for name in GCS_HOT)
    parser = mavlink.MAVLink(None)
    frames = 4 * n
    got = decode_buffer(buf)
    assert got.count() == frames and got.rest == b""             # every frame decoded: the codec was measured
    assert len(parser.parse_buffer(buf)) == frames
    return _row(n, frames, lambda: decode_buffer(buf), lambda: parser.parse_buffer(buf))


def _tick_datagrams(n: int, rng: np.random.Generator) -> list[bytes]:
    enc = FleetEncoder(np.arange(1, n + 1) % 256, 1)
    per = [enc.encode(name, **_fields(name, n, rng)).split() for name in GCS_HOT + ("ATTITUDE",)]
    return [b"".join(p[i] for p in per) for i in range(n)]


def measure_walk_gcs(n: int, rng: np.random.Generator) -> dict:
    datagrams = _tick_datagrams(n, rng)
    parser = mavlink.MAVLink(None)
    frames = 5 * n
    got = decode_batch(datagrams, parser)
    assert all(m is not None and len(m) == 5 for m in got)      # every datagram taken by the batch: it was measured
    return _row(n, frames, lambda: decode_batch(datagrams, parser),
                lambda: [decode_datagram(parser, d) for d in datagrams])


def measure_walk_bridge(n: int, rng: np.random.Generator, stream: bool) -> dict:
    datagrams = _tick_datagrams(n, rng)
    if stream:
        buf = b"".join(datagrams)
        datagrams = [buf[i:i + 100] for i in range(0, len(buf), 100)]
    splitter = FrameSplitter(_dialect_table(), _crc_function(), Counts(FRAME_FAULTS), stream=stream)
    parser = mavlink.MAVLink(None)
    frames = 5 * n
    assert sum(len(splitter.split(d)) for d in datagrams) == frames and splitter.counts.total == 0
    return _row(n, frames, lambda: [splitter.split(d) for d in datagrams],
                lambda: [parser.parse_buffer(d) for d in datagrams])


def _row(n: int, frames: int, batch, pymav) -> dict:
    batch_us = _median_us(batch, frames)
    pymav_us = _median_us(pymav, frames)
    return {"vehicles": n, "frames": frames, "batch_us_per_frame": round(batch_us, 3),
            "pymavlink_us_per_frame": round(pymav_us, 3), "batch_frames_per_s": round(1e6 / batch_us),
            "pymavlink_frames_per_s": round(1e6 / pymav_us), "x_pymavlink": round(pymav_us / batch_us, 2)}


def measure(sizes=SIZES) -> dict:
    rng = np.random.default_rng(13)
    return {"encode telemetry": [measure_encode(n, TELEMETRY, rng) for n in sizes],
            "encode SET_ATTITUDE_TARGET": [measure_encode(n, ("SET_ATTITUDE_TARGET",), rng) for n in sizes],
            "decode GCS hot": [measure_decode(n, rng) for n in sizes],
            "walk: GCS decode_batch": [measure_walk_gcs(n, rng) for n in sizes],
            "walk: bridge datagrams": [measure_walk_bridge(n, rng, False) for n in sizes],
            "walk: bridge stream": [measure_walk_bridge(n, rng, True) for n in sizes]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bench_codec")
    p.add_argument("--out", type=Path, default=Path("bench/results/codec.json"))
    args = p.parse_args(argv)
    result = measure()
    print(f"{'operation':28s} {'N':>5s} {'batch us/frame':>15s} {'pymavlink us/frame':>19s} "
          f"{'batch frames/s':>15s} {'x pymavlink':>12s}")
    for op, rows in result.items():
        for r in rows:
            print(f"{op:28s} {r['vehicles']:5d} {r['batch_us_per_frame']:15.2f} {r['pymavlink_us_per_frame']:19.2f} "
                  f"{r['batch_frames_per_s']:15d} {r['x_pymavlink']:12.2f}")
    write_json(args.out, {"unit": "CPU us per frame, median of %d runs" % REPEATS, "results": result})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
