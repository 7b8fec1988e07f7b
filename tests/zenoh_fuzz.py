"""A hostile Zenoh session for the fuzzed flight of tests/test_zenoh_e2e.py: tests/fuzz_attacks.py's attacks, put
on the keys the vehicles and the ground station subscribe to, while the swarm flies.

    python -m tests.zenoh_fuzz ENDPOINT GROUP N_VEHICLES N_HOSTILE SECONDS [ZENOH_CONFIG]

It waits for the ground station's liveliness token and every vehicle's, then for vehicle 1's HEARTBEAT to say
armed (the flight has begun), then puts N_HOSTILE datagrams, half at the vehicles (`VehicleAttack`, each on its
vehicle's `<sysid>/down`) and half at the ground station (`GcsAttack`), evenly over SECONDS of wall time, and
prints one JSON line: what it put by kind, and the refusals each vehicle must count.

The addresses of the in-memory attacks map to keys (`ZenohAttackNet`): a vehicle's address is its own key (`up`
from it, `down` to it), so what GcsAttack forges "from a vehicle's address" goes on that vehicle's `up` key, and
is only what the ground station must refuse (content it refuses, bytes that decode to nothing), as over UDP; the
attacker's own address is a key of no genuine vehicle (phantom sysids 100-109, and keys that are no sysid).
"""
from __future__ import annotations

import json
import sys
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from link.zenoh_transport import KEY_ROOT, ZenohOptions, down_key, open_session, up_key
from tests.fuzz_attacks import GCS, GCS_ATTACKER, VEHICLE_ATTACKER, GcsAttack, VehicleAttack

N_PHANTOM_KEYS = 10
ATTACKER_KEYS = [*(f"{{prefix}}/{s}/up" for s in range(100, 100 + N_PHANTOM_KEYS)), "{prefix}/x/up",
                 "{prefix}/0/up", "{prefix}/251/up"]
"""Where the attacker's own datagrams at the ground station go (no genuine vehicle's key): phantom sysids' keys,
then keys that are no sysid (dropped and counted by the ground station's transport, `bad_keys`)."""


class _Nothing:
    def receive(self, max_datagrams: int = 0) -> list:
        return []


class ZenohAttackNet:
    """The `MemoryNetwork` face the attacks use (`endpoint`, `_deliver`), putting each datagram on a key."""

    def __init__(self, session, group: str) -> None:
        self.session, self.group = session, group
        self.prefix = f"{KEY_ROOT}/{group}"
        self._pubs: dict[str, object] = {}
        self._next = 0
        self.queued: list[tuple[str, bytes]] = []
        import zenoh

        self._block = zenoh.CongestionControl.BLOCK
        self._done = 0
        self.put = {"at_vehicles": 0, "at_gcs_on_genuine_keys": 0, "at_gcs_on_other_keys": 0, "bad_keys": 0}

    def endpoint(self, addr):
        return _Nothing()

    def _publish(self, key: str, data: bytes) -> None:
        self.queued.append((key, data))

    def put_queued(self, n: int) -> None:
        """Put the next `n` datagrams the attacks made (made ahead: a flight at 5x has no CPU to spare)."""
        for key, data in self.queued[self._done:self._done + n]:
            pub = self._pubs.get(key)
            if pub is None:  # BLOCK at every hop (the QoS travels with the sample): counted exactly at the far end
                pub = self._pubs[key] = self.session.declare_publisher(key, congestion_control=self._block)
            pub.put(data)
        self._done += n

    def _deliver(self, data: bytes, src, dst) -> None:
        if dst == GCS:
            if src == GCS_ATTACKER:
                k = self._next % len(ATTACKER_KEYS)
                self._next += 1
                key = ATTACKER_KEYS[k].format(prefix=self.prefix)
                self.put["bad_keys"] += k >= N_PHANTOM_KEYS
                self.put["at_gcs_on_other_keys"] += 1
            else:  # forged from a genuine vehicle's address: its own key
                key = up_key(self.group, src[1])
                self.put["at_gcs_on_genuine_keys"] += 1
        else:
            assert src == VEHICLE_ATTACKER
            key = down_key(self.group, dst[1])
            self.put["at_vehicles"] += 1
        self._publish(key, data)


def _wait_for_flight(session, group: str, n: int, timeout_s: float = 60.0) -> None:
    """Every token (the ground station's, the n vehicles'), then every vehicle's HEARTBEAT armed (as the in-memory
    attacks, the flight's: not its set-up)."""
    import zenoh

    prefix = f"{KEY_ROOT}/{group}"
    tokens = session.liveliness().declare_subscriber(f"{prefix}/**", zenoh.handlers.RingChannel(1024), history=True)
    hb = session.declare_subscriber(f"{prefix}/*/up", zenoh.handlers.RingChannel(1 << 14))
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    alive: set[str] = set()
    armed: set[int] = set()
    want = {f"{prefix}/{s}" for s in range(1, n + 1)}
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            while (s := tokens.try_recv()) is not None:
                (alive.add if s.kind == zenoh.SampleKind.PUT else alive.discard)(str(s.key_expr))
            while (s := hb.try_recv()) is not None:
                for m in parser.parse_buffer(s.payload.to_bytes()) or ():
                    if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                        on = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                        (armed.add if on else armed.discard)(m.get_srcSystem())
            if armed >= set(range(1, n + 1)) and want <= alive and any(k.startswith(f"{prefix}/gcs/") for k in alive):
                return
            time.sleep(0.005)
        raise SystemExit(f"zenoh_fuzz: no armed flight on group {group} within {timeout_s:g} s "
                         f"(tokens {sorted(alive)}, armed {sorted(armed)})")
    finally:
        tokens.undeclare()
        hb.undeclare()


def main(argv: list[str]) -> int:
    endpoint, group, n, n_hostile, seconds = argv[0], argv[1], int(argv[2]), int(argv[3]), float(argv[4])
    session = open_session(ZenohOptions(connect=(endpoint,), config_file=argv[5] if len(argv) > 5 else None))
    try:
        net = ZenohAttackNet(session, group)
        at_gcs = GcsAttack(net, {s: ("veh", s) for s in range(1, n + 1)}, seed=11)
        at_vehicles = VehicleAttack(net, [("veh", s) for s in range(1, n + 1)], seed=21)
        half = n_hostile // 2
        for k in range(100):  # made ahead, interleaved as they will be put
            at_vehicles.send((n_hostile - half) * (k + 1) // 100 - at_vehicles.sent)
            at_gcs.send(half * (k + 1) // 100 - at_gcs.sent)
        _wait_for_flight(session, group, n)
        steps = max(1, int(seconds / 0.005))
        t0 = time.monotonic()
        for k in range(steps):  # evenly over the seconds given, in 5 ms steps of wall time
            net.put_queued(n_hostile * (k + 1) // steps - net._done)
            late = t0 + (k + 1) * 0.005 - time.monotonic()
            if late > 0:
                time.sleep(late)
        print(json.dumps({"sent": at_vehicles.sent + at_gcs.sent, "wall_s": round(time.monotonic() - t0, 2),
                          "put": net.put, "at_vehicles": at_vehicles.by_kind, "at_gcs": at_gcs.by_kind,
                          "expected": at_vehicles.expected}), flush=True)
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
