"""One error hierarchy for rvfuse. Messages name the bad value and where it came from."""

from __future__ import annotations


class RVDataError(Exception):
    """Base class of every error rvfuse raises on purpose."""


class InputError(RVDataError):
    """Bad source data. The message names the file (and the scene when known)."""

    def __init__(self, message: str, *, path: str | None = None, scene: str | None = None) -> None:
        self.path = path
        self.scene = scene
        prefix = ""
        if scene is not None:
            prefix += f"scene {scene}: "
        if path is not None:
            prefix += f"{path}: "
        super().__init__(prefix + message)


class SchemaError(RVDataError):
    """A cache written by another format version, or a cache that breaks its own schema."""


class ConfigError(RVDataError):
    """A bad configuration value; the message names the key and the source file."""


class CorruptionError(RVDataError):
    """Stored data is damaged or missing (a checksum, a size, a chunk never written, a lost
    file or group); the message names the part and sample."""
