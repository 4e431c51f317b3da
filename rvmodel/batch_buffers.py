"""Batch tensors as one allocation, and a DataLoader worker's buffers reused across batches.

A ``BatchBuffer`` is one batch's tensors carved out of one allocation: every fixed-size key
for up to ``capacity`` samples, then a tail that holds the object tensors (padded to the
batch's M) and ``index``. In a DataLoader worker the allocation is shared memory, so the
whole batch is one file handed to the training process (torch passes one file descriptor
per storage, through a socket round trip each).

Reuse (issue 16). A fresh 72 MB shared-memory batch (8 dense samples) costs its worker
about 3 of ~9.4 CPU ms per sample: creating the file, the kernel zero-filling and mapping
its pages, freeing them again. ``BatchRing`` (worker side) keeps up to ``RING_SLOTS``
buffers and refills one only once the training process holds no reference to the batch it
last carried; ``LeaseTable`` (training side, driven by ``StreamLoader``) tells it when:

* the two share a small int8 table, one row per worker, one column per slot: the worker
  sets its slot to 1 when it starts filling it, the training side sets it back to 0;
* a slotted batch carries ``SLOT_KEY`` = (worker, slot, inode, device) of its shared file,
  which ``StreamLoader`` pops before handing the batch on;
* the training side sets 0 once the storage it rebuilt for that file has died. It finds
  that storage through the weak reference torch's own IPC cache keeps per shared file
  (``torch.multiprocessing.reductions.shared_cache``, keyed by the file's inode and
  device): every storage the process unpickles for the file is registered there, and a
  pinned batch's shared storage (dropped by the pin thread after its copy) is tracked
  the same way. A batch whose file is not found there is never released (its slot stays
  taken: safe);
* a worker with no free slot allocates a fresh buffer, exactly the unpooled path. So a
  batch is never overwritten while anything in the training process holds any of its
  tensors (or views of them); holding batches only costs the reuse.

Limitation: a batch handed on to a third process (a queue to a logger, say) must be
cloned there or here: that process's mapping is not tracked.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import get_worker_info

SLOT_KEY = "_batch_slot"  # (worker, slot, inode, device); popped by StreamLoader
RING_SLOTS = 6  # >= prefetch_factor (2) + the batch the trainer holds + the one it is taking + spares
_ALIGN = 64


def torch_dtype(dtype: np.dtype[Any]) -> torch.dtype:
    return torch.from_numpy(np.empty(0, dtype)).dtype


def empty(shape: tuple[int, ...], dtype: np.dtype[Any]) -> torch.Tensor:
    """An uninitialised tensor; in a DataLoader worker in shared memory, as torch's default
    collate makes them (else pickling the batch copies every tensor into shared memory once
    more: 4.2 ms per dense sample, bench/bench_cache.py)."""
    tdtype = torch_dtype(dtype)
    if get_worker_info() is None:
        return torch.empty(shape, dtype=tdtype)
    nbytes = max(1, int(np.prod(shape)) * np.dtype(dtype).itemsize)
    storage = torch.UntypedStorage._new_shared(nbytes)
    if nbytes >= 1 << 20:
        _populate(storage.data_ptr(), nbytes)
    return torch.empty(0, dtype=tdtype).set_(storage).view(shape)


_MADV_POPULATE_WRITE = 23  # Linux >= 5.14
_madvise: Any = None


def _populate(ptr: int, nbytes: int) -> None:
    """Map a fresh shared-memory buffer's pages in one madvise call instead of one page
    fault per 4 KiB page on first write; a no-op where the kernel lacks it."""
    global _madvise
    if _madvise is None:
        import ctypes
        import ctypes.util

        try:
            f = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True).madvise
            f.argtypes, f.restype = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int], ctypes.c_int
            _madvise = f
        except (OSError, AttributeError):
            _madvise = False
    if _madvise:
        start = ptr - ptr % 4096
        _madvise(start, nbytes + ptr - start, _MADV_POPULATE_WRITE)


def _aligned(n: int) -> int:
    return -(-n // _ALIGN) * _ALIGN


class BatchBuffer:
    """One batch's tensors as views of one allocation (``empty``: shared memory in a worker).

    ``fixed``: key -> (per-sample shape, numpy dtype), laid out for ``capacity`` samples;
    then ``tail_bytes`` for ``tail`` (object tensors, index). ``slot``: (worker, slot) of a
    ``BatchRing`` buffer, None for a one-off buffer.
    """

    def __init__(self, fixed: dict[str, tuple[tuple[int, ...], np.dtype[Any]]], capacity: int,
                 tail_bytes: int, slot: tuple[int, int] | None = None) -> None:
        self.layout = _layout(fixed, capacity)
        self.capacity, self.tail_bytes, self.slot = int(capacity), int(tail_bytes), slot
        self._fixed: dict[str, tuple[int, tuple[int, ...], np.dtype[Any]]] = {}
        total = 0
        for k, (shape, dtype) in fixed.items():
            self._fixed[k] = (total, tuple(shape), np.dtype(dtype))
            total += _aligned(int(np.prod((capacity, *shape))) * np.dtype(dtype).itemsize)
        self._tail_start = total
        self.tensor = empty((total + self.tail_bytes,), np.dtype(np.uint8))  # (bytes,)
        self.file_id: tuple[int, int] | None = None  # (inode, device) of its shared file
        self.tail_short = 0  # bytes a ``tail`` call needed and did not find

    def _view(self, start: int, shape: tuple[int, ...], dtype: np.dtype[Any]) -> torch.Tensor:
        n = int(np.prod(shape)) * dtype.itemsize
        return self.tensor[start : start + n].view(torch_dtype(dtype)).view(shape)

    def fixed(self, B: int) -> dict[str, torch.Tensor]:
        """(B, ...) tensors of the fixed keys, B <= capacity (uninitialised: stale in a reused buffer)."""
        if not 0 < B <= self.capacity:
            raise ValueError(f"batch of {B} samples in a buffer for {self.capacity}")
        return {k: self._view(start, (B, *shape), dtype) for k, (start, shape, dtype) in self._fixed.items()}

    def tail(self, specs: Sequence[tuple[tuple[int, ...], np.dtype[Any]]]) -> list[torch.Tensor] | None:
        """Tensors of these (shape, dtype) in the tail, zero-filled; None if they do not fit."""
        out, pos = [], self._tail_start
        for shape, dtype in specs:
            dtype = np.dtype(dtype)
            n = int(np.prod(shape)) * dtype.itemsize
            if pos + n > self._tail_start + self.tail_bytes:
                self.tail_short = tail_nbytes(specs)
                return None
            out.append(self._view(pos, tuple(shape), dtype))
            pos += _aligned(n)
        self.tensor[self._tail_start : pos].zero_()
        return out

    def slot_tag(self) -> tuple[int, int, int, int] | None:
        """``SLOT_KEY``'s value for a ring buffer in shared memory, else None."""
        if self.slot is None:
            return None
        if self.file_id is None:
            try:
                fd, _ = self.tensor.untyped_storage()._share_fd_cpu_()
                st = os.fstat(fd)
            except (RuntimeError, OSError):  # not fd-shared (sharing strategy file_system)
                self.slot = None
                return None
            self.file_id = (int(st.st_ino), int(st.st_dev))
        return (*self.slot, *self.file_id)


