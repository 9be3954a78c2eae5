"""What the client subcommands share: connection options, bearing parsing, error printing.

Each subcommand talks to the service over HTTP (``--url``, default
``$BEARLOC_URL`` or ``http://127.0.0.1:8000``) or, with ``--zenoh ENDPOINT``,
over zenoh, about the service's default site or, with ``--site ID``, that
site.  Bearings are given one per landmark in the site's order
(``-1.86 null 1.28 1.86``) or by landmark id (``tag-3=0.71 tag-5=-1.2``, the
ids left out unseen).  A refused request prints the server's reason and exits
1; a service that cannot be reached exits 3.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable
from typing import Protocol

from service import wire
from service.commands.arg_types import float_in

from .errors import BearlocClientError, InvalidInputError, ServiceError, TransportError
from .http import DEFAULT_URL, HttpClient
from .queries import BearingsArg
from .zenoh_client import ZenohClient

#: words accepted for an unseen landmark (not ``nan``: NaN is refused everywhere, an unseen landmark is ``null``)
UNSEEN_WORDS = frozenset({"null", "none", "-", "x"})


class QueryClient(Protocol):
    """The part of :class:`HttpClient` and :class:`ZenohClient` the subcommands use."""

    def localize(
        self,
        bearings: BearingsArg,
        unit: wire.Unit = ...,
        metric: wire.Metric = ...,
        robot_id: str | None = ...,
        frame: wire.Frame = ...,
    ) -> wire.Estimate: ...

    def distance(self, a: BearingsArg, b: BearingsArg, unit: wire.Unit = ...) -> wire.DistanceAnswer: ...

    def models(self) -> wire.ModelList: ...

    def close(self) -> None: ...


def add_connection_arguments(parser: argparse.ArgumentParser) -> None:
    """``--url``, ``--api-key``, ``--zenoh``, ``--prefix``, ``--site``, ``--timeout``, ``--json``."""
    parser.add_argument(
        "--url",
        default=os.environ.get("BEARLOC_URL", DEFAULT_URL),
        help=f"service URL (default $BEARLOC_URL or {DEFAULT_URL})",
    )
    parser.add_argument(
        "--api-key", default=os.environ.get("BEARLOC_API_KEY"), help="bearer key (default $BEARLOC_API_KEY)"
    )
    parser.add_argument(
        "--zenoh", metavar="ENDPOINT", default=None, help="ask over zenoh instead, e.g. tcp/127.0.0.1:7447"
    )
    parser.add_argument(
        "--prefix", default=wire.DEFAULT_PREFIX, help="zenoh key prefix of the service (default bearloc; with --zenoh)"
    )
    parser.add_argument(
        "--site",
        metavar="ID",
        default=None,
        help="the site to ask about (routes /sites/ID/..., keys PREFIX/sites/ID/...; default: the service's default)",
    )
    parser.add_argument(
        "--timeout", type=float_in(0, low_open=True), default=10.0, help="seconds to wait for an answer (default 10)"
    )
    parser.add_argument("--json", action="store_true", help="print the answer as the service's JSON document")


def parse_bearing(text: str) -> float | None:
    """One bearing from the command line; ``null``/``none``/``-``/``x`` mean "landmark not seen"; NaN and
    infinities are refused (``ValueError``) as the service refuses them."""
    if text.strip().lower() in UNSEEN_WORDS:
        return None
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{text!r} is not a finite number")
    return value


def bearing_list(texts: list[str]) -> list[float | None]:
    """Parse every bearing; raises ``ValueError`` naming the one that is not a number."""
    out: list[float | None] = []
    for i, t in enumerate(texts):
        try:
            out.append(parse_bearing(t))
        except ValueError:
            raise ValueError(
                f"bearing {i + 1} ({t!r}) is not a finite number (use null for an unseen landmark)"
            ) from None
    return out


def bearings_arg(texts: list[str]) -> list[float | None] | dict[str, float | None]:
    """The bearings of the command line: every word a bearing (a list in the site's landmark order), or every
    word ``ID=BEARING`` (a dict by landmark id, ids left out unseen).  ``ValueError`` names the word at fault:
    a number that is not one, the two forms mixed, an id given twice."""
    named = ["=" in t for t in texts]
    if not any(named):
        return bearing_list(texts)
    if not all(named):
        odd = texts[named.index(False)]
        raise ValueError(f"give every bearing as ID=BEARING or none of them ({odd!r} has no landmark id)")
    out: dict[str, float | None] = {}
    for t in texts:
        key, _, value = t.partition("=")
        if key in out:
            raise ValueError(f"landmark {key!r} is given twice")
        try:
            out[key] = parse_bearing(value)
        except ValueError:
            raise ValueError(
                f"bearing of {key!r} ({value!r}) is not a finite number (use null for an unseen landmark)"
            ) from None
    return out


def open_client(args: argparse.Namespace) -> QueryClient:
    """An HTTP or zenoh client of the site the options name."""
    if args.zenoh:
        return ZenohClient([args.zenoh], prefix=args.prefix, timeout=args.timeout, site=args.site)
    return HttpClient(args.url, api_key=args.api_key, timeout=args.timeout, site=args.site)


def run_with_client(prog: str, args: argparse.Namespace, action: Callable[[QueryClient], str]) -> int:
    """Open a client, run ``action`` and print what it returns; map failures to exit codes and messages."""
    try:
        client = open_client(args)
    except InvalidInputError as e:  # a site id that cannot name a route or a key
        print(f"{prog}: invalid input: {e}", file=sys.stderr)
        return 1
    except TransportError as e:  # zenoh refusing the endpoint, nothing to connect to in client mode
        print(f"{prog}: {e}", file=sys.stderr)
        return 3
    except Exception as e:  # a malformed URL
        print(f"{prog}: cannot connect: {e}", file=sys.stderr)
        return 3
    try:
        print(action(client))
        return 0
    except TransportError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 3
    except ServiceError as e:  # the service's refusal, or the same check made here before sending
        print(f"{prog}: refused: {e}", file=sys.stderr)
        return 1
    except BearlocClientError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 1
    except ValueError as e:  # the request did not pass the wire schema here, before it was sent
        print(f"{prog}: invalid input: {e}", file=sys.stderr)
        return 1
    finally:
        client.close()
