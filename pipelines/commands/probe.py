"""`rvdata probe LOG`: what an MCAP log holds and the `rvdata build mcap` command for it.

Topics with schemas and counts; each point cloud's fields, layout, points and rings per
sweep and rate; frames and the pose chain; the built-in sensor profiles that fit the
measured ring elevations; the build command (rvdata.sources.mcap_probe).
"""

from __future__ import annotations

import argparse
import json

from pipelines.commands.args import positive_int


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("probe", help="what an MCAP log holds, and the build command for it")
    p.add_argument("log", help="an MCAP file (local path or fsspec URL)")
    p.add_argument("--sweeps", type=positive_int, default=3,
                   help="point clouds to read per cloud topic, spread over the log (default 3)")
    p.add_argument("--save-metadata", default=None, metavar="FILE",
                   help="write the sensor metadata JSON the log carries (ouster-ros "
                        "/ouster/metadata) to FILE, for --sensor FILE")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from rvdata.sources.mcap_probe import format_probe, probe_mcap

    report = probe_mcap(args.log, sweeps=args.sweeps, save_metadata=args.save_metadata)
    print(json.dumps(report.to_dict(), indent=1) if args.json else format_probe(report))
    return 0
