"""Learning curves: held-out evaluation during training (rvmodel.learning_curve).

A real cache with a train scene and a val scene; the held-out columns of metrics.csv must
be what ``rvmodel eval`` measures on the same checkpoint and samples, must not change the
training (losses identical with and without evaluation), and must survive resume and DDP.
"""

from __future__ import annotations

import csv
import os
from dataclasses import replace
from pathlib import Path

import pyarrow as pa
import pytest
import torch
import torch.multiprocessing as mp

from pipelines.cli_rvmodel import main as rvmodel_main
from rvdata.errors import ConfigError
from rvmodel.config import DataConfig, TrainConfig
from rvmodel.learning_curve import CURVE_NAME, HELDOUT_COLUMNS, held_out_indices
from rvmodel.train import train
from tests.rvmodel.samples import free_port, make_sample, write_cache

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "pipelines" / "configs" / "train-tiny.toml"
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def cache_url(tmp_path_factory: pytest.TempPathFactory) -> str:
    """Scene a (train, 4 samples) and scene b (val, 3 samples), 2 variants each."""
    samples = [make_sample(s, num_objects=1 + s % 3) for s in range(7)]
    return write_cache(tmp_path_factory.mktemp("curve") / "cache", {"a": samples[:4], "b": samples[4:]},
                       split_of={"a": "train", "b": "val"}, variants=2)


def _cfg(steps: int, every: int, **train_kw: object) -> TrainConfig:
    cfg = TrainConfig.from_toml(TINY)
    return replace(cfg, data=replace(cfg.data, split=("train",), batch_size=2),  # mechanics: batch 2 is cheaper
                   train=replace(cfg.train, steps=steps, checkpoint_every=2, eval_every=every,  # type: ignore[arg-type]
                                 **train_kw))


