"""`rvdata gc CACHE`: remove part attempt folders that nothing references.

A build killed mid-part (SIGKILL, OOM, a lost node), a part converted again after its data
was lost, or a Ray task retried after its worker died leaves ``parts/<part>.<attempt>.zarr``
folders that no commit marker and no manifest row names. Readers never open them; they only
cost space (the build report lists them as ``staged_leftovers``). ``collect_garbage``:

* takes the cache's lease (pipelines.lease), so it never runs beside a build: a running
  build makes it fail with LeaseHeldError (exit 2) naming the build;
* keeps every group a commit marker names, every group the manifest's ``part_path`` names,
  and every attempt of a part whose marker is damaged (it cannot say which is live);
* removes the other ``*.zarr`` folders under ``parts/`` and the temporary files of
  interrupted atomic writes (``.<name>.<random>.tmp``), or only lists them (``dry_run``).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from pipelines.lease import Lease
from pipelines.store import LEASE_NAME, check_not_foreign, storage_errors
from rvdata.cache.layout import GROUP_SUFFIX, PARTS_DIR, cache_fs, join
from rvdata.errors import ConfigError

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class GcResult:
    cache_url: str
    dry_run: bool
    removed: tuple[str, ...]  # paths relative to the cache root
    bytes: int  # their total size
    kept_groups: int

    def to_text(self) -> str:
        verb = "would remove" if self.dry_run else "removed"
        lines = [f"  {verb} {p}" for p in self.removed]
        lines.append(f"rvdata gc: {verb} {len(self.removed)} unreferenced entries "
                     f"({self.bytes / 1e6:.2f} MB); {self.kept_groups} part groups in use "
                     f"-> {self.cache_url}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return {"cache_url": self.cache_url, "dry_run": self.dry_run,
                "removed": list(self.removed), "bytes": self.bytes,
                "kept_groups": self.kept_groups}


def _name(path: str) -> str:
    return path.rstrip("/").rsplit("/", 1)[-1]


def referenced_groups(url: str, storage: Mapping[str, Any]) -> tuple[set[str], set[str]]:
    """(groups named by a marker or the manifest, part ids whose marker is damaged)."""
    from rvdata.cache.manifest import read_manifest_file
    from rvdata.cache.markers import read_commit_markers

    parts, problems = read_commit_markers(url, dict(storage))
    live = {info.group for info in parts.values()}
    fs, root = cache_fs(url, dict(storage))
    try:
        manifest = read_manifest_file(fs, root)
        if "part_path" in manifest.column_names:
            live |= {str(p) for p in manifest.column("part_path").unique().to_pylist()}
    except FileNotFoundError:
        pass
    return live, set(problems)


def collect_garbage(url: str, storage: Mapping[str, Any] | None = None, *,
                    dry_run: bool = False, break_lease: bool = False) -> GcResult:
    """Remove (or, with ``dry_run``, list) what no marker or manifest references."""
    from pipelines.build import normalize_url

    url = normalize_url(url)
    storage = dict(storage or {})
    fs, root = cache_fs(url, storage)
    if not fs.exists(root):
        raise ConfigError(f"{url}: no such cache")
    names = check_not_foreign(url, storage)  # refuses a folder that is not an rvcache
    if not names or not names & {"rvcache.json", "parts"}:
        raise ConfigError(f"{url}: not an rvcache (no rvcache.json and no parts folder)")
    with Lease(url, storage, command="rvdata gc", break_lease=break_lease):
        live, damaged = referenced_groups(url, storage)
        fs.invalidate_cache()
        candidates: list[str] = []
        for folder in (root, join(root, PARTS_DIR)):
            try:
                names = fs.ls(folder, detail=False)
            except FileNotFoundError:
                continue
            for path in names:
                name = _name(path)
                rel = name if folder == root else f"{PARTS_DIR}/{name}"
                if name.startswith(".") and name.endswith((".tmp", ".old")):
                    candidates.append(rel)  # an interrupted atomic write / lease takeover
                elif (folder != root and name.endswith(GROUP_SUFFIX) and rel not in live
                      and name[: -len(GROUP_SUFFIX)].rsplit(".", 1)[0] not in damaged
                      and name != LEASE_NAME):
                    candidates.append(rel)
        sizes = {rel: int(fs.du(join(root, rel))) for rel in candidates}
        if not dry_run:
            for rel in candidates:
                with storage_errors(f"(removing) {rel}", join(root, rel)):
                    fs.rm(join(root, rel), recursive=True)
                logger.debug("gc: removed %s", rel)
            fs.invalidate_cache()
    kept = len([g for g in live if g.startswith(f"{PARTS_DIR}/")])
    return GcResult(cache_url=url, dry_run=dry_run, removed=tuple(sorted(candidates)),
                    bytes=sum(sizes.values()), kept_groups=kept)
