"""`rvdata` command line. Each subcommand lives in pipelines/commands/<name>.py and exposes
``register(subparsers)``; the handler it sets parses nothing more and calls one library function.

Exit codes: 0 success; 1 some work failed (scenes that did not convert, a storage that
refused writes, a damaged cache); 2 usage or config error (bad arguments, another config
than the cache's, the cache's lease held by another build, a command whose extra is not
installed: one line naming it, rvdata/extras.py); 3 an unexpected error (a bug:
one line, the traceback with ``--debug``). A closed stdout (``rvdata inspect | head``)
ends quietly.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
import traceback

from rvdata.errors import ConfigError, RVDataError
from rvdata.extras import MissingExtraError, as_missing_extra, check_command

COMMANDS = ("synth", "build", "probe", "sensors", "validate", "inspect", "render", "gc")


def build_parser(prog: str, commands: tuple[str, ...], package: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("--debug", action="store_true",
                        help="print the traceback of an unexpected error (exit code 3)")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in commands:
        importlib.import_module(f"{package}.{name.replace('-', '_')}").register(sub)
    return parser


def one_line(e: BaseException) -> str:
    """The message of ``e`` on one line. An error re-raised from a DataLoader worker carries
    the worker's traceback ("Caught X in DataLoader worker process N. Original Traceback
    ..."): its last line is the original "module.X: message"; keep the message."""
    lines = [ln for ln in str(e).strip().splitlines() if ln.strip()]
    if not lines:
        return ""
    if len(lines) > 1 and "Original Traceback" in lines[1]:
        last = lines[-1].strip()
        head, sep, rest = last.partition(": ")
        return rest if sep and " " not in head else last
    return lines[0]


def run(prog: str, commands: tuple[str, ...], package: str, argv: list[str] | None) -> int:
    try:
        parser = build_parser(prog, commands, package)
    except ModuleNotFoundError as e:  # a command module that imports an extra at its top
        missing = as_missing_extra(e, prog)
        if missing is None:
            raise
        print(one_line(missing), file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        check_command(_command(prog, args), vars(args))
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not at interpreter exit
        return code
    except BrokenPipeError:
        return _quiet_broken_pipe()
    except MissingExtraError as e:
        print(one_line(e), file=sys.stderr)
        return 2
    except ConfigError as e:
        from pipelines.lease import LeaseHeldError

        kind = "cache busy" if isinstance(e, LeaseHeldError) else "config error"
        print(f"{prog}: {kind}: {one_line(e)}", file=sys.stderr)
        return 2
    except RVDataError as e:
        print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        missing = as_missing_extra(e, _command(prog, args)) if isinstance(e, ModuleNotFoundError) else None
        if missing is not None:  # an optional module, imported by the function that needs it
            print(one_line(missing), file=sys.stderr)
            return 2
        if args.debug:
            traceback.print_exc()
        first = one_line(e)
        print(f"{prog}: unexpected error: {type(e).__name__}: {first[:500]} "
              f"(rerun with --debug for the traceback)", file=sys.stderr)
        return 3


def _command(prog: str, args: argparse.Namespace) -> str:
    """The command as typed, e.g. "rvdata build nuscenes"."""
    return " ".join(w for w in (prog, args.command, getattr(args, "source", None)) if w)


def _quiet_broken_pipe() -> int:
    """The reader of stdout went away: exit without Python's "Exception ignored" noise."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return 0


def main(argv: list[str] | None = None) -> int:
    return run("rvdata", COMMANDS, "pipelines.commands", argv)


if __name__ == "__main__":
    sys.exit(main())