class BatchRing:
    """A worker's ``BatchBuffer`` slots (see the module docstring); ``lease``: the shared
    (workers, RING_SLOTS) int8 table, None for one-off buffers every batch."""

    def __init__(self, lease: torch.Tensor | None, worker: int) -> None:
        self._lease = lease.numpy()[worker] if lease is not None and get_worker_info() is not None else None
        self._worker = worker
        self._bufs: list[BatchBuffer | None] = [None] * (len(self._lease) if self._lease is not None else 0)
        self.tail_bytes = 1 << 16  # grows when a batch's objects do not fit (``grow_tail``)

    def acquire(self, fixed: dict[str, tuple[tuple[int, ...], np.dtype[Any]]], capacity: int) -> BatchBuffer:
        """A free slot's buffer (marked taken), else a one-off buffer."""
        if self._lease is not None:
            for s, buf in enumerate(self._bufs):
                if self._lease[s] != 0:
                    continue
                self._lease[s] = 1
                if buf is None or buf.layout != _layout(fixed, capacity) or buf.tail_bytes < self.tail_bytes:
                    buf = self._bufs[s] = BatchBuffer(fixed, capacity, self.tail_bytes, (self._worker, s))
                return buf
        return BatchBuffer(fixed, capacity, self.tail_bytes)

    def grow_tail(self, nbytes: int) -> None:
        """A batch needed ``nbytes`` of tail: slots are remade that large when next free."""
        self.tail_bytes = max(self.tail_bytes, 2 * nbytes)


def _layout(fixed: dict[str, tuple[tuple[int, ...], np.dtype[Any]]], capacity: int) -> tuple[Any, ...]:
    return (tuple((k, tuple(s), np.dtype(d).str) for k, (s, d) in fixed.items()), int(capacity))


def tail_nbytes(specs: Sequence[tuple[tuple[int, ...], np.dtype[Any]]]) -> int:
    return sum(_aligned(int(np.prod(s)) * np.dtype(d).itemsize) for s, d in specs)


class LeaseTable:
    """The training side of buffer reuse: the shared table, and the batches received from
    ring slots whose storage may still be alive here (see the module docstring)."""

    def __init__(self, num_workers: int) -> None:
        self.table = torch.zeros((num_workers, RING_SLOTS), dtype=torch.int8).share_memory_()
        self._flags = self.table.numpy()
        self._held: list[tuple[int, int, Any]] = []

    def received(self, batch: dict[str, Any]) -> dict[str, Any]:
        """Pops ``SLOT_KEY``; the slot is released once its storage here has died."""
        tag = batch.pop(SLOT_KEY, None)
        if tag is not None:
            from torch.multiprocessing.reductions import shared_cache

            w, s, inode, device = (int(x) for x in tag)
            ref = shared_cache.get((inode, device))
            if ref is not None:  # not found: never released, the worker allocates past it
                self._held.append((w, s, ref))
        return batch

    def release_dead(self) -> int:
        """Frees the slots of batches nothing here refers to any more; -> slots still held."""
        held = []
        for w, s, ref in self._held:
            if ref.expired():
                self._flags[w, s] = 0
            else:
                held.append((w, s, ref))
        self._held = held
        return len(held)
