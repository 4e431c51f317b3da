"""The optional parts of rvfuse: which extra brings which module, and the one line a command
prints when its extra is not installed.

``pip install rvfuse`` is the cache reader (numpy, zarr, numcodecs, pyarrow, crc32c,
zstandard, fsspec, jsonschema): ``rvdata.open_cache``, ``rvdata validate``, ``rvdata inspect``
and ``rvdata --help``. Every other module is imported inside the function that needs it, so a
missing one surfaces as a ``ModuleNotFoundError`` only when that function runs. The command
lines (pipelines/cli_rvdata.py) check a command's extras before it runs (``check_command``)
and turn a later ``ModuleNotFoundError`` into the same one line (``as_missing_extra``); library
code that wants to say so up front calls ``require``:

    >>> require("nuscenes", "nuscenes.nuscenes", what="rvdata build nuscenes")  # doctest: +SKIP
    MissingExtraError: rvdata build nuscenes needs the nuscenes extra: pip install 'rvfuse[nuscenes]'
"""

from __future__ import annotations

import importlib
import importlib.util
from types import ModuleType

from rvdata.errors import ConfigError

# Extra -> the top-level modules (import names) it brings that rvfuse imports. pyproject.toml's
# [project.optional-dependencies] lists the distributions; tests/test_packaging.py checks that
# every extra named here is one of them.
EXTRA_MODULES: dict[str, tuple[str, ...]] = {
    "nuscenes": ("nuscenes", "pyquaternion", "shapely", "cv2"),
    "mcap": ("mcap", "mcap_ros2", "foxglove", "google"),  # google: protobuf
    "train": ("torch", "scipy"),
    "plot": ("matplotlib",),
    "ray": ("ray",),
    "s3": ("s3fs",),
    "fast": ("numba",),
}

# What a command needs besides the core, checked before it runs (so that it fails before it
# touches its output): the command as typed, without options -> extras. Options add theirs
# (``needed_extras``). A module imported further down is still named by the command line's
# ``as_missing_extra``.
COMMAND_EXTRAS: dict[str, tuple[str, ...]] = {
    "rvdata build nuscenes": ("nuscenes",),
    "rvdata build mcap": ("mcap",),
    "rvdata probe": ("mcap",),
    "rvdata render": ("plot",),
    "rvmodel": ("train",),
    "rvmodel export-mcap": ("train", "mcap"),
}
# (command, option, the start of its value) -> extras; an s3:// URL in any option adds s3.
OPTION_EXTRAS: dict[tuple[str, str, str], tuple[str, ...]] = {
    ("rvdata synth", "fmt", "mcap-"): ("mcap", "nuscenes"),  # the MCAP writers; devkit's splits
    ("rvdata build", "engine", "ray"): ("ray",),
}


class MissingExtraError(ConfigError):
    """A command needs an optional dependency that is not installed; the message is one line
    that names the extra to install."""

    def __init__(self, what: str, extra: str, module: str) -> None:
        self.what = what
        self.extra = extra
        self.module = module
        super().__init__(f"{what} needs the {extra} extra: pip install 'rvfuse[{extra}]'")


def extra_for(module: str | None) -> str | None:
    """The extra that brings ``module`` (a dotted import name, e.g. ``ModuleNotFoundError.name``),
    or None for a module no extra brings."""
    if not module:
        return None
    for extra, modules in EXTRA_MODULES.items():
        if any(module == m or module.startswith(m + ".") for m in modules):
            return extra
    return None


def require(extra: str, module: str, *, what: str) -> ModuleType:
    """Import ``module``; without it, raise ``MissingExtraError`` saying that ``what`` (a command
    or a function, as the user would name it) needs ``extra``."""
    if extra not in EXTRA_MODULES:
        raise ValueError(f"unknown extra {extra!r} (known: {sorted(EXTRA_MODULES)})")
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        raise MissingExtraError(what, extra, e.name or module) from e


def installed(module: str) -> bool:
    """True when ``module`` can be imported (found without importing it)."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a parent package that is missing, or a broken spec
        return False


def as_missing_extra(error: ModuleNotFoundError, what: str) -> MissingExtraError | None:
    """``error`` as a ``MissingExtraError`` for ``what`` when an extra brings the missing
    module; None when it is not an optional module (a broken install: let it surface)."""
    extra = extra_for(error.name)
    return None if extra is None else MissingExtraError(what, extra, error.name or "")


def needed_extras(command: str, options: dict[str, object]) -> list[str]:
    """The extras that ``command`` (e.g. "rvdata build nuscenes") needs with ``options`` (its
    parsed arguments, by dest): COMMAND_EXTRAS, then OPTION_EXTRAS, then s3 for an s3:// URL."""

    def within(name: str) -> bool:
        return command == name or command.startswith(name + " ")

    extras = [e for name, es in COMMAND_EXTRAS.items() if within(name) for e in es]
    extras += [e for (name, dest, start), es in OPTION_EXTRAS.items()
               if within(name) and str(options.get(dest, "")).startswith(start) for e in es]
    values = [v for val in options.values() for v in (val if isinstance(val, list | tuple) else [val])]
    if any(isinstance(v, str) and v.startswith(("s3://", "s3a://")) for v in values):
        extras.append("s3")
    return list(dict.fromkeys(extras))


def check_command(command: str, options: dict[str, object]) -> None:
    """Raise ``MissingExtraError`` for the first extra ``command`` needs that is not installed
    (found by its first module, without importing it)."""
    for extra in needed_extras(command, options):
        module = EXTRA_MODULES[extra][0]
        if not installed(module):
            raise MissingExtraError(command, extra, module)
