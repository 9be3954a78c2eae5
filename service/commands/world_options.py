"""The options that name the room the offline commands (``evaluate``, ``plot``, ``evaluate-graph``) simulate.

* ``--site-file FILE``: any site's document (JSON or TOML, as ``bearloc serve
  --site`` and ``POST /sites`` take it): its room, cell grid and landmarks;
* ``--preset NAME``: a room shipped with bearloc (``paper``, the default);
* ``--landmarks "x,y;x,y;..."``: replace the landmarks of either (metres), e.g.
  to give positions to a site whose document leaves them unknown.

The experiments simulate bearings, so every landmark needs a position: a site
with a landmark of unknown x/y is refused (InvalidInputError, one line, exit 2).
"""

from __future__ import annotations

import argparse

from service.core.errors import InvalidInputError
from service.core.site import Site, load_site_file
from service.core.world import PRESETS, World, parse_landmarks, preset

#: the room the commands simulate when none is named
DEFAULT_PRESET = "paper"


def add_world_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--site-file FILE`` or ``--preset NAME`` (one of them), and ``--landmarks "x,y;x,y;..."``, to ``parser``."""
    room = parser.add_mutually_exclusive_group()
    room.add_argument(
        "--site-file",
        default=None,
        metavar="FILE",
        help="simulate this site (a .json / .toml site document; every landmark needs x and y)",
    )
    room.add_argument(
        "--preset", default=None, choices=sorted(PRESETS), help=f"a shipped room (default: {DEFAULT_PRESET})"
    )
    parser.add_argument(
        "--landmarks", default=None, metavar="X,Y;X,Y;...", help="replace the room's landmarks (metres)"
    )


def world_from_args(args: argparse.Namespace) -> World:
    """The room the options name: the site file's or the preset's, with ``--landmarks`` applied; every landmark
    placed (InvalidInputError naming the ones without x/y otherwise)."""
    if args.landmarks:
        landmarks = parse_landmarks(args.landmarks)  # positions for every landmark: any site can be simulated
        return _room(args).with_landmarks(landmarks)
    if args.site_file is None:
        return preset(args.preset or DEFAULT_PRESET)
    site = _site(args.site_file)
    missing = [lm.id for lm in site.landmarks if not lm.placed]
    if missing:
        raise InvalidInputError(
            f"site {site.id!r} has landmarks without x/y ({', '.join(missing)}): the offline experiments simulate "
            "bearings, so give every landmark x and y in the site file (or all of them with --landmarks)"
        )
    return site.world


def is_paper_setting(args: argparse.Namespace) -> bool:
    """Whether the options name the paper's own room (the ``paper`` preset, its landmarks): only there do the
    paper's figures compare."""
    return args.site_file is None and (args.preset or DEFAULT_PRESET) == "paper" and not args.landmarks


def _room(args: argparse.Namespace) -> World:
    """The site file's or the preset's room, as it is (its landmarks possibly unplaced)."""
    if args.site_file is not None:
        return _site(args.site_file).world
    return preset(args.preset or DEFAULT_PRESET)


def _site(path: str) -> Site:
    """The site of ``--site-file``; its refusal says which file and what is wrong, without a field prefix."""
    try:
        return load_site_file(path)
    except InvalidInputError as exc:
        raise InvalidInputError(exc.message) from None
