"""Source-independent plan checks (pipelines.plan_checks) on real MCAP plans: a step back in
time, an implausible jump of the sensor and a log without any usable pose fail the scene
naming the file, the scene and the sweep; a sound plan passes. Also: plain progress lines
(pipelines.progress) when the stream is not a terminal."""

from __future__ import annotations

import dataclasses
import io

import numpy as np
import pytest

from pipelines.plan_checks import check_plans, plan_problem
from pipelines.progress import Progress
from rvdata.errors import InputError
from rvdata.plan import ScenePlan
from rvdata.sources.mcap import McapSourceConfig, plan_mcap
from rvdata.synth.mcap_writer import generate_mcap


@pytest.fixture(scope="module")
def mcap_plan(tmp_path_factory: pytest.TempPathFactory) -> ScenePlan:
    logs = generate_mcap(tmp_path_factory.mktemp("plan_checks"), "foxglove", scenes=1,
                         seconds=1.5, seed=8)
    [plan] = plan_mcap(list(logs.files), McapSourceConfig())
    return plan


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def test_sound_plan_passes(mcap_plan: ScenePlan) -> None:
    assert plan_problem(mcap_plan) is None
    failures: list[InputError] = []
    assert check_plans([mcap_plan], failures) == [mcap_plan]
    assert failures == []


def test_timestamp_step_back_fails_naming_file_scene_and_sweep(mcap_plan: ScenePlan) -> None:
    ts = mcap_plan.timestamps_us.copy()
    ts[4], ts[5] = ts[5], ts[4]
    bad = dataclasses.replace(mcap_plan, timestamps_us=_readonly(ts))
    failures: list[InputError] = []
    assert check_plans([bad], failures) == []
    [e] = failures
    assert e.scene == mcap_plan.scene
    assert e.path == mcap_plan.sweep_paths[5]
    assert f"sweep 5 ({mcap_plan.sweep_tokens[5]})" in str(e)
    assert "does not follow" in str(e)


def test_sensor_jump_fails_as_implausible_motion(mcap_plan: ScenePlan) -> None:
    poses = mcap_plan.global_SE3_sensor.copy()
    poses[7, 0, 3] += 100.0  # 100 m in 50-100 ms
    e = plan_problem(dataclasses.replace(mcap_plan, global_SE3_sensor=_readonly(poses)))
    assert e is not None
    assert "m/s" in str(e)
    assert "sweep 7" in str(e)
    assert mcap_plan.scene in str(e)


def test_no_usable_pose_fails(mcap_plan: ScenePlan) -> None:
    poses = np.full_like(mcap_plan.global_SE3_sensor, np.nan)
    e = plan_problem(dataclasses.replace(mcap_plan, global_SE3_sensor=_readonly(poses)))
    assert e is not None
    assert "usable pose" in str(e)


def test_progress_off_a_terminal_is_plain_lines() -> None:
    stream = io.StringIO()
    with Progress(10, unit="frame", desc="build", stream=stream, every_s=0.0) as bar:
        bar.postfix("scenes 1/2")
        for _ in range(10):
            bar.update(1)
    text = stream.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert len(lines) == 11  # one per update (every_s=0) and the final one
    assert lines[-1].startswith("build: 10/10 frames (100%), ")
    assert lines[-1].endswith(", scenes 1/2")
    quiet = io.StringIO()
    with Progress(10, unit="frame", desc="build", stream=quiet, every_s=3600) as bar:
        bar.update(10)
    assert len(quiet.getvalue().splitlines()) == 1  # only the closing line in an hour
