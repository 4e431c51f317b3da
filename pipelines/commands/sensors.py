"""`rvdata sensors [NAME|FILE ...]`: the sensor profiles, with H x W and vertical field of view.

Without arguments: the built-in profiles (rvdata/sensor_profiles). With names or files (a
TOML profile, an Ouster metadata .json, a Velodyne calibration .yaml): those, as a build
with ``--sensor`` would read them (schemas/SENSORS.md).
"""

from __future__ import annotations

import argparse
import json

from rvdata.sensors import describe_profiles, profiles_text


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("sensors", help="list sensor profiles (H x W, vertical field of view)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("profiles", nargs="*", metavar="NAME|FILE", help="profiles to show (default: the built-ins)")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    rows = describe_profiles(args.profiles or None)
    print(json.dumps(rows, indent=1) if args.json else profiles_text(rows))
    return 0
