"""`rvmodel` command line: train, eval, export-mcap (see pipelines/commands/)."""

from __future__ import annotations

import sys

from pipelines.cli_rvdata import one_line, run
from rvdata.extras import MissingExtraError, check_command

COMMANDS = ("train", "eval", "export-mcap")


def main(argv: list[str] | None = None) -> int:
    try:
        check_command("rvmodel", {})  # every rvmodel command runs the model: torch, before --help
    except MissingExtraError as e:
        print(one_line(e), file=sys.stderr)
        return 2
    return run("rvmodel", COMMANDS, "pipelines.commands", argv)


if __name__ == "__main__":
    sys.exit(main())
