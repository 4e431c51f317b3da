"""`rvmodel export-mcap --cache CACHE [--checkpoint CKPT] --out FILE.mcap`: samples, ground
truth and predictions for Foxglove (rvmodel.export_mcap.export_mcap)."""

from __future__ import annotations

import argparse

from pipelines.commands.args import non_negative_int, positive_int


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("export-mcap", help="write points, ground truth and predictions as MCAP (Foxglove)")
    p.add_argument("--cache", required=True, help="cache URL")
    p.add_argument("--checkpoint", default=None, help="checkpoint or run directory (adds /predictions)")
    p.add_argument("--out", required=True, help="output .mcap file")
    p.add_argument("--split", action="append", default=None, help="split(s) (default: all)")
    p.add_argument("--variant", action="append", type=non_negative_int, default=None, help="variant(s) (default 0)")
    p.add_argument("--scene", action="append", default=None, help="scene(s) (default: all)")
    p.add_argument("--max-samples", type=positive_int, default=None)
    p.add_argument("--device", default="cpu")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from rvmodel.export_mcap import export_mcap

    s = export_mcap(args.cache, args.out, checkpoint=args.checkpoint, splits=tuple(args.split or ()),
                    variants=tuple(args.variant or (0,)), scenes=tuple(args.scene or ()),
                    max_samples=args.max_samples, device=args.device)
    print(f"{s.path}: {s.num_samples} samples, {s.num_points} points, "
          f"{s.num_gt_entities} ground-truth and {s.num_pred_entities} predicted objects")
    return 0
