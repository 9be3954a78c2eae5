"""``bearloc robot`` / ``python -m sim_robot``: run one simulated robot until N steps or Ctrl-C.

The robot works in one site (``--site ID`` / ``--site-file FILE``, else the
service's default site: see :mod:`sim_robot.ground`); a site with a landmark
of unknown position cannot be simulated and is refused with one line, exit 2.

Prints a status line every few seconds (``--json``: one JSON object a line,
which ``service.demo`` reads) and a final one when it stops.  SIGINT and
SIGTERM stop it cleanly: the liveliness token is withdrawn and the session closed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
import zlib
from dataclasses import asdict
from types import FrameType

import zenoh

from client.errors import InvalidInputError
from client.queries import build
from service import wire
from service.commands.arg_types import int_in
from service.core.errors import BearlocError
from service.core.world import PRESETS, World
from service.zenoh_config import zenoh_reason

from .ground import resolve_ground, service_url, site_of_world_info
from .noise import BearingSensor
from .publisher import RobotLink
from .robot import RobotConfig, SimRobot
from .tracker import AccuracyReport

#: environment variable holding the zenoh password (kept off the command line)
PASSWORD_ENV = "BEARLOC_ROBOT_ZENOH_PASSWORD"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the robot's options on ``parser``."""
    parser.add_argument("--id", dest="robot_id", required=True, help="robot id, 1-64 of [A-Za-z0-9_.-]")
    parser.add_argument("--survey", action="store_true", help="attach the true position (online training data)")
    parser.add_argument(
        "--steps", type=int_in(0), default=None, help="stop after this many steps (default: run until stopped)"
    )
    parser.add_argument(
        "--frame",
        choices=wire.FRAMES,
        default="world",
        help="world: absolute bearings (a compass); robot: bearings from the robot's own heading, which starts at "
        "random and turns as it walks (a survey robot sends its heading, a localizing one does not know it)",
    )
    parser.add_argument("--speed", type=float, default=0.5, help="walking speed, m/s (default 0.5)")
    parser.add_argument("--rate", type=float, default=5.0, help="observations per second (default 5)")
    parser.add_argument("--noise-deg", type=float, default=2.0, help="bearing noise std, degrees (default 2)")
    parser.add_argument("--p-unseen", type=float, default=0.0, help="probability each landmark is unseen (default 0)")
    parser.add_argument("--seed", type=int, default=None, help="random seed (default: derived from --id)")
    parser.add_argument(
        "--site",
        metavar="ID",
        default=None,
        help="work in site ID: its document from the service (GET /sites/ID at --url) or --site-file, "
        "observations and estimates on PREFIX/sites/ID/robot/... (default: the service's default site)",
    )
    parser.add_argument(
        "--site-file",
        metavar="FILE",
        default=None,
        help="the site document (.json / .toml) to walk in; the robot works in that site (its id)",
    )
    parser.add_argument(
        "--url",
        default=None,
        help="the service to take the site from: GET /sites/ID with --site (default $BEARLOC_URL or "
        "http://127.0.0.1:8000), else the default site's GET /world (without --url: the paper room)",
    )
    parser.add_argument("--world", choices=sorted(PRESETS), default=None, help=argparse.SUPPRESS)  # the old option
    parser.add_argument(
        "--connect",
        action="append",
        default=None,
        help="zenoh endpoint to connect to, repeatable (default tcp/127.0.0.1:7447)",
    )
    parser.add_argument("--listen", action="append", default=None, help="zenoh endpoint to listen on, repeatable")
    parser.add_argument("--mode", choices=("peer", "client"), default="peer", help="zenoh session mode (default peer)")
    parser.add_argument("--prefix", default=wire.DEFAULT_PREFIX, help="key expression prefix (default bearloc)")
    parser.add_argument("--zenoh-user", default=None, help=f"zenoh user name (password from ${PASSWORD_ENV})")
    parser.add_argument(
        "--wait-service", type=float, default=10.0, help="seconds to wait for the service's liveliness token (0: don't)"
    )
    parser.add_argument("--report-every", type=float, default=2.0, help="seconds between status lines (default 2)")
    parser.add_argument("--json", action="store_true", help="print status lines as JSON objects")


def world_from_info(info: wire.WorldInfo) -> World:
    """The core :class:`World` a service describes at ``GET /world`` (a landmark without x/y is NaN)."""
    return site_of_world_info(info).world


