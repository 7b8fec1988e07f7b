"""A bench helper (bench_netns): one Zenoh session in client mode that prints, for every liveliness token of a
group that goes away, the monotonic time it was seen and the token's key, one line each, until killed.  Run in
the ground station's namespace beside it, it times the Zenoh part of a loss (the kill to the token's DELETE
here) apart from the ground station's (the DELETE to its "lost" line).  CLOCK_MONOTONIC is the kernel's, the
same in every network namespace.

    python -m bench.liveliness_watch ENDPOINT GROUP
"""
from __future__ import annotations

import signal
import sys
import time


def main(argv: list[str] | None = None) -> int:
    import zenoh

    from link.zenoh_transport import ZenohOptions, group_prefix, open_session

    endpoint, group = (argv if argv is not None else sys.argv[1:])[:2]
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(True))  # (the session is closed on the way out)
    session = open_session(ZenohOptions(connect=(endpoint,), mode="client"))
    try:
        sub = session.liveliness().declare_subscriber(f"{group_prefix(group)}/*", zenoh.handlers.FifoChannel(4096))
        print("watching", flush=True)
        delete = zenoh.SampleKind.DELETE
        while not stopping:  # a process of its own, polled every 0.2 ms: the times are Zenoh's, not a busy loop's
            sample = sub.try_recv()
            if sample is None:
                time.sleep(0.0002)
            elif sample.kind == delete:
                print(f"{time.monotonic():.6f} {sample.key_expr}", flush=True)
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        session.close()


if __name__ == "__main__":
    raise SystemExit(main())
