"""Logs of two sensor families, as their ROS 2 drivers publish them, built with the vendor's
own calibration file (tests/data/sensors/).

* an Ouster OS1-128 (the unit's metadata JSON): three 1024-column scans, organized 128 x
  1024 PointCloud2 in ``os_sensor``, ring 0 = the top beam, staggered columns, poses on /tf;
* a Velodyne VLP-32C (the driver's calibration YAML): three scans, unorganized, ring 0 =
  the lowest laser, frame ``velodyne``, no poses (``--static-pose``).

`rvdata build mcap --sensor FILE --lidar-topic ... --lidar-frame ... --num-sweeps 2` exits 0
and keeps >= 99% (Ouster) / >= 98% (Velodyne) of the points >= min range, counted on the
log itself; every row of the cache's native images lies at the vendor table's elevation
(upright); the calibration is stored whole in rvcache.json. The same logs with the wrong
profile or their rings flipped fail with one line each. A model trains on the 128-beam cache.
"""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pipelines.cli_rvdata import main
from pipelines.report import read_report
from rvdata.cache import open_cache
from rvdata.errors import InputError
from rvdata.rings import tolerance_deg
from rvdata.sensors import SensorSpec, resolve_sensor
from rvdata.sources.mcap import McapSourceConfig, plan_mcap_file, read_mcap_sweep
from rvdata.synth import SynthConfig, simulate_scene
from rvdata.synth.mcap_writer import write_mcap_scene

DATA = Path(__file__).resolve().parents[1] / "data" / "sensors"
OUSTER = {"cal": DATA / "os1_128_metadata.json", "topic": "/ouster/points", "frame": "os_sensor",
          "wrong": "os0_128", "floor": 0.99, "flags": []}
VELODYNE = {"cal": DATA / "vlp32c.yaml", "topic": "/velodyne_points", "frame": "velodyne",
            "wrong": "hdl32", "floor": 0.98, "flags": ["--static-pose"]}
FAR_M = 5.0
ELEVATION = 5  # features channel (rvdata.derive: range, azimuth, intensity, r0, theta0, elevation)


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, Path]]:
    """Per family: the log as the driver writes it, and the same log with its rings flipped."""
    root = tmp_path_factory.mktemp("sensor_logs")
    out: dict[str, dict[str, Path]] = {}
    for name, fam in (("ouster", OUSTER), ("velodyne", VELODYNE)):
        cfg = SynthConfig(seconds=0.4, seed=2, sensor=str(fam["cal"]), sweep_hz=10.0,
                          keyframe_every=2)
        sim = simulate_scene(0, config=cfg)
        out[name] = {"log": root / f"{name}.mcap", "flipped": root / f"{name}_flipped.mcap"}
        write_mcap_scene(sim, out[name]["log"], "ros2", scene=name)
        write_mcap_scene(sim, out[name]["flipped"], "ros2", scene=name, flip_rings=True)
    return out


def _argv(log: Path, fam: dict, out: Path, sensor: str) -> list[str]:  # type: ignore[type-arg]
    return ["build", "mcap", "--input", str(log), "--sensor", sensor, "--lidar-topic", fam["topic"],
            "--lidar-frame", fam["frame"], "--num-sweeps", "2", *fam["flags"], "--out", str(out),
            "--workers", "1", "--quiet"]


@pytest.fixture(scope="module")
def caches(logs: dict[str, dict[str, Path]], tmp_path_factory: pytest.TempPathFactory
           ) -> dict[str, tuple[Path, int]]:
    root = tmp_path_factory.mktemp("sensor_caches")
    return {name: (root / name, main(_argv(logs[name]["log"], fam, root / name, str(fam["cal"]))))
            for name, fam in (("ouster", OUSTER), ("velodyne", VELODYNE))}


def beam_elevation_deg(features: np.ndarray, spec: SensorSpec) -> np.ndarray:
    """(6, H, W) features of a sweep -> (H, W) each cell's elevation seen from its row's
    beam origin: ``beam_origin_m`` out from the axis, ``beam_origin_z_m`` up."""
    r, el = features[0].astype(np.float64), features[ELEVATION].astype(np.float64)
    z = r * np.sin(el)
    rho = r * np.cos(el) - spec.beam_origin_m
    if spec.beam_origin_z_m:
        z = z - np.asarray(spec.beam_origin_z_m)[:, None]
    return np.degrees(np.arctan2(z, rho))


