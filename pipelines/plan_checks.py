"""Checks every ScenePlan gets on the driver, whatever its source, before any conversion.

The nuScenes planner checks its tables itself (rvdata.sources.nuscenes_tables, naming the
table file and record); these are the source-independent checks of the plan it returns, so
that an MCAP log (or any future source) with the same defects fails its scene too, with an
InputError naming the file, the scene and the sweep:

* sweep timestamps strictly increasing (a plan is in time order: a repeat or a step back
  is a bad log time or header stamp);
* at least one sweep with a usable (finite) pose;
* between consecutive sweeps with usable poses, the sensor moves at most MAX_EGO_SPEED_MPS
  (75 m/s, 270 km/h; the same threshold as the nuScenes planner's ego-pose check).
"""

from __future__ import annotations

import numpy as np

from rvdata.errors import InputError
from rvdata.plan import ScenePlan
from rvdata.sources.nuscenes_tables import MAX_EGO_SPEED_MPS


def plan_problem(plan: ScenePlan) -> InputError | None:
    """The first problem of ``plan`` as an InputError, or None when it is sound."""
    n = len(plan.timestamps_us)
    if n == 0:
        return None  # the planner reports scenes without sweeps itself

    def error(i: int, message: str) -> InputError:
        return InputError(f"sweep {i} ({plan.sweep_tokens[i]}): {message}",
                          path=plan.sweep_paths[i], scene=plan.scene)

    ts = np.asarray(plan.timestamps_us, dtype=np.int64)
    back = np.flatnonzero(np.diff(ts) <= 0)
    if back.size:
        i = int(back[0])
        return error(i + 1, f"timestamp {int(ts[i + 1])} us does not follow {int(ts[i])} us "
                            "of the sweep before it")
    poses = np.asarray(plan.global_SE3_sensor, dtype=np.float64)
    usable = np.isfinite(poses).all(axis=(1, 2))
    usable[list(plan.bad_sweeps)] = False
    good = np.flatnonzero(usable)
    if good.size == 0:
        first = min(plan.bad_sweeps) if plan.bad_sweeps else 0
        why = plan.bad_sweeps.get(first, "non-finite pose")
        return error(first, f"none of the {n} sweeps has a usable pose (e.g. {why})")
    if good.size > 1:
        xyz = poses[good, :3, 3]
        speed = np.linalg.norm(np.diff(xyz, axis=0), axis=1) / (np.diff(ts[good]) * 1e-6)
        fast = np.flatnonzero(speed > MAX_EGO_SPEED_MPS)
        if fast.size:
            a, b = int(good[fast[0]]), int(good[fast[0] + 1])
            return error(b, f"the sensor moves {float(speed[fast[0]]):.0f} m/s since sweep {a}, "
                            f"more than the {MAX_EGO_SPEED_MPS:.0f} m/s any vehicle reaches: a bad "
                            "pose or timestamp")
    return None


def check_plans(plans: list[ScenePlan], failures: list[InputError]) -> list[ScenePlan]:
    """The sound plans; an InputError per unsound one is appended to ``failures``."""
    ok = []
    for plan in plans:
        problem = plan_problem(plan)
        if problem is None:
            ok.append(plan)
        else:
            failures.append(problem)
    return ok
