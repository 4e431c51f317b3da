"""Training: resume gives the identical loss curve, 2-process DDP equals 1 process, checkpoints."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from pipelines.cli_rvmodel import main as rvmodel_main
from rvdata.errors import ConfigError, InputError
from rvmodel.checkpoint import load_checkpoint, load_model
from rvmodel.config import TrainConfig
from rvmodel.data import collate
from rvmodel.train import train
from tests.rvmodel.samples import free_port, make_sample, write_cache

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "pipelines" / "configs" / "train-tiny.toml"


@pytest.fixture(scope="module")
def cache_url(tmp_path_factory: pytest.TempPathFactory) -> str:
    samples = [make_sample(s, num_objects=1 + s % 3) for s in range(6)]
    return write_cache(tmp_path_factory.mktemp("train") / "cache",
                       {"a": samples[:4], "b": samples[4:]})


def _cfg(steps: int, **data: object) -> TrainConfig:
    """The tiny recipe at batch 2 (the mechanics tests count batches of 2; the recipe's 4 costs 2x)."""
    cfg = TrainConfig.from_toml(TINY)
    return replace(cfg, data=replace(cfg.data, **{"batch_size": 2, **data}),  # type: ignore[arg-type]
                   train=replace(cfg.train, steps=steps, checkpoint_every=3))


def _losses(run: Path) -> list[float]:
    with (run / "metrics.csv").open() as f:
        return [float(r["loss"]) for r in csv.DictReader(f)]


def test_stop_and_resume_gives_the_identical_loss_curve(cache_url: str, tmp_path: Path) -> None:
    cfg = _cfg(8)
    straight = train(cache_url, tmp_path / "straight", cfg)
    assert straight.step == 8
    assert len(set(straight.losses)) == 8
    first = train(cache_url, tmp_path / "resumed", cfg, stop_at=4)
    state = load_checkpoint(tmp_path / "resumed" / "checkpoint.pt")
    assert state["step"] == 4
    assert state["data"]["epoch"] == 1  # 6 samples / batch 2 = 3 batches per epoch
    assert state["data"]["batch"] == 1
    second = train(cache_url, tmp_path / "resumed", cfg, resume=True)
    assert first.losses + second.losses == straight.losses
    assert _losses(tmp_path / "resumed") == _losses(tmp_path / "straight") == list(straight.losses)


@pytest.mark.slow  # three `rvmodel train` processes: ~20 s idle, a minute on a busy machine
def test_ema_weights_are_the_polyak_average_and_resume(cache_url: str, tmp_path: Path) -> None:
    """train.ema_decay: the checkpoint's averaged weights follow the stated recurrence, load_model
    returns them, and a stopped-and-resumed run ends with the same average as a straight one."""
    import torch

    from rvmodel.model import RVFuseNet
    from rvmodel.train import EMA

    torch.manual_seed(0)
    model = RVFuseNet(TrainConfig.from_toml(TINY).model)
    ema = EMA(model, 0.5)
    w0 = next(iter(model.parameters())).detach().clone()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    ema.update(model, 0)  # d = min(0.5, 1 / 10): avg = w0 + 0.9 * 1
    torch.testing.assert_close(next(iter(ema.model.parameters())), w0 + 0.9)
    ema.update(model, 20)  # d = 0.5: halfway to w0 + 1
    torch.testing.assert_close(next(iter(ema.model.parameters())), w0 + 0.95)

    cfg = _cfg(6)
    cfg = replace(cfg, train=replace(cfg.train, ema_decay=0.9))
    train(cache_url, tmp_path / "straight", cfg)
    state = load_checkpoint(tmp_path / "straight" / "checkpoint.pt")
    loaded, _ = load_model(tmp_path / "straight")
    for name, t in loaded.state_dict().items():
        torch.testing.assert_close(t, state["ema"][name], rtol=0, atol=0)
    assert any(not torch.equal(state["ema"][k], state["model"][k]) for k in state["model"])
    train(cache_url, tmp_path / "resumed", cfg, stop_at=3)
    train(cache_url, tmp_path / "resumed", cfg, resume=True)
    resumed = load_checkpoint(tmp_path / "resumed" / "checkpoint.pt")
    for k in state["ema"]:
        torch.testing.assert_close(resumed["ema"][k], state["ema"][k], rtol=0, atol=0)


@pytest.mark.slow  # a SIGKILLed subprocess; the in-process stop/resume test is in the default suite
def test_killed_run_resumes_to_the_same_curve(cache_url: str, tmp_path: Path) -> None:
    """SIGKILL a `rvmodel train` process after its first checkpoint, resume, compare."""
    cfg_path = tmp_path / "cfg.toml"
    cfg_path.write_text(TINY.read_text().replace("checkpoint_every = 50", "checkpoint_every = 2"))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}

    def cmd(out: Path, *extra: str) -> list[str]:
        return [sys.executable, "-m", "pipelines.cli_rvmodel", "train", "--cache", cache_url,
                "--out", str(out), "--config", str(cfg_path), "--steps", "12", "--no-progress", *extra]

    subprocess.run(cmd(tmp_path / "straight"), env=env, check=True, capture_output=True)
    proc = subprocess.Popen(cmd(tmp_path / "killed"), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    ckpt = tmp_path / "killed" / "checkpoint.pt"
    deadline = time.monotonic() + 120
    while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = load_checkpoint(ckpt)["step"]
    assert killed_at < 12, "the run finished before it could be killed"
    subprocess.run(cmd(tmp_path / "killed", "--resume"), env=env, check=True, capture_output=True)
    assert _losses(tmp_path / "killed") == _losses(tmp_path / "straight")
    assert len(_losses(tmp_path / "straight")) == 12


def _ddp_worker(rank: int, world: int, port: int, cache_url: str, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    train(cache_url, out, _cfg(2, batch_size=1))


def test_two_process_ddp_matches_one_process(cache_url: str, tmp_path: Path) -> None:
    torch.set_num_threads(1)
    single = train(cache_url, tmp_path / "one", _cfg(2, batch_size=2))
    mp.spawn(_ddp_worker, args=(2, free_port(), cache_url, str(tmp_path / "two")), nprocs=2, join=True)
    two = _losses(tmp_path / "two")
    assert len(two) == 2
    assert two == pytest.approx(list(single.losses), rel=1e-5)
    a = load_checkpoint(tmp_path / "one" / "checkpoint.pt")["model"]
    b = load_checkpoint(tmp_path / "two" / "checkpoint.pt")["model"]
    for k in a:
        # Adam divides by sqrt(v): a weight whose gradient is ~1e-9 (summed in another order
        # by the all-reduce) can move by a few 1e-6 more in one of the runs (with the
        # row-segment input channels, whose weights see tiny gradients: up to 8e-5, and
        # 2.4e-4 seen once in 36,864 weights of one layer).
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=5e-4)


def test_checkpoint_loads_weights_only_and_rebuilds_the_model(cache_url: str, tmp_path: Path) -> None:
    cfg = _cfg(1)
    train(cache_url, tmp_path / "run", cfg)
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert set(state) >= {"model", "optimizer", "data", "config", "step"}
    model, saved = load_model(tmp_path / "run")
    assert saved == cfg
    batch = collate([make_sample(0)])
    out = model(batch)
    assert out["box"].shape[1] == 30
    assert not model.training


class _Evil:
    def __reduce__(self) -> tuple:
        return (os.system, ("echo pwned",))


def test_pickled_objects_are_refused(tmp_path: Path) -> None:
    p = tmp_path / "checkpoint.pt"
    torch.save({"format": "rvmodel-checkpoint-1", "model": _Evil()}, p)
    with pytest.raises(InputError, match="unreadable checkpoint"):
        load_checkpoint(p)
    (tmp_path / "junk.pt").write_bytes(b"not a zip")
    with pytest.raises(InputError, match=r"junk\.pt"):
        load_checkpoint(tmp_path / "junk.pt")


def test_existing_run_needs_resume_and_matching_config(cache_url: str, tmp_path: Path) -> None:
    train(cache_url, tmp_path / "run", _cfg(1))
    with pytest.raises(ConfigError, match="pass --resume"):
        train(cache_url, tmp_path / "run", _cfg(2))
    with pytest.raises(ConfigError, match="config differs"):
        train(cache_url, tmp_path / "run", _cfg(2, batch_size=3), resume=True)


@pytest.mark.parametrize("fusion", ["incremental", "late", "early"])
def test_trains_on_real_samples(tiny_cache: object, tmp_path: Path, fusion: str) -> None:
    """The real chain's samples (synthetic nuScenes -> devkit -> range view -> cache)."""
    cfg = _cfg(2, batch_size=1, crop_width=0).with_overrides(fusion=fusion)  # full 32 x 1024
    result = train(tiny_cache.url, tmp_path / fusion, cfg)  # type: ignore[attr-defined]
    with (tmp_path / fusion / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2
    assert all(torch.isfinite(torch.tensor(result.losses)))
    assert all(float(r["cls_loss"]) > 0 for r in rows)
    assert any(float(r["reg_loss"]) > 0 for r in rows), "no vehicle cell in the cropped view"


def test_cli_train(cache_url: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    rc = rvmodel_main(["train", "--cache", cache_url, "--out", str(out), "--config", str(TINY),
                       "--fusion", "late", "--steps", "2", "--no-progress"])
    assert rc == 0
    assert len(_losses(out)) == 2
    assert load_checkpoint(out / "checkpoint.pt")["config"]["model"]["fusion"] == "late"
    bad = tmp_path / "bad.toml"
    bad.write_text("[model]\nfusion = 'sideways'\n")
    assert rvmodel_main(["train", "--cache", cache_url, "--out", str(tmp_path / "x"),
                         "--config", str(bad)]) == 2
    assert "model.fusion" in capsys.readouterr().err


def test_schedule_is_the_papers_exponential_decay_rescaled() -> None:
    paper = TrainConfig().train  # 150k steps would decay every 250 steps
    long = replace(paper, steps=150_000)
    assert long.decay_every == 250
    assert long.lr_at(0) == long.lr_at(249) == pytest.approx(2e-3)
    assert long.lr_at(250) < long.lr_at(249)
    assert long.lr_at(149_999) == pytest.approx(2e-5, rel=0.01)
    short = replace(paper, steps=3000)  # 20x shorter: a decay every 5 steps, same range
    assert short.decay_every == 5
    assert short.lr_at(4) == short.lr_at(0)
    assert short.lr_at(1500) == pytest.approx(long.lr_at(75_000))
    ratio = short.lr_at(10) / short.lr_at(5)
    assert short.lr_at(15) / short.lr_at(10) == pytest.approx(ratio)  # exponential


@pytest.mark.parametrize(("toml", "message"), [
    ("[model]\nwidth = 3\n", r"\[model\] unknown keys \['width'\]"),
    ("[model]\nbackbone_channels = [16, 30]\ngroups = 4\n", "30 is not a multiple of groups=4"),
    ("[data]\nbatch_size = 0\n", "data.batch_size"),
    ("[optim]\n", "unknown tables"),
    ("[train\n", "invalid TOML"),
])
def test_bad_configs_name_the_problem(tmp_path: Path, toml: str, message: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(toml)
    with pytest.raises(ConfigError, match=message):
        TrainConfig.from_toml(p)


def test_config_round_trips_through_a_checkpoint_dict() -> None:
    cfg = TrainConfig.from_toml(TINY).with_overrides(fusion="early", steps=7)
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_trains_on_cuda_with_bf16(cache_url: str, tmp_path: Path) -> None:
    result = train(cache_url, tmp_path / "gpu", _cfg(3))
    assert all(torch.isfinite(torch.tensor(result.losses)))
    model, _ = load_model(tmp_path / "gpu", map_location="cuda")
    assert next(model.parameters()).is_cuda