def seed_for(robot_id: str) -> int:
    """A stable default seed per robot id, so two robots never walk the same path by accident."""
    return zlib.crc32(robot_id.encode())


def format_report(robot_id: str, survey: bool, r: AccuracyReport, warning: str | None = None) -> str:
    """One human-readable status line (``warning``, e.g. the model's uncovered cells, at its end)."""
    acc = "-" if math.isnan(r.accuracy) else f"{100 * r.accuracy:.1f}%"
    recent = "-" if math.isnan(r.recent_accuracy) else f"{100 * r.recent_accuracy:.1f}%"
    err = "-" if math.isnan(r.mean_error_m) else f"{r.mean_error_m:.2f} m"
    model = "-" if r.model_version is None else f"v{r.model_version}"
    role = "survey" if survey else "localize"
    return (
        f"{robot_id} [{role}] sent {r.sent} estimates {r.estimates} accuracy {acc} (recent {recent}) "
        f"mean error {err} model {model}" + (f" WARNING {warning}" if warning else "")
    )


def json_report(robot_id: str, survey: bool, r: AccuracyReport, final: bool = False, warning: str | None = None) -> str:
    """One status line as JSON (NaN written as ``null``; ``warning`` null when there is none)."""
    doc: dict[str, object] = {"robot_id": robot_id, "survey": survey, "final": final}
    doc.update({k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in asdict(r).items()})
    doc["warning"] = warning
    return json.dumps(doc)


def run(args: argparse.Namespace) -> int:
    """Run the robot; 0 on a clean stop, 2 on bad options or an unreachable world source."""
    try:
        config = RobotConfig(
            robot_id=args.robot_id,
            speed=args.speed,
            rate=args.rate,
            survey=args.survey,
            frame=args.frame,
            seed=args.seed if args.seed is not None else seed_for(args.robot_id),
        )
        build(wire.Observation, robot_id=args.robot_id, bearings=[0.0])  # checks the id as the service will
        sensor = BearingSensor(args.noise_deg, args.p_unseen)
        ground = resolve_ground(args.site, args.site_file, args.url, args.world)
    except BearlocError as e:  # a bad or unplaced site (its message names the file or the field)
        print(f"bearloc robot: {e.message}", file=sys.stderr)
        return 2
    except (ValueError, InvalidInputError) as e:  # bad options
        print(f"bearloc robot: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # the service could not be reached or does not serve the site: say so, no traceback
        what = "the world" if args.site is None else f"site {args.site!r}"
        print(f"bearloc robot: cannot get {what} from {service_url(args.url)}: {e}", file=sys.stderr)
        return 2

    stop = threading.Event()
    robot: SimRobot | None = None

    def _stop(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)

    def emit(r: AccuracyReport, final: bool = False) -> None:
        warning = robot.warning if robot is not None else None
        line = (
            json_report(config.robot_id, config.survey, r, final, warning)
            if args.json
            else format_report(config.robot_id, config.survey, r, warning)
        )
        print(line, flush=True)

    connect = args.connect if args.connect else ["tcp/127.0.0.1:7447"]
    password = os.environ.get(PASSWORD_ENV) if args.zenoh_user else None
    try:
        link = RobotLink(
            config.robot_id,
            connect,
            args.listen,
            args.mode,
            args.prefix,
            username=args.zenoh_user,
            password=password,
            site=ground.keys_site,
        )
    except (ValueError, zenoh.ZError) as e:  # credentials half given, a malformed or busy endpoint, no router
        hint = " (a client-mode robot needs its router or service up; a peer waits)" if args.mode == "client" else ""
        print(f"bearloc robot: cannot open a zenoh session on {connect}: {zenoh_reason(e)}{hint}", file=sys.stderr)
        return 2
    with link:
        if args.wait_service > 0 and not link.wait_for_service(args.wait_service, stop) and not stop.is_set():
            print(
                f"bearloc robot: no service seen on {connect} after {args.wait_service:g} s; publishing anyway",
                file=sys.stderr,
            )
        robot = SimRobot(config, ground.world, sensor, link)
        final = robot.run(args.steps, stop, emit, args.report_every)
        # Stopping now: a second Ctrl-C must not turn a clean exit into a kill (Python restores the
        # default handlers while it finalises, so it would); ignored handlers are left alone.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    emit(final, final=True)
    return 0
