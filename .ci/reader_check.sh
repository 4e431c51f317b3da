#!/usr/bin/env bash
# The cache reader as another team installs it: the wheel alone (no extras) in a fresh venv,
# on numpy 2 and the newest pyarrow the package index offers. There it reads a cache that the
# main venv (.venv: numpy 1.x, nuscenes-devkit, numba) built, checks every key of every sample
# bit for bit against the main venv's reader, and runs `rvdata validate --deep` and
# `rvdata inspect`; the commands of the extras it lacks must name their extra in one line.
#
#   .ci/reader_check.sh          (after `make`; .ci/run calls it)
#
# The reference samples go from one venv to the other as an .npz of plain arrays (box_id as a
# unicode array), read with allow_pickle=False. pip's own cache makes a rerun faster; a clean
# machine downloads the core's wheels once.
set -euo pipefail
cd "$(dirname "$0")/.."
MAIN_PY=$PWD/.venv/bin/python
unset PYTHONPATH  # each venv sees only what it installed
BASE_PY=${PYTHON:-python3}
work=$(mktemp -d)
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$work"' EXIT  # a job that already ended: kill fails, errexit must not stop the clean-up
start=$(date +%s)
step() { echo "reader check: $* ($(($(date +%s) - start)) s)"; }
quiet() { "$@" >"$work/log.txt" 2>&1 || { cat "$work/log.txt" >&2; return 1; }; }  # its output on failure

step "wheel"
# Built by the main venv's setuptools when it meets [build-system] requires (torch needs a
# recent one too; no download), else in pip's isolated build environment.
isolation=--no-build-isolation
"$MAIN_PY" - <<'EOF' || isolation=
import importlib.metadata as md
import sys
import tomllib

from packaging.requirements import Requirement

with open("pyproject.toml", "rb") as f:
    requires = [Requirement(r) for r in tomllib.load(f)["build-system"]["requires"]]
try:
    sys.exit(not all(r.specifier.contains(md.version(r.name)) for r in requires))
except md.PackageNotFoundError:
    sys.exit(1)
EOF
# From the tracked files only, in a folder of its own: a build/ left by an earlier build would
# lend the wheel files its package data no longer names (links kept: rvdata/_schemas).
mkdir "$work/src"
git ls-files -z | tar --null --ignore-failed-read -T - -cf - | tar -xf - -C "$work/src"
"$MAIN_PY" -m pip wheel --quiet --no-deps $isolation -w "$work/wheel" "$work/src" >/dev/null
wheel=$(ls "$work"/wheel/rvfuse-*.whl)

step "a fresh venv with the wheel alone (installing while the main venv builds a cache)"
"$BASE_PY" -m venv --without-pip "$work/venv"  # the main venv's pip installs into it (--python)
VPY="$work/venv/bin/python"
"$MAIN_PY" -m pip --python "$VPY" install --quiet --disable-pip-version-check --no-compile "$wheel" \
  'numpy>=2' pyarrow --upgrade >"$work/pip.log" 2>&1 &
pip_pid=$!

step "a cache built by the main venv"
quiet "$MAIN_PY" -m pipelines.cli_rvdata synth "$work/data" --scenes 1 --seconds 2 --seed 3
quiet "$MAIN_PY" -m pipelines.cli_rvdata build nuscenes --dataroot "$work/data" --version v1.0-mini --out "$work/cache" \
  --augmentations 1 --workers 1 --quiet

step "the main venv's samples"
"$MAIN_PY" - "$work/cache" "$work/reference.npz" <<'EOF'
import sys

import numpy as np

import rvdata

cache = rvdata.open_cache(sys.argv[1])
arrays = {"num_samples": np.int64(len(cache))}
for i in range(len(cache)):
    for key, value in cache[i].items():
        a = np.asarray(value)
        arrays[f"{i}/{key}"] = a.astype(np.str_) if a.dtype == object else a  # box_id: str
np.savez(sys.argv[2], **arrays)
print(f"  numpy {np.__version__}: {len(cache)} samples, {len(arrays) - 1} arrays")
EOF

step "the fresh venv"
if ! wait "$pip_pid"; then
  cat "$work/pip.log" >&2
  exit 1
