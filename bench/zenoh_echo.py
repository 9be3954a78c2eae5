"""A bare zenoh echo queryable in its own process: the baseline of ``bench/service_zenoh.py``.

It opens a session from the same :class:`~service.settings.ZenohSettings` the
service uses (peer, one explicit ``tcp/127.0.0.1:PORT`` listen endpoint,
multicast scouting off, the same ``queue_size``), declares one queryable with a
bounded ``FifoChannel`` drained by one worker thread (the service's threading
model) and answers every query with its own payload, encoding
``application/json`` as the service does.  Nothing else: no parsing, no model,
no telemetry.  It runs until SIGTERM or SIGINT.

By default the worker blocks on the channel (the bare baseline); with
``--poll-us N`` it polls first like the service's query workers
(:class:`service.channel_poll.PollingReceiver`), so the benchmark can show what
polling alone gives a worker that does nothing.

``python -m bench.zenoh_echo --listen tcp/127.0.0.1:PORT [--key bench/echo] [--poll-us 0]``
"""

from __future__ import annotations

import argparse
import signal
import threading
from types import FrameType

import zenoh

from service.channel_poll import PollingReceiver
from service.settings import ZenohSettings
from service.zenoh_config import build_config

DEFAULT_KEY = "bench/echo"
_JSON = zenoh.Encoding.APPLICATION_JSON


def serve(channel: zenoh.handlers.Handler[zenoh.Query], poll_s: float = 0.0) -> None:
    """Answer each query with its payload until the queryable's channel is closed (polling ``poll_s`` first)."""
    receiver = PollingReceiver(channel, poll_s)
    while True:
        try:
            (query,) = receiver.take(1)
        except zenoh.ZError:
            return
        with query:
            payload = query.payload
            query.reply(query.key_expr, payload.to_bytes() if payload is not None else b"", encoding=_JSON)


def main(argv: list[str] | None = None) -> int:
    """Serve the echo queryable on ``--listen`` until SIGTERM/SIGINT."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--listen", required=True, help="zenoh listen endpoint, tcp/127.0.0.1:PORT")
    parser.add_argument("--key", default=DEFAULT_KEY, help=f"key expression answered (default {DEFAULT_KEY})")
    parser.add_argument("--poll-us", type=int, default=0, help="poll the channel this long before blocking (default 0)")
    args = parser.parse_args(argv)
    settings = ZenohSettings(listen=[args.listen], multicast_scouting=False)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    with zenoh.open(build_config(settings)) as session:
        queryable = session.declare_queryable(args.key, zenoh.handlers.FifoChannel(settings.queue_size))
        worker = threading.Thread(target=serve, args=(queryable.handler, args.poll_us / 1e6), name="echo", daemon=True)
        worker.start()
        while not stop.wait(0.2):
            pass
        queryable.undeclare()
        worker.join(5)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
