"""nuScenes vocabularies: categories, attributes, visibility levels, locations, scene names.

Scene names are the official ones, so nuscenes-devkit's `nuscenes.utils.splits` assigns
synthetic scenes to mini_train / mini_val (v1.0-mini) or train / val (v1.0-trainval).
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

from rvdata.errors import ConfigError

VERSIONS = ("v1.0-mini", "v1.0-trainval")

# v1.0-mini scenes in the order of the official release (mini_val: scene-0103, scene-0916).
MINI_SCENES = (
    "scene-0061", "scene-0103", "scene-0553", "scene-0655", "scene-0757",
    "scene-0796", "scene-0916", "scene-1077", "scene-1094", "scene-1100",
)
MINI_VAL_SCENES = ("scene-0103", "scene-0916")  # nuscenes-devkit's splits.mini_val

CATEGORIES = (
    ("animal", "All animals, e.g. cats, rats, dogs, deer, birds."),
    ("human.pedestrian.adult", "Adult subcategory."),
    ("human.pedestrian.child", "Child subcategory."),
    ("human.pedestrian.construction_worker", "Construction worker"),
    ("human.pedestrian.personal_mobility", "A small electric or self-propelled vehicle."),
    ("human.pedestrian.police_officer", "Police officer."),
    ("human.pedestrian.stroller", "Strollers."),
    ("human.pedestrian.wheelchair", "Wheelchairs."),
    ("movable_object.barrier", "Temporary road barrier placed in the scene."),
    ("movable_object.debris", "Movable object that is left on the driveable surface."),
    ("movable_object.pushable_pullable", "Objects that a pedestrian may push or pull."),
    ("movable_object.trafficcone", "All types of traffic cone."),
    ("static_object.bicycle_rack", "Area or device intended to park or secure the bicycles."),
    ("vehicle.bicycle", "Human or electric powered 2-wheeled vehicle designed to travel at lower speeds."),
    ("vehicle.bus.bendy", "Bendy bus subcategory."),
    ("vehicle.bus.rigid", "Rigid bus subcategory."),
    ("vehicle.car", "Vehicle designed primarily for personal use, e.g. sedans, hatch-backs, wagons, vans."),
    ("vehicle.construction", "Vehicles primarily designed for construction. Typically very slow moving."),
    ("vehicle.emergency.ambulance", "All types of ambulances."),
    ("vehicle.emergency.police", "All types of police vehicles."),
    ("vehicle.motorcycle", "Gasoline or electric powered 2-wheeled vehicle designed to move rapidly."),
    ("vehicle.trailer", "Any vehicle trailer, both for trucks, cars and bikes."),
    ("vehicle.truck", "Vehicles primarily designed to haul cargo including pick-ups, lorrys, trucks."),
)

ATTRIBUTES = (
    ("vehicle.moving", "Vehicle is moving."),
    ("vehicle.stopped", "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move."),
    ("vehicle.parked", "Vehicle is stationary (usually for longer duration) with no immediate intent to move."),
    ("cycle.with_rider", "There is a rider on the bicycle or motorcycle."),
    ("cycle.without_rider", "There is NO rider on the bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
)

VISIBILITIES = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)

LOCATIONS = ("singapore-onenorth", "boston-seaport", "singapore-queenstown", "singapore-hollandvillage")


def scene_names(version: str, count: int) -> list[str]:
    """The first `count` official scene names of `version` (trainval: train + val, by number)."""
    if version not in VERSIONS:
        raise ConfigError(f"synth version: expected one of {', '.join(VERSIONS)}, got {version!r}")
    if count < 1:
        raise ConfigError(f"synth scenes: expected >= 1, got {count}")
    if version == "v1.0-mini":
        if count > len(MINI_SCENES):
            raise ConfigError(
                f"synth: v1.0-mini has {len(MINI_SCENES)} scenes, {count} requested; use version v1.0-trainval")
        return list(MINI_SCENES[:count])
    names = sorted(_devkit_split("train") + _devkit_split("val"))
    if count > len(names):
        raise ConfigError(f"synth: v1.0-trainval has {len(names)} scenes, {count} requested")
    return names[:count]


def _devkit_split(name: str) -> list[str]:
    """A scene list of nuscenes-devkit's nuscenes/utils/splits.py, read from its source.

    Importing the module would load the whole devkit (NuScenes, sklearn, ...: seconds);
    the lists are plain literals, so they are evaluated with ast.literal_eval instead.
    """
    spec = importlib.util.find_spec("nuscenes")
    if spec is None or not spec.submodule_search_locations:
        raise ConfigError("synth: v1.0-trainval scene names need nuscenes-devkit installed")
    path = Path(next(iter(spec.submodule_search_locations))) / "utils" / "splits.py"
    literals: dict[str, list[str]] = {}
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            target = node.targets[0].id
            if isinstance(node.value, ast.List):
                literals[target] = ast.literal_eval(node.value)
    if name == "train":  # train = sorted(set(train_detect + train_track)) in the devkit
        return sorted(set(literals["train_detect"]) | set(literals["train_track"]))
    return list(literals[name])
