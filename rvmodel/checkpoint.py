"""Atomic, pickle-free training checkpoints.

A checkpoint is one ``.pt`` file holding only tensors and primitive containers (model and
optimizer state dicts, the data position, the config as ``TrainConfig.to_dict()``), so it
loads with ``torch.load(..., weights_only=True)``: opening a checkpoint never runs code.
It is written to a temporary file in the same directory and moved into place with
``os.replace``, so a reader (or a resumed run) never sees half a checkpoint.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import torch

from rvdata.errors import InputError
from rvmodel.config import TrainConfig
from rvmodel.model import RVFuseNet

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "checkpoint.pt"
FORMAT = "rvmodel-checkpoint-1"


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Write ``state`` (plus a format tag) atomically to ``path``."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    try:
        torch.save({"format": FORMAT, **state}, tmp)
        os.replace(tmp, p)
    finally:
        tmp.unlink(missing_ok=True)
    log.debug("checkpoint: wrote %s (step %s)", p, state.get("step"))
    return p


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint with ``weights_only=True``; InputError if unreadable or foreign."""
    p = Path(path)
    try:
        state = torch.load(p, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise InputError("checkpoint not found", path=str(p)) from None
    except Exception as e:  # a torch / zip / unpickler error: the file is not ours or is broken
        raise InputError(f"unreadable checkpoint ({type(e).__name__}: {e})", path=str(p)) from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise InputError(f"not an {FORMAT} file", path=str(p))
    return state


def load_model(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[RVFuseNet, TrainConfig]:
    """The trained model (eval mode) and its config from a checkpoint or run directory.

    A run trained with ``train.ema_decay > 0`` loads its averaged weights (``state["ema"]``):
    those are the model the run is evaluated and exported with.
    """
    p = Path(path)
    if p.is_dir():
        p = p / CHECKPOINT_NAME
    state = load_checkpoint(p, map_location)
    cfg = TrainConfig.from_dict(state["config"], source=str(p))
    model = RVFuseNet(cfg.model)
    model.load_state_dict(state["ema"] if "ema" in state else state["model"])
    return model.eval(), cfg
