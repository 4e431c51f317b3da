"""The README's tour runs, command for command, on tiny data (so the README cannot rot).

The tour is the fenced block between ``<!-- tour:start -->`` and ``<!-- tour:end -->``.
Each line is run as written in a scratch folder, with only the sizes shrunk (the
replacements below); every command must exit 0 and leave the files the README promises.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# README sizes -> test sizes. Anything else in the commands runs exactly as written.
SHRINK = {
    "--scenes 3": "--scenes 2",
    "--seconds 8": "--seconds 1.5",
    "--steps 200": "--steps 2",
    "--max-samples 64": "--max-samples 2",
    "--workers 2": "--workers 1",
}


def tour_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"<!-- tour:start -->\s*```(?:bash|sh)?\n(.*?)```\s*<!-- tour:end -->", text, re.S)
    if m is None:
        raise AssertionError("README.md has no tour block between <!-- tour:start --> and <!-- tour:end -->")
    lines = []
    for raw in m.group(1).splitlines():
        line = raw.split("  #", 1)[0].strip()
        if line and not line.startswith("#"):
            lines.append(line)
    return lines


def test_readme_starts_with_the_two_commands() -> None:
    head = (ROOT / "README.md").read_text()[:1500]
    assert "make demo" in head
    assert "make test" in head


def test_tour_runs_on_tiny_data(tmp_path: Path) -> None:
    commands = tour_commands()
    assert any(c.startswith("rvdata build") for c in commands)
    assert any(c.startswith("rvmodel train") for c in commands)
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    env["OMP_NUM_THREADS"] = "1"
    for command in commands:
        for big, small in SHRINK.items():
            command = command.replace(big, small)
        args = shlex.split(command)
        args = [str(ROOT / a) if a.startswith("pipelines/configs/") else a for a in args]
        proc = subprocess.run(args, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, f"{command!r} exited {proc.returncode}:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    # What the tour promises to leave behind.
    assert (tmp_path / "data/cache/manifest.parquet").is_file()
    assert (tmp_path / "data/cache/build_report.json").is_file()
    assert (tmp_path / "sample0.png").stat().st_size > 10_000
    assert (tmp_path / "runs/tiny/metrics.csv").is_file()
    assert (tmp_path / "runs/tiny/eval/metrics.json").is_file()


if __name__ == "__main__":  # pragma: no cover
    print("\n".join(tour_commands()))
    pytest.main([__file__])
