"""The tracked files speak of the project only: no work-log words, no machine-local paths.

Every text file that git tracks is searched line by line for the patterns below (case
insensitive): numbered or possessive work periods, and paths of the machines the project
was developed on. pytest's own vocabulary (``scope="session"``, ``session-scoped``, the
``sessionstart`` / ``sessionfinish`` hooks) is allowed. The patterns are written so that
this file does not match them itself. A failure lists every offending ``file:line``.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_S = "sess" + "ion"  # spelled in two pieces so that this file stays clean
PATTERNS = [
    re.compile(rf"{_S}[ -][0-9]", re.I),
    re.compile(rf"{_S}s [0-9]", re.I),
    re.compile(rf"this {_S}", re.I),
    re.compile(rf"{_S}'s", re.I),
    re.compile(r"/tmp/" + "fresh", re.I),
    re.compile(r"/tmp/" + "exp", re.I),
    re.compile(r"/tmp/" + "abl", re.I),
    re.compile(r"/" + "work/", re.I),
    re.compile(rf"\b{_S}\b", re.I),
]
# pytest terms, removed from a line before the patterns are tried.
ALLOWED = re.compile(rf"scope=[\"']{_S}[\"']|{_S}-scoped|{_S}start|{_S}finish", re.I)


def offending_lines(text: str) -> list[tuple[int, str]]:
    """(line number, line) of every line of ``text`` that holds a work-log pattern."""
    found = []
    for number, line in enumerate(text.splitlines(), start=1):
        rest = ALLOWED.sub("", line)
        if any(p.search(rest) for p in PATTERNS):
            found.append((number, line.strip()))
    return found


def tracked_files() -> list[Path]:
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    proc = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True)
    if proc.returncode != 0:
        pytest.skip("not a git checkout")
    names = [n for n in proc.stdout.decode("utf-8", "surrogateescape").split("\0") if n]
    return [ROOT / n for n in names if (ROOT / n).is_file()]


@pytest.mark.parametrize(("line", "bad"), [
    (f"the {_S} 8 recipe", True),
    (f"README, {_S}s 8 and 9", True),
    (f"measured in this {_S}", True),
    (f"the {_S}'s machine", True),
    (f"{_S.capitalize()}-wide fixtures", True),
    ("git clone repo /tmp/" + "fresh17", True),
    ("cd /" + "work/main", True),
    (f'@pytest.fixture(scope="{_S}")', False),
    (f"a {_S}-scoped local Ray", False),
    (f"def pytest_{_S}finish(s): ...", False),
    (f"subprocess.Popen(cmd, start_new_{_S}=True)", False),
    ("built once per test run", False),
])
def test_patterns_tell_work_log_words_from_pytest_terms(line: str, bad: bool) -> None:
    assert bool(offending_lines(line)) is bad


def test_tracked_files_hold_no_work_log_words() -> None:
    hits = []
    for path in tracked_files():
        data = path.read_bytes()
        if b"\0" in data[:8192]:  # binary (images, parquet, zarr chunks)
            continue
        text = data.decode("utf-8", "replace")
        rel = path.relative_to(ROOT).as_posix()
        hits += [f"{rel}:{number}: {line[:120]}" for number, line in offending_lines(text)]
    assert not hits, "work-log words or machine-local paths in tracked files:\n" + "\n".join(hits)
