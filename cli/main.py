"""The ``lunar-dem`` command: thin argparse subcommands over the library.

Exit status: 0 on success (also when a reader of ``--json`` closes the pipe early), 2 on bad
input (one line on stderr), 1 on an internal error, 130 when interrupted by Ctrl-C (SIGINT), 143
when terminated by SIGTERM; both signals first let the command clean up (a build keeps its
checkpoint; staging folders are removed).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import importlib
import logging
import os
import signal
import sys
import threading
import warnings

from .common import setup_logging, user_error_types

#: subcommand name -> module in this package; each module has ``add_parser`` and ``run``
SUBCOMMANDS = {
    "simulate": "simulate",
    "compare": "compare",
    "fit-rpc": "fit_rpc",
    "bundle-adjust": "bundle_adjust",
    "build": "build",
    "render": "render",
    "demo": "demo",
    "poses": "poses",
    "import-nerf": "import_nerf",
    "refine-poses": "refine_poses",
}

EPILOG = """examples:
  lunar-dem demo --out demo_out
  lunar-dem simulate --preset large --out data/large
  lunar-dem build data/large --out data/large_build
  lunar-dem compare data/large_build/dem.tif --truth data/large/truth/dem.tif --json

exit status:
  0    success (also when the reader of --json output closes the pipe early)
  1    internal error (one line; -vv shows the traceback)
  2    bad input or an output that may not be written (one line on stderr: the problem and the fix)
  130  interrupted by Ctrl-C (SIGINT) after cleaning up (build: the checkpoint is kept)
  143  terminated by SIGTERM, handled as Ctrl-C

--overwrite replaces only a folder lunar-dem wrote, and only once the new result is complete;
see docs/reliability.md for every guarantee and the test that checks it.
"""


def _version() -> str:
    from lunar_satnerf import __version__

    return f"lunar-dem (lunar-satnerf) {__version__}"


class _Parser(argparse.ArgumentParser):
    """argparse, with a usage error on one line (the problem and where the help is), exit 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="lunar-dem",
        description="Digital elevation models of the Moon from orbital images.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("-V", "--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, module in SUBCOMMANDS.items():
        importlib.import_module(f".{module}", __package__).add_parser(sub, name)
    return parser


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """While a command runs, SIGTERM raises :class:`~lunar_satnerf.errors.Interrupted` (like
    Ctrl-C's KeyboardInterrupt), so that every clean-up runs; the previous handler comes back after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        from lunar_satnerf.errors import Interrupted

        raise Interrupted(signum=signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _quiet_stdout() -> None:
    """After a broken pipe: send what is left of stdout to /dev/null so the exit flush is silent."""
    with contextlib.suppress(OSError, ValueError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)


def _interrupted(command: str, exc: BaseException) -> int:
    signum = int(getattr(exc, "signum", signal.SIGINT))
    text = str(exc).strip() or f"interrupted by {signal.Signals(signum).name}; nothing more was written"
    print(f"lunar-dem {command}: {text}", file=sys.stderr)
    return 128 + signum


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args)
    try:
        with warnings.catch_warnings(), _sigterm_as_interrupt():
            if getattr(args, "quiet", False):
                warnings.simplefilter("ignore", RuntimeWarning)
            result = args.func(args)
            sys.stdout.flush()
    except BrokenPipeError:
        _quiet_stdout()
        return 0
    except user_error_types() as exc:
        print(f"lunar-dem {args.command}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except OSError as exc:  # the file system said no: the user's to fix, exit 2
        from lunar_satnerf.outputs import os_error

        place = exc.filename or getattr(args, "out", None) or "the output"
        if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG):
            text = str(os_error(place, exc))
        elif exc.errno in (errno.EACCES, errno.EPERM):
            text = f"permission denied: {place}; check its permissions or choose another path"
        else:
            return _internal(args.command, exc)
        print(f"lunar-dem {args.command}: error: {text}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        return _interrupted(args.command, exc)
    except Exception as exc:
        return _internal(args.command, exc)
    return int(result or 0)


def _internal(command: str, exc: BaseException) -> int:
    """An internal error: one line, the traceback with -vv."""
    logging.getLogger("lunar-dem").debug("internal error", exc_info=exc)
    print(f"lunar-dem {command}: internal error: {type(exc).__name__}: {' '.join(str(exc).split())} "
          "(rerun with -vv for the traceback)", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
