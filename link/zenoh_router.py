"""``swarm-router``: a Zenoh router (a session in router mode from the eclipse-zenoh package) for swarms whose
SITL hosts and ground stations do not reach each other directly.  The stock ``zenohd`` does the same job
(docs/architecture.md says how); this one needs nothing but the Python package.

    swarm-router --listen tcp/127.0.0.1:7447            # the default; listen on a host's address to serve others
    swarm-router --listen tls/0.0.0.0:7448 --zenoh-config tls.json5

It prints one line once it listens and runs until SIGINT or SIGTERM, then closes its session and exits 0;
a listener it cannot open is a one-line error and exit 1.  Multicast scouting stays off.
"""
from __future__ import annotations

import argparse
import signal
import sys

from link.transport import TransportError
from link.zenoh_transport import ZenohOptions, open_session, parse_endpoints

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        self.exit(2, f"swarm-router: error: {message}\n")


def make_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="swarm-router", description="A Zenoh router for QuadSwarm (multicast scouting off).")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help=f"endpoint(s) to listen on, comma-separated or repeated (default {DEFAULT_LISTEN})")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="other routers to connect to (a router mesh across sites)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE", help="a Zenoh JSON5 config (TLS, ACL, ...)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = make_parser().parse_args(argv)
    try:
        listen = tuple(e for text in (args.listen or ([] if args.zenoh_config else [DEFAULT_LISTEN]))
                       for e in parse_endpoints(text))
        connect = tuple(e for text in args.connect for e in parse_endpoints(text))
    except TransportError as exc:
        print(f"swarm-router: error: {exc}", file=sys.stderr)
        return 2
    # Block SIGINT/SIGTERM before Zenoh starts its threads (they inherit the mask), then wait for one here.
    sigs = {signal.SIGINT, signal.SIGTERM}
    old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    session = None
    try:
        try:
            session = open_session(ZenohOptions(connect=connect, listen=listen, mode="router",
                                                config_file=args.zenoh_config))
        except TransportError as exc:
            print(f"swarm-router: error: {exc}", file=sys.stderr)
            return 1
        print(f"swarm-router: listening on {', '.join(listen) or '(config)'}"
              + (f", connected to {', '.join(connect)}" if connect else "") + f" (zid {session.zid()})",
              flush=True)
        signal.sigwait(sigs)
    finally:
        if session is not None:
            session.close()
        signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)
    return 0


if __name__ == "__main__":
    sys.exit(main())
