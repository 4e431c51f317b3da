"""`rvdata render CACHE --index I --out FILE.png`: draw one cache sample (rvdata.render)."""

from __future__ import annotations

import argparse

from pipelines.commands.args import non_negative_int


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("render", help="draw a cache sample's range images, labels and warp gaps (PNG)")
    p.add_argument("cache", help="cache URL (local path or any fsspec URL)")
    p.add_argument("--index", type=non_negative_int, default=0, help="sample index (row of the manifest)")
    p.add_argument("--out", required=True, help="output PNG file")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from rvdata.render import render_cache_sample

    path = render_cache_sample(args.cache, args.index, args.out)
    print(path)
    return 0
