"""While the firmware initialises: HEARTBEATs at 1 Hz and a refusal for every command, as a booting autopilot.

`swarm-sitl` binds its sockets first and then imports and builds the swarm (flight/ pulls in python-control,
scipy.signal and matplotlib: seconds on a loaded machine).  A real autopilot heartbeats from the moment it starts,
so a `BootResponder` thread does that meanwhile: every vehicle sends a HEARTBEAT (system_status
MAV_STATE_BOOT) once a second to the ground station and to every peer heard from, and answers each
COMMAND_LONG / COMMAND_INT addressed to it with COMMAND_ACK TEMPORARILY_REJECTED, so that a ground station
neither declares the vehicle lost (MAVSDK: after 3 s without a HEARTBEAT) nor waits on a silent socket.  Every
other message is kept (at most `MAX_HELD` per vehicle, the rest counted and dropped) and handed, with the peers
heard, to the firmware when it starts (`SwarmSitl.take_over_boot`): a PARAM_REQUEST_LIST sent during boot is
answered once the firmware runs, as it was when such messages waited in the socket buffer.

With signing on (`signings`), what it sends is signed and what it receives must pass the vehicle's signing rules
first (the same `link.signing.Signing` the firmware then takes over): a refused frame is neither answered nor
kept, nor does its sender become a peer.

This is I/O with a wall-clock period; it runs only in the CLI, between binding and the first swarm step.
"""
from __future__ import annotations

import threading
import time
from typing import Callable, Sequence

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from link.signing import Signing
from link.transport import Address, DatagramTransport

HEARTBEAT_PERIOD_S = 1.0
POLL_S = 0.02
MAX_HELD = 1000
MAX_PEERS = 64


class BootResponder:
    """Heartbeats and command refusals for `transports[i]` (vehicle sysid `sysids[i]`) until `stop()`."""

    def __init__(self, transports: Sequence[DatagramTransport], autopilots: Sequence[int],
                 custom_modes: Sequence[int], sysids: Sequence[int], gcs: Address | None,
                 clock: Callable[[], float] = time.monotonic,
                 signings: Sequence[Signing | None] | None = None) -> None:
        self._clock = clock
        self._signings = [s if s is not None else Signing() for s in (signings or [None] * len(sysids))]
        self._transports = list(transports)
        self._sysids = list(sysids)
        self._gcs = gcs
        self._encoders = [mavlink.MAVLink(None, srcSystem=s, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1)
                          for s in sysids]
        self._parsers = [mavlink.MAVLink(None) for _ in sysids]
        for p in self._parsers:
            p.robust_parsing = True
        self._heartbeats = [mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, ap, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, cm, mavlink.MAV_STATE_BOOT, 3)
            for ap, cm in zip(autopilots, custom_modes)]
        self.peers: list[dict[Address, None]] = [{} for _ in sysids]
        """Per vehicle: the addresses that sent a valid frame during boot (insertion-ordered)."""
        self.held: list[list[tuple[mavlink.MAVLink_message, Address]]] = [[] for _ in sysids]
        """Per vehicle: the messages other than commands, for the firmware to act on when it starts."""
        self.rejected_commands = 0
        self.dropped = 0
        self.heartbeats_sent = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> "BootResponder":
        self.beat()  # the first HEARTBEAT at once, before the thread is even scheduled
        self._thread = threading.Thread(target=self._run, name="swarm-sitl-boot", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def beat(self) -> None:
        for i, t in enumerate(self._transports):
            for addr in self._destinations(i):
                t.send(self._signings[i].pack(self._encoders[i], self._heartbeats[i]), addr)
                self.heartbeats_sent += 1

    def _destinations(self, i: int) -> list[Address]:
        connected = getattr(self._transports[i], "connected_peers", None)
        if connected is not None:  # a byte stream (TCP, serial): whoever is connected now
            return connected()
        out = [] if self._gcs is None else [self._gcs]
        return out + [a for a in self.peers[i] if a != self._gcs]

    def poll(self) -> None:
        """Read every vehicle's socket once: refuse commands, keep the rest (bounded)."""
        for i, t in enumerate(self._transports):
            for data, addr in t.receive(256):
                try:
                    msgs = self._parsers[i].parse_buffer(data) or ()
                except Exception:  # noqa: BLE001 - garbage during boot is dropped like any other time
                    msgs = ()
                for msg in msgs:
                    if msg.get_type() == "BAD_DATA":
                        continue
                    sig = self._signings[i]
                    if sig.active and not sig.check(msg.get_msgbuf(), msg.get_msgId()).ok:
                        self.dropped += 1
                        continue
                    if addr in self.peers[i] or len(self.peers[i]) < MAX_PEERS:
                        self.peers[i].setdefault(addr, None)
                    if msg.get_type() in ("COMMAND_LONG", "COMMAND_INT") \
                            and msg.target_system in (0, self._sysids[i]) \
                            and msg.target_component in (0, mavlink.MAV_COMP_ID_AUTOPILOT1):
                        ack = mavlink.MAVLink_command_ack_message(
                            msg.command, mavlink.MAV_RESULT_TEMPORARILY_REJECTED, 0, 0, msg.get_srcSystem(),
                            msg.get_srcComponent())
                        t.send(self._signings[i].pack(self._encoders[i], ack), addr)
                        self.rejected_commands += 1
                    elif len(self.held[i]) < MAX_HELD:
                        self.held[i].append((msg, addr))
                    else:
                        self.dropped += 1

    def _run(self) -> None:
        next_beat = self._clock() + HEARTBEAT_PERIOD_S
        while not self._stop.wait(POLL_S):
            self.poll()
            now = self._clock()
            if now >= next_beat:
                next_beat = max(next_beat + HEARTBEAT_PERIOD_S, now + 0.5 * HEARTBEAT_PERIOD_S)
                self.beat()
