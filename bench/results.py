"""Benchmark results kept as files: each bench that feeds a README table writes bench/results/NAME.json
(its rows, the git commit, the machine and its calibration, the date) and NAME.md (the table rendered
from the JSON), and `python -m bench.run readme` puts every NAME.md into the README between its markers
(`<!-- results:NAME -->` ... `<!-- /results:NAME -->`), so no figure is pasted by hand;
tests/test_bench_results.py checks the README shows what the files say.

Every recall cell carries its n and a 95% Wilson interval: a cell of a 10-query set is 10 points wide."""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
README = ROOT / "README.md"
Z95 = 1.959964


def wilson(hits: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The 95% Wilson score interval of a proportion hits / n ((0, 1) for n 0)."""
    if n == 0:
        return 0.0, 1.0
    p = hits / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def recall_cell(recall: float, n: int) -> dict:
    """A recall with its n and 95% interval (recall is hits / n, rounded back to a count)."""
    hits = round(recall * n)
    lo, hi = wilson(hits, n)
    return {"recall": hits / n if n else 0.0, "hits": hits, "n": n, "ci95": [round(lo, 4), round(hi, 4)]}


def fmt_cell(cell) -> str:
    """`70.0 [40, 89]`: a recall cell's R in % and its 95% interval (with `(+F -B)` when it counts answers
    fixed and broken); any other value as it is; `-` when the run has no such cell."""
    if cell is None:
        return "-"
    if not isinstance(cell, dict):
        return str(cell)
    lo, hi = cell["ci95"]
    out = f"{100 * cell['recall']:.1f} [{100 * lo:.0f}, {100 * hi:.0f}]"
    return out + (f" (+{cell['fixed']} -{cell['broke']})" if "fixed" in cell else "")


def cpu_calibration(reps: int = 40) -> float:
    """The machine's speed in this run: one core's ms for a fixed product, 1,024 x 64 by 64 x 1,024 and
    its row maxima (an XFeat match; numpy's BLAS at one thread as in a query), median of reps."""
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(0)
    a, b = rng.random((1024, 64), np.float32), rng.random((1024, 64), np.float32)
    times = []
    with threadpool_limits(1, "blas"):
        for _ in range(reps):
            t0 = time.perf_counter()
            (a @ b.T).argmax(1)
            times.append((time.perf_counter() - t0) * 1e3)
    return round(float(np.median(times)), 2)


def machine() -> dict:
    """What ran the bench: CPU model, cores, and its calibration (ms, lower is faster)."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "calibration_ms": cpu_calibration()}


def commit() -> str:
    """The git commit the bench ran on (+dirty with uncommitted changes, the result files themselves
    aside), or unknown outside a checkout."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":!bench/results"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=False,
        ).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def save(name: str, table: dict, about: dict | None = None, folder: Path = RESULTS) -> Path:
    """Write NAME.json (table: {"columns": [...], "rows": {row: {column: cell}}}, and about: what was run)
    and NAME.md (render's table) under folder; returns the JSON's path."""
    folder.mkdir(parents=True, exist_ok=True)
    made = record(name, table, about)
    path = folder / f"{name}.json"
    path.write_text(json.dumps(made, indent=1) + "\n")
    (folder / f"{name}.md").write_text(render(made) + "\n")
    return path


def record(name: str, table: dict, about: dict | None = None) -> dict:
    """A results record of a bench's table: what ran it (commit, date, machine) and what was run."""
    return {
        "bench": name,
        "commit": commit(),
        "date": time.strftime("%Y-%m-%d"),
        "machine": machine(),
        **(about or {}),
        **table,
    }


def render(record: dict) -> str:
    """The markdown of a results record: a row per set, a cell per column (recall [95% interval]) with n,
    and the line that says where it came from."""
    cols = record["columns"]
    recalls = any(isinstance(c, dict) for cells in record["rows"].values() for c in cells.values())
    n_col = "n | " if recalls else ""
    lines = [f"| set | {n_col}" + " | ".join(cols) + " |", "|---|" + "---|" * (len(cols) + recalls)]
    for row, cells in record["rows"].items():
        n = next((c["n"] for c in cells.values() if isinstance(c, dict)), 0)
        lines.append(
            f"| {row} | "
            + (f"{n} | " if recalls else "")
            + " | ".join(fmt_cell(cells.get(c)) for c in cols)
            + " |"
        )
    m = record["machine"]
    lines.append("")
    what = "R@1 in % [95% Wilson interval]; n: queries with a positive. " if recalls else ""
    lines.append(
        f"{record.get('legend', '')}{what}"
        f"`{record['bench']}` at commit "
        f"{record['commit']}, {record['date']}, {m['cpu']} ({m['cores']} cores, calibration "
        f"{m['calibration_ms']} ms)."
    )
    return "\n".join(lines)


def readme_blocks(text: str) -> dict[str, tuple[int, int]]:
    """NAME -> (start, end) of the text between each pair of results markers in the README."""
    out, pos = {}, 0
    while (start := text.find("<!-- results:", pos)) != -1:
        name = text[start + len("<!-- results:") : text.index(" -->", start)]
        body = text.index("\n", start) + 1
        end = text.index(f"<!-- /results:{name} -->", body)
        out[name] = (body, end)
        pos = end
    return out


def update_readme(readme: Path = README, folder: Path = RESULTS) -> list[str]:
    """Put each results file's table into the README's block of its name; the names updated."""
    text = readme.read_text()
    done = []
    for name, (body, end) in sorted(readme_blocks(text).items(), key=lambda kv: -kv[1][0]):
        record = json.loads((folder / f"{name}.json").read_text())
        text = text[:body] + render(record) + "\n" + text[end:]
        done.append(name)
    readme.write_text(text)
    return sorted(done)
