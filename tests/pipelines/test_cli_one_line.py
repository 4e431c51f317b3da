"""Errors re-raised from a DataLoader worker (rvmodel train with data.num_workers > 0) print as
one line: the original message, not the worker's traceback."""

from __future__ import annotations

import pytest
import torch

from pipelines.cli_rvdata import one_line
from rvdata.errors import CorruptionError, RVDataError


class _Damaged(torch.utils.data.Dataset):
    def __len__(self) -> int:
        return 2

    def __getitem__(self, i: int) -> int:
        raise CorruptionError("part scene-0061: sample 1: shard index entry unset")


def test_worker_error_keeps_its_message_on_one_line() -> None:
    loader = torch.utils.data.DataLoader(_Damaged(), num_workers=1)
    with pytest.raises(RVDataError) as info:
        next(iter(loader))
    assert "Original Traceback" in str(info.value)  # torch's rewrap: many lines
    assert one_line(info.value) == "part scene-0061: sample 1: shard index entry unset"


def test_plain_messages_keep_their_first_line() -> None:
    assert one_line(ValueError("bad value\nmore")) == "bad value"
    assert one_line(RuntimeError("")) == ""
