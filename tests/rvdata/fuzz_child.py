"""Child process of tests/rvdata/test_fuzz_cache.py: open damaged caches under caps, report.

``python -m tests.rvdata.fuzz_child CASES.json RESULTS.json MEMORY_BYTES`` reads a list of
``{"name", "root", "pristine", "base"}`` and, for each damaged cache ``root``, runs every read
path (open_cache, every sample through the fast path, read_many, read_zarr, validate,
validate --deep, inspect) under an address-space cap (RLIMIT_AS) and a per-case alarm. Each
operation ends in one of: "ok" (the data equals the pristine cache's sample at the same part
and row), "error <Class>: <message>" (an RVDataError), or "bad ..." (anything else: another
exception, wrong data, a timeout). Every file opened under ``base`` but outside ``root``
(audit hook) is reported too.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import sys
import traceback
from pathlib import Path
from typing import Any

import numpy as np

_watch: dict[str, Any] = {"base": None, "root": None, "outside": []}


def _audit(event: str, args: tuple[Any, ...]) -> None:
    if event != "open" or _watch["base"] is None or not args or not isinstance(args[0], str | bytes):
        return
    path = os.path.realpath(os.fsdecode(args[0]))
    base, root = _watch["base"], _watch["root"]
    if path.startswith(base + os.sep) and not (path == root or path.startswith(root + os.sep)):
        _watch["outside"].append(path)


class _TimeoutError(Exception):
    pass


def _alarm(*_: Any) -> None:
    raise _TimeoutError("time limit")


def _same(got: dict[str, Any], want: dict[str, Any]) -> str | None:
    if set(got) != set(want):
        return f"keys {sorted(set(got) ^ set(want))}"
    for k, w in want.items():
        g = got[k]
        if not isinstance(g, np.ndarray) or g.dtype != w.dtype or g.shape != w.shape:
            return f"{k}: {getattr(g, 'dtype', type(g))} {getattr(g, 'shape', '')}"
        if (list(g) != list(w)) if w.dtype == object else (g.tobytes() != w.tobytes()):
            return f"{k}: values differ"
    return None


def run_case(case: dict[str, Any], pristine: dict[tuple[str, int], dict[str, Any]]) -> dict[str, Any]:
    from rvdata.cache import inspect_cache, open_cache, validate_cache
    from rvdata.errors import RVDataError

    root = case["root"]
    ops: dict[str, str] = {}

    def attempt(op: str, fn: Any) -> Any:
        signal.alarm(int(case.get("seconds", 20)))
        try:
            value = fn()
            ops[op] = "ok"
            return value
        except RVDataError as e:
            msg = str(e)
            ops[op] = f"error {type(e).__name__}: {msg}" if "\n" not in msg else f"bad multi-line: {msg!r}"
        except BaseException as e:  # the finding: anything that is not an RVDataError
            ops[op] = f"bad {type(e).__name__}: {e} | {traceback.format_exc(limit=-3)!r}"
        finally:
            signal.alarm(0)
        return None

    def check_samples(samples: list[dict[str, Any]], cache: Any) -> None:
        parts, rows = cache.manifest["part_path"].to_pylist(), cache.manifest["row"].to_pylist()
        for i, s in enumerate(samples):
            want = pristine.get((parts[i], rows[i]))
            diff = "no such sample in the pristine cache" if want is None else _same(s, want)
            if diff is not None:
                raise AssertionError(f"sample {i} read without an error but wrong: {diff}")

    _watch.update(base=os.path.realpath(case["base"]), root=os.path.realpath(root), outside=[])
    cache = attempt("open", lambda: open_cache(root))
    if cache is not None:
        attempt("read", lambda: check_samples([cache[i] for i in range(len(cache))], cache))
        attempt("read_many", lambda: check_samples(cache.read_many(range(len(cache))), cache))
        attempt("read_zarr", lambda: check_samples([cache.read_zarr(i) for i in range(len(cache))], cache))
    shallow = attempt("validate", lambda: validate_cache(root))
    deep = attempt("validate_deep", lambda: validate_cache(root, deep=True))
    attempt("inspect", lambda: inspect_cache(root).to_text())
    _watch["base"] = None
    read_failed = any(ops.get(op, "ok") != "ok" for op in ("open", "read", "read_many", "read_zarr"))
    report = {"ops": ops, "outside": sorted(set(_watch["outside"]))}
    report["validate_ok"] = bool(shallow.ok) if shallow is not None else None
    report["deep_ok"] = bool(deep.ok) if deep is not None else None
    report["deep_problems"] = deep.problems[:3] if deep is not None else []
    report["read_failed"] = read_failed
    return report


def main(argv: list[str]) -> int:
    cases_path, results_path, memory = argv[0], argv[1], int(argv[2])
    from rvdata.cache import open_cache

    with open(cases_path) as f:
        cases = json.load(f)
    pristine: dict[tuple[str, int], dict[str, Any]] = {}
    if cases:
        clean = open_cache(cases[0]["pristine"])
        parts, rows = clean.manifest["part_path"].to_pylist(), clean.manifest["row"].to_pylist()
        for i in range(len(clean)):
            pristine[(parts[i], rows[i])] = {k: np.array(v, copy=True) for k, v in clean[i].items()}
        clean.close()
    if os.environ.get("RVFUZZ_TRACE"):
        import faulthandler

        faulthandler.dump_traceback_later(float(os.environ["RVFUZZ_TRACE"]), exit=True)
    np.linalg.inv(np.eye(4)[None])  # OpenBLAS allocates its buffers on first use: before the cap
    resource.setrlimit(resource.RLIMIT_AS, (memory, memory))
    signal.signal(signal.SIGALRM, _alarm)
    sys.addaudithook(_audit)
    results = {}
    for case in cases:
        results[case["name"]] = run_case(case, pristine)
        with open(results_path, "w") as f:  # what is done survives a crash of a later case
            json.dump(results, f)
    status = Path("/proc/self/status")
    peak = [line for line in status.read_text().splitlines() if line.startswith("VmPeak")] if status.exists() else []
    print(f"fuzz_child: {len(cases)} cases, {peak[0] if peak else ''}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
