"""Options and helpers shared by every ``lunar-dem`` subcommand."""

from __future__ import annotations

import argparse
import json
import logging
import sys


class UsageError(ValueError):
    """Bad command-line input that no library raised (e.g. an existing --out without --overwrite)."""


def user_error_types() -> tuple[type, ...]:
    """The exception families that mean "bad input": exit status 2, one line on stderr."""
    from cameras.errors import CameraError
    from dem.errors import DEMError
    from lunar_satnerf.errors import SatNerfError

    return (UsageError, CameraError, DEMError, SatNerfError)


def add_common(parser: argparse.ArgumentParser, json_flag: bool = True) -> None:
    """``-q/-v`` (logging) and ``--json`` (machine-readable result on stdout)."""
    g = parser.add_argument_group("output")
    g.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    g.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors; no progress bars")
    if json_flag:
        g.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")


def setup_logging(args) -> None:
    level = logging.WARNING if getattr(args, "quiet", False) else (
        logging.DEBUG if getattr(args, "verbose", 0) >= 2 else logging.INFO)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr, force=True)


def progress_enabled(args) -> bool:
    """Progress bars only on a terminal (a log file gets no carriage-return updates), never with -q."""
    return not getattr(args, "quiet", False) and sys.stderr.isatty()


def emit(args, result: dict, text: str | None = None) -> None:
    """Print ``result`` as JSON when ``--json`` was given, else ``text`` (if any)."""
    if getattr(args, "json", False):
        from cameras.files import json_ready

        print(json.dumps(json_ready(result), indent=None))
    elif text:
        print(text)

