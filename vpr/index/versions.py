"""The versions of an index: list them, prune old ones (never the current one)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from .store import current_version


def versions(index_dir: Path) -> list[dict]:
    """Every version directory of an index, oldest first: name, created, images, current or not."""
    index_dir = Path(index_dir)
    current = current_version(index_dir).name
    out = []
    for d in sorted(p for p in index_dir.glob("v[0-9][0-9][0-9][0-9]") if p.is_dir()):
        try:
            m = json.loads((d / "manifest.json").read_text())
        except (OSError, json.JSONDecodeError):
            m = {}
        size = sum(f.get("bytes", 0) for f in m.get("files", {}).values())
        images = m.get("counts", {}).get("images")
        out.append({"version": d.name, "created": m.get("created", "?"), "images": images, "bytes": size})
        out[-1]["current"] = d.name == current
    return out


def prune(index_dir: Path, keep: int) -> list[str]:
    """Delete all but the current version and the `keep` newest others; the names deleted."""
    old = [v["version"] for v in versions(index_dir) if not v["current"]]
    doomed = old[: max(0, len(old) - keep)]
    for name in doomed:
        shutil.rmtree(Path(index_dir) / name)
    return doomed