fi
# Nothing but the core (and what it pulls in): no extra came along.
"$VPY" - <<'EOF'
import importlib.util
import sys

extras = ["torch", "nuscenes", "mcap", "foxglove", "matplotlib", "shapely", "scipy", "numba",
          "s3fs", "ray", "tqdm"]
found = [m for m in extras if importlib.util.find_spec(m) is not None]
if found:
    sys.exit(f"reader check: the core install brought {found}")
EOF

cd "$work"  # the repository is not on this venv's path: rvdata is the wheel's
bin="$work/venv/bin"
checks=(  # the commands of the extras it lacks, run while it reads
  "nuscenes|$bin/rvdata build nuscenes --dataroot $work/data --out $work/no-cache"
  "mcap|$bin/rvdata synth $work/no-mcap --format mcap-foxglove"
  "plot|$bin/rvdata render $work/cache --out $work/no-render.png"
  "train|$bin/rvmodel --help"
)
for i in "${!checks[@]}"; do
  ( rc=0; ${checks[$i]#*|} >"$work/extra$i.txt" 2>&1 || rc=$?; echo "$rc" >"$work/extra$i.rc" ) &
done

step "read, compare bit for bit, validate, inspect (numpy 2, newest pyarrow)"
"$VPY" - "$work/cache" "$work/reference.npz" <<'EOF'
import sys

import numpy as np
import pyarrow

import rvdata

if not rvdata.__file__.startswith(sys.prefix):
    sys.exit(f"reader check: rvdata imported from {rvdata.__file__}, not from the wheel")
if int(np.__version__.split(".")[0]) < 2:
    sys.exit(f"reader check: numpy {np.__version__}, expected 2.x")
ref = np.load(sys.argv[2], allow_pickle=False)
cache = rvdata.open_cache(sys.argv[1])
n = int(ref["num_samples"])
if len(cache) != n:
    sys.exit(f"reader check: {len(cache)} samples, the main venv read {n}")
problems, checked = [], 0
for i in range(n):
    sample = cache[i]
    want = {k.split("/", 1)[1] for k in ref.files if k.startswith(f"{i}/")}
    if set(sample) != want:
        problems.append(f"sample {i}: keys {sorted(set(sample) ^ want)} differ")
    for key, value in sample.items():
        a = np.asarray(value)
        a = a.astype(np.str_) if a.dtype == object else a
        b = ref[f"{i}/{key}"] if key in want else None
        checked += 1
        if b is None or a.dtype != b.dtype or a.shape != b.shape or a.tobytes() != b.tobytes():
            problems.append(f"sample {i} {key}: differs from the main venv's reader")
heavy = sorted({"torch", "nuscenes", "mcap", "foxglove", "matplotlib", "shapely", "scipy",
                "numba", "s3fs", "ray", "tqdm"} & set(sys.modules))
if heavy:
    problems.append(f"reading imported {heavy}")
if problems:
    sys.exit("reader check: " + "; ".join(problems[:20]))
print(f"  numpy {np.__version__}, pyarrow {pyarrow.__version__}: {n} samples, {checked} arrays "
      f"bit-identical to the main venv's reader")
EOF
"$work/venv/bin/rvdata" validate --deep "$work/cache"
"$work/venv/bin/rvdata" inspect "$work/cache" >"$work/inspect.txt"
head -3 "$work/inspect.txt" | sed 's/^/  /'
"$work/venv/bin/rvdata" --help >/dev/null

step "the extras' commands name their extra"
wait  # the checks started above
for i in "${!checks[@]}"; do  # exit 2 and one line naming the extra
  extra=${checks[$i]%%|*} out=$(cat "$work/extra$i.txt") rc=$(cat "$work/extra$i.rc")
  if [[ $rc -ne 2 || $(wc -l <"$work/extra$i.txt") -ne 1 || $out != *"pip install 'rvfuse[$extra]'"* ]]; then
    echo "reader check: '${checks[$i]#*|}' gave exit $rc and: $out" >&2
    exit 1
  fi
  echo "  $out"
done
for path in "$work/no-cache" "$work/no-mcap" "$work/no-render.png"; do
  if [[ -e $path ]]; then
    echo "reader check: a command without its extra wrote $path" >&2
    exit 1
  fi
done
step "done"
