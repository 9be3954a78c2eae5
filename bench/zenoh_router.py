"""A zenoh session in router mode in its own process: the stand-in for the zenoh router image in benchmarks.

It listens on one explicit loopback endpoint, never scouts by multicast, and
routes until SIGTERM or SIGINT.  The fleet benchmark (:mod:`bench.fleet`) runs
its replicas and its robots as zenoh clients of it, as the scaled compose setup
does with the real router.

``python -m bench.zenoh_router --listen tcp/127.0.0.1:PORT``
"""

from __future__ import annotations

import argparse
import signal
import threading
from types import FrameType

import zenoh

from service.settings import ZenohSettings
from service.zenoh_config import build_config


def main(argv: list[str] | None = None) -> int:
    """Route on ``--listen`` until SIGTERM/SIGINT."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--listen", required=True, help="zenoh listen endpoint, tcp/127.0.0.1:PORT")
    args = parser.parse_args(argv)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    settings = ZenohSettings(mode="router", listen=[args.listen], multicast_scouting=False)
    with zenoh.open(build_config(settings)):
        print(f"zenoh router on {args.listen}", flush=True)
        while not stop.wait(0.2):
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
