"""`rvmodel eval`: evaluate a checkpoint on a cache (rvmodel.evaluate.evaluate), or compare
several evaluations (rvmodel.evaluate.compare_runs) with ``--compare``.

    rvmodel eval --cache CACHE --checkpoint RUN_DIR_OR_CKPT --out DIR [--split val ...]
        [--config pipelines/configs/paper.toml] [--decode refine_faces=false ...]
    rvmodel eval --compare EVAL_DIR [EVAL_DIR ...] [--baseline NAME] --out DIR
"""

from __future__ import annotations

import argparse
import json

from pipelines.commands.args import non_negative_int, positive_int, probability


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("eval", help="AP / L2 evaluation of a checkpoint on a cache (or --compare runs)")
    p.add_argument("--cache", help="cache URL")
    p.add_argument("--checkpoint", help="checkpoint file or run directory")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--split", action="append", default=None,
                   help="split(s) to evaluate (repeatable; default: val and mini_val)")
    p.add_argument("--variant", action="append", type=non_negative_int, default=None, help="variant(s) (default 0)")
    p.add_argument("--max-samples", type=positive_int, default=None)
    p.add_argument("--batch-size", type=positive_int, default=4)
    p.add_argument("--device", default="cpu")
    p.add_argument("--pictures", type=non_negative_int, default=4, help="BEV pictures of the first N samples")
    p.add_argument("--score-threshold", type=probability, default=None, help="decode: class-probability threshold")
    p.add_argument("--config", default=None, metavar="TOML",
                   help="decode with this file's [decode] table (e.g. pipelines/configs/paper.toml; "
                        "default: rvmodel.decode.DecodeConfig's defaults)")
    p.add_argument("--decode", action="append", type=_key_value, default=[], metavar="KEY=VALUE",
                   help="override one decode option (repeatable; VALUE as in TOML: 0.3, true, \"mean\")")
    p.add_argument("--name", default=None, help="run name in the tables (default: the run directory)")
    p.add_argument("--full-width", action="store_true",
                   help="evaluate whole images even when the model was trained on a crop (data.crop_width)")
    p.add_argument("--compare", nargs="+", default=None, metavar="EVAL_DIR",
                   help="instead: merge these evaluations' metrics.json into a table and Fig. 4 plots")
    p.add_argument("--baseline", default=None, help="with --compare: the run improvements are relative to")
    p.set_defaults(func=_run)


def _key_value(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` -> (KEY, VALUE read as a TOML value; a bare word stays a string)."""
    import tomllib

    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key.strip(), tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        return key.strip(), value.strip()


def _run(args: argparse.Namespace) -> int:
    from rvdata.errors import ConfigError
    from rvmodel.config import decode_config
    from rvmodel.evaluate import DEFAULT_SPLITS, compare_runs, evaluate

    if args.compare:
        print(json.dumps(compare_runs(args.compare, args.out, baseline=args.baseline), indent=2))
        return 0
    if not args.cache or not args.checkpoint:
        raise ConfigError("eval: --cache and --checkpoint are required (or use --compare)")
    overrides = dict(args.decode)
    if args.score_threshold is not None:
        overrides["score_threshold"] = args.score_threshold
    dcfg = decode_config(args.config, overrides)
    result = evaluate(args.cache, args.checkpoint, args.out, splits=tuple(args.split or DEFAULT_SPLITS),
                      variants=tuple(args.variant or (0,)), max_samples=args.max_samples,
                      decode_config=dcfg, batch_size=args.batch_size, device=args.device,
                      num_pictures=args.pictures, name=args.name, crop=not args.full_width)
    print((result.out_dir / "table.md").read_text(), end="")
    return 0
