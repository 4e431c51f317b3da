"""A command with a bug, for the CLI test of exit code 3 (tests/pipelines/test_build_safety.py)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("boom_command", help="raises ZeroDivisionError")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    return 1 // 0