def _source(fam: dict) -> McapSourceConfig:  # type: ignore[type-arg]
    static = (0, 0, 0, 1, 0, 0, 0) if fam["flags"] else ()
    return replace(McapSourceConfig.defaults("ros2"), lidar_topic=fam["topic"],
                   lidar_frame=fam["frame"], static_pose=static)


@pytest.mark.parametrize(("name", "fam"), [("ouster", OUSTER), ("velodyne", VELODYNE)])
def test_vendor_log_builds_upright_and_keeps_its_points(
        name: str, fam: dict, logs: dict, caches: dict) -> None:  # type: ignore[type-arg]
    out, rc = caches[name]
    assert rc == 0
    spec = resolve_sensor(str(fam["cal"]))
    cache = open_cache(str(out))
    assert SensorSpec.from_dict(cache.spec["sensor"]) == spec  # the calibration, stored whole
    assert len(cache) == 2  # three sweeps, K = 2
    h, w = spec.shape
    # the raw sweeps, read back from the log (no profile): points >= min range per sweep
    plan = plan_mcap_file(str(logs[name]["log"]), _source(fam))
    raw = {int(t): read_mcap_sweep(plan, i) for i, t in enumerate(plan.timestamps_us)}
    table = np.asarray(spec.elevations_deg)
    tol = tolerance_deg(spec)
    for i in range(len(cache)):
        sample = cache[i]
        t = int(sample["sweep_timestamps_us"][-1])
        pts = raw[t]
        in_range = int(np.count_nonzero(np.linalg.norm(pts[:, :3], axis=1) >= spec.min_range_m))
        kept = int(sample["valid"][-1].sum())
        assert kept >= fam["floor"] * in_range, (kept, in_range)
        # upright: each row's far cells lie at that row's elevation in the vendor's table,
        # seen from the beams' origin as the vendor gives it (beam_origin_m, beam_origin_z_m)
        el = beam_elevation_deg(sample["features"][-1], spec)  # (H, W)
        far = sample["valid"][-1] & (sample["features"][-1, 0] >= FAR_M)
        rows = [r for r in range(h) if far[r].sum() >= 10]
        assert len(rows) >= 0.75 * h
        for r in rows:
            assert abs(np.median(el[r][far[r]]) - table[r]) < tol[r] / 2, r
        assert sample["features"].shape == (2, 6, h, w)


@pytest.mark.parametrize(("name", "fam"), [("ouster", OUSTER), ("velodyne", VELODYNE)])
def test_wrong_profile_or_flipped_rings_fail_in_one_line(
        name: str, fam: dict, logs: dict, tmp_path: Path) -> None:  # type: ignore[type-arg]
    spec = resolve_sensor(str(fam["cal"]))
    for log, sensor in ((logs[name]["flipped"], spec), (logs[name]["log"], resolve_sensor(fam["wrong"]))):
        plan = plan_mcap_file(str(log), _source(fam), sensor=sensor)
        with pytest.raises(InputError, match=rf"ring \d+ does not fit sensor '{re.escape(sensor.name)}'") as e:
            read_mcap_sweep(plan, 0)
        msg = str(e.value)
        assert "\n" not in msg
        assert str(log) in msg
        assert msg.count(" deg") >= 2  # both elevations
    if name == "ouster":  # and through the command line: the scene fails, exit 1
        out = tmp_path / "flipped"
        assert main(_argv(logs[name]["flipped"], fam, out, str(fam["cal"]))) == 1
        (failed,) = read_report(str(out))["failed"]
        assert "does not fit sensor" in failed["reason"]
        assert "\n" not in failed["reason"]


def test_a_tiny_model_trains_on_the_128_beam_cache(caches: dict, tmp_path: Path) -> None:  # type: ignore[type-arg]
    import torch

    from rvmodel.config import TrainConfig
    from rvmodel.train import train

    out, rc = caches["ouster"]
    assert rc == 0
    tiny = TrainConfig.from_toml(Path(__file__).resolve().parents[2] / "pipelines" / "configs"
                                 / "train-tiny.toml")
    cfg = replace(tiny, model=replace(tiny.model, num_sweeps=2),
                  data=replace(tiny.data, batch_size=1, crop_width=32),
                  train=replace(tiny.train, steps=2, checkpoint_every=2))
    result = train(str(out), tmp_path / "run", cfg)
    assert result.step == 2
    assert all(torch.isfinite(torch.tensor(result.losses)))