def _rows(run: Path) -> list[dict[str, str]]:
    with (run / "metrics.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def _heldout(rows: list[dict[str, str]]) -> dict[int, dict[str, str]]:
    """step -> held-out columns (timing left out) of the evaluated rows."""
    return {int(r["step"]): {k: r[k] for k in HELDOUT_COLUMNS if k != "heldout_s"}
            for r in rows if r["heldout_samples"]}


def _manifest(splits: list[str], scenes: list[str], variants: list[int]) -> pa.Table:
    return pa.table({"split": splits, "scene": scenes, "variant": variants})


def test_held_out_samples_are_those_training_never_sees() -> None:
    m = _manifest(["mini_train"] * 4 + ["mini_val"] * 4, ["s1", "s1", "s2", "s2", "s3", "s3", "s4", "s4"],
                  [0, 1, 0, 1, 0, 1, 0, 1])
    train_split = DataConfig(split=("mini_train",))
    assert held_out_indices(m, train_split).tolist() == [4, 6]  # mini_val, variant 0
    assert held_out_indices(m, DataConfig(split=(), scenes=("s1", "s3"))).tolist() == [2, 6]
    assert held_out_indices(m, train_split, ("mini_train",)).tolist() == [0, 2]  # asked for explicitly
    with pytest.raises(ConfigError, match=r"held-out samples.*splits \['mini_train', 'mini_val'\]"):
        held_out_indices(m, DataConfig(split=()), where="CACHE")
    with pytest.raises(ConfigError, match="CACHE"):
        held_out_indices(m, train_split, ("test",), where="CACHE")


def test_at_most_max_samples_evenly_spread_over_the_held_out_set() -> None:
    m = _manifest(["val"] * 100, [f"s{i // 25}" for i in range(100)], [0] * 100)
    idx = held_out_indices(m, DataConfig(split=("train",)), max_samples=8)
    assert len(idx) == 8
    assert (idx[0], idx[-1]) == (0, 99)
    assert {int(i) // 25 for i in idx} == {0, 1, 2, 3}  # every held-out scene
    assert len(held_out_indices(m, DataConfig(split=("train",)), max_samples=0)) == 100


def test_bad_eval_keys_are_config_errors(tmp_path: Path) -> None:
    for bad, key in (("eval_every = -1", "train.eval_every"), ("eval_max_samples = 2.5", "eval_max_samples")):
        p = tmp_path / "bad.toml"
        p.write_text(f"[train]\n{bad}\n")
        with pytest.raises(ConfigError, match=key):
            TrainConfig.from_toml(p)
    cfg = TrainConfig.from_dict({"train": {"eval_split": "mini_val"}})
    assert cfg.train.eval_split == ("mini_val",)


def test_eval_every_adds_held_out_columns_and_a_curve_without_changing_training(cache_url: str,
                                                                                 tmp_path: Path) -> None:
    from rvmodel.evaluate import evaluate

    plain = train(cache_url, tmp_path / "plain", _cfg(5, 0))
    curve = train(cache_url, tmp_path / "curve", _cfg(5, 2))
    assert curve.losses == plain.losses  # evaluating does not touch the training
    rows = _rows(tmp_path / "curve")
    assert [r["step"] for r in rows] == ["1", "2", "3", "4", "5"]
    held = _heldout(rows)
    assert sorted(held) == [2, 4, 5]  # every 2 steps and the last
    assert all(r["heldout_samples"] == "3" for r in held.values())  # scene b, variant 0
    assert all(float(r["heldout_ap_0.7"]) >= 0.0 for r in held.values())
    assert not any(r["heldout_samples"] for r in _rows(tmp_path / "plain"))
    assert (tmp_path / "curve" / CURVE_NAME).read_bytes()[:8] == PNG
    assert not (tmp_path / "plain" / CURVE_NAME).exists()
    # The last row is what `rvmodel eval` measures on the final checkpoint (same samples, crop).
    m = evaluate(cache_url, tmp_path / "curve", tmp_path / "eval", splits=("val",), num_pictures=0).metrics
    assert m["num_samples"] == 3
    assert held[5]["heldout_ap_0.5"] == f"{round(m['mean']['ap']['0.5'], 6)}"
    assert held[5]["heldout_l2_3s_m"] == ("" if m["mean"]["l2_m"]["3"] is None
                                          else f"{round(m['mean']['l2_m']['3'], 6)}")


def test_resume_keeps_the_held_out_columns_of_an_uninterrupted_run(cache_url: str, tmp_path: Path) -> None:
    cfg = _cfg(6, 2, eval_split=("val",), eval_max_samples=2)
    straight = train(cache_url, tmp_path / "straight", cfg)
    first = train(cache_url, tmp_path / "resumed", cfg, stop_at=3)  # stops checkpointed at 3
    second = train(cache_url, tmp_path / "resumed", cfg, resume=True)
    assert first.losses + second.losses == straight.losses
    a, b = _rows(tmp_path / "straight"), _rows(tmp_path / "resumed")
    assert [r["loss"] for r in a] == [r["loss"] for r in b]
    assert _heldout(a) == _heldout(b)
    assert sorted(_heldout(b)) == [2, 4, 6]
    assert all(r["heldout_samples"] == "2" for r in _heldout(b).values())


def test_no_held_out_samples_fails_before_training(cache_url: str, tmp_path: Path) -> None:
    cfg = _cfg(2, 1)
    cfg = replace(cfg, data=replace(cfg.data, split=()))
    with pytest.raises(ConfigError, match=r"set train\.eval_split"):
        train(cache_url, tmp_path / "run", cfg)


def test_cli_eval_every(cache_url: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(TINY.read_text().replace("split = []", 'split = ["train"]'))
    out = tmp_path / "cli"
    assert rvmodel_main(["train", "--cache", cache_url, "--out", str(out), "--config", str(cfg),
                         "--steps", "2", "--eval-every", "1", "--eval-split", "val", "--no-progress"]) == 0
    assert sorted(_heldout(_rows(out))) == [1, 2]
    assert (out / CURVE_NAME).read_bytes()[:8] == PNG
    assert rvmodel_main(["train", "--cache", cache_url, "--out", str(tmp_path / "x"), "--config", str(cfg),
                         "--eval-every", "2", "--eval-split", "test", "--no-progress"]) == 2
    assert "test" in capsys.readouterr().err


def _ddp_worker(rank: int, world: int, port: int, cache_url: str, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    cfg = _cfg(3, 2)
    train(cache_url, out, replace(cfg, data=replace(cfg.data, batch_size=1)))


@pytest.mark.slow  # two processes; the one-process learning curve tests are in the default suite
def test_ddp_rank_0_evaluates(cache_url: str, tmp_path: Path) -> None:
    """Two gloo ranks: the run finishes (the other rank waits for rank 0's evaluation), and the
    last held-out row is what `rvmodel eval` measures on the final checkpoint."""
    from rvmodel.evaluate import evaluate

    mp.spawn(_ddp_worker, args=(2, free_port(), cache_url, str(tmp_path / "two")), nprocs=2, join=True)
    two = _rows(tmp_path / "two")
    assert [r["step"] for r in two] == ["1", "2", "3"]
    held = _heldout(two)
    assert sorted(held) == [2, 3]
    assert (tmp_path / "two" / CURVE_NAME).read_bytes()[:8] == PNG
    m = evaluate(cache_url, tmp_path / "two", tmp_path / "eval", splits=("val",), num_pictures=0).metrics
    assert held[3]["heldout_samples"] == str(m["num_samples"]) == "3"
    assert float(held[3]["heldout_ap_0.5"]) == pytest.approx(m["mean"]["ap"]["0.5"], abs=1e-6)


def test_held_out_samples_are_read_once_within_the_memory_budget(cache_url: str) -> None:
    from rvdata import open_cache
    from rvmodel.learning_curve import _Memo

    class Counting:
        def __init__(self) -> None:
            self.cache, self.reads = open_cache(cache_url), 0
            self.manifest, self.spec = self.cache.manifest, self.cache.spec

        def __len__(self) -> int:
            return len(self.cache)

        def __getitem__(self, i: int) -> dict:
            self.reads += 1
            return self.cache[i]

    kept, none = Counting(), Counting()
    memo, tight = _Memo(kept, 1 << 30), _Memo(none, 1)
    for _ in range(3):
        for i in (1, 3, 5):
            assert memo[i]["boxes"].shape == tight[i]["boxes"].shape
    assert kept.reads == 3  # the first round only
    assert none.reads == 9  # over budget: read every time, nothing kept
