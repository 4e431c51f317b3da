"""How well a trained run's box head fits its own training samples, per cell: the spread of
its t = 0 encoding against the targets' (docs/training.md).

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.cell_fit RUN --cache data/cache [--every 17]

For every ``every``-th sample of the split (through the run's training crop) and every
current-sweep cell on an object seen by >= 15 cells, the predicted and the true t = 0
encoding (rvmodel.targets: log l, log w, radial and tangential centre offset in the cell's
ray frame). Prints per channel the targets' and predictions' mean and standard deviation,
the median absolute error against that of the median constant, and their correlation.
A head that regresses to the mean shows a prediction sd far below the targets'.
"""

from __future__ import annotations

import argparse

import numpy as np


def main(argv: list[str] | None = None) -> int:
    import torch

    from rvdata import open_cache
    from rvmodel.checkpoint import load_model
    from rvmodel.data import CroppedCache, collate
    from rvmodel.targets import cell_predictions, encode_cell_boxes

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run")
    p.add_argument("--cache", required=True)
    p.add_argument("--split", default="mini_train", help="the samples of this split (the run's training split)")
    p.add_argument("--every", type=int, default=13)
    p.add_argument("--min-cells", type=int, default=15)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    model, cfg = load_model(a.run)
    cache = CroppedCache(open_cache(a.cache), cfg.data.crop_width, cfg.data.crop_center_deg)
    pred, true = [], []
    split = cache.manifest.column("split").to_pylist()
    for i in [j for j in range(len(cache)) if split[j] == a.split][:: a.every]:
        s = cache[i]
        b = collate([s], [i])
        with torch.no_grad():
            out = model(b)
            cp = cell_predictions(out, b["features"][:, -1], b["valid"][:, -1])[0]
        enc = out["box"][0].flatten(1)[:, cp.cell].T  # (N, E)
        inst = s["cell_instance"].reshape(-1)[cp.cell.numpy()]
        az = torch.from_numpy(s["features"][-1][1].reshape(-1)[cp.cell.numpy()])
        for m in np.unique(inst[inst >= 0]):
            k = np.flatnonzero(inst == m)
            if len(k) < a.min_cells:
                continue
            gt = torch.from_numpy(s["boxes"][m][:, [0, 1, 3, 4, 6]]).float()[None].expand(len(k), -1, -1)
            true.append(encode_cell_boxes(gt, cp.xy[k], az[k])[:, :4].numpy())
            pred.append(enc[k, :4].numpy())
    P, T = np.concatenate(pred), np.concatenate(true)
    print(f"{len(P)} cells")
    for j, name in enumerate(("log l", "log w", "dx0 radial (m)", "dy0 tangential (m)")):
        err, const = np.abs(P[:, j] - T[:, j]), np.abs(T[:, j] - np.median(T[:, j]))
        print(f"{name:20s} target mean {T[:, j].mean():6.2f} sd {T[:, j].std():5.2f} | prediction mean "
              f"{P[:, j].mean():6.2f} sd {P[:, j].std():5.2f} | median |error| {np.median(err):.2f} "
              f"(median constant {np.median(const):.2f}) | correlation {np.corrcoef(P[:, j], T[:, j])[0, 1]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
