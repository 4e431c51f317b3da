"""`rvdata gc CACHE [--dry-run]`: remove part attempt folders no commit marker or manifest
references (interrupted or superseded writes); under the cache's lease, so never beside a
running build (pipelines/gc.py does the work)."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("gc", help="remove unreferenced part attempts (after killed builds)",
                       description=__doc__)
    p.add_argument("cache", help="cache folder or URL")
    p.add_argument("--dry-run", action="store_true", help="list what would be removed, remove nothing")
    p.add_argument("--break-lease", action="store_true",
                   help="take the cache's lease even if its holder looks alive")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from pipelines.gc import collect_garbage

    result = collect_garbage(args.cache, dry_run=args.dry_run, break_lease=args.break_lease)
    print(json.dumps(result.to_dict(), indent=1) if args.json else result.to_text())
    return 0
