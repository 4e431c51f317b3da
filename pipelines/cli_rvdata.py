"""`rvdata` command line. Each subcommand lives in pipelines/commands/<name>.py and exposes
``register(subparsers)``; the handler it sets parses nothing more and calls one library function.

Exit codes: 0 success; 1 some work failed (scenes that did not convert, a storage that
refused writes, a damaged cache); 2 usage or config error (bad arguments, another config
than the cache's, the cache's lease held by another build); 3 an unexpected error (a bug:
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

COMMANDS = ("synth", "build", "validate", "inspect", "render", "gc")


def build_parser(prog: str, commands: tuple[str, ...], package: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("--debug", action="store_true",
                        help="print the traceback of an unexpected error (exit code 3)")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in commands:
        importlib.import_module(f"{package}.{name.replace('-', '_')}").register(sub)
    return parser


def run(prog: str, commands: tuple[str, ...], package: str, argv: list[str] | None) -> int:
    parser = build_parser(prog, commands, package)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not at interpreter exit
        return code
    except BrokenPipeError:
        return _quiet_broken_pipe()
    except ConfigError as e:
        from pipelines.lease import LeaseHeldError

        kind = "cache busy" if isinstance(e, LeaseHeldError) else "config error"
        print(f"{prog}: {kind}: {e}", file=sys.stderr)
        return 2
    except RVDataError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        if args.debug:
            traceback.print_exc()
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        print(f"{prog}: unexpected error: {type(e).__name__}: {first[:500]} "
              f"(rerun with --debug for the traceback)", file=sys.stderr)
        return 3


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
