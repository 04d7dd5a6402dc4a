"""The layer order holds: datasets, features and the primitives, then the index, then the query pipeline,
then the CLI and the service; no module imports one of a higher layer (at module level or inside a
function), and every module imports alone in a fresh interpreter (no import cycle hidden by the order
the tests happen to import things in)."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("vpr", "service", "training")
# a module's layer is that of the longest prefix listed; what is not listed is a primitive (layer 0)
LAYERS = {
    "vpr.index": 1,
    "vpr.retrieval": 2,
    "vpr.rerank": 2,
    "vpr.tiebreak": 2,
    "vpr.sequence": 2,
    "vpr.evaluate": 2,
    "vpr.holdout": 2,
    "vpr.report": 2,
    "vpr.serialize": 2,
    "vpr.visualize": 2,
    "vpr.cli": 3,
    "service": 3,
    "training": 3,  # trains and exports models; vpr reaches it only by name (vpr.models), never imports it
}


def layer(module: str) -> int:
    best = max((p for p in LAYERS if module == p or module.startswith(p + ".")), key=len, default=None)
    return 0 if best is None else LAYERS[best]


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


def imports(name: str, path: Path) -> set[str]:
    """Every project module path imports (absolute or relative), anywhere in the file."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*up, base] if base else up)
            found.add(base)
            found |= {f"{base}.{a.name}" for a in node.names}
    return {m for m in found if m.split(".")[0] in PACKAGES}


def test_no_module_imports_a_higher_layer():
    known = modules()
    wrong = []
    for name, path in known.items():
        for target in imports(name, path):
            if target in known and layer(target) > layer(name):
                wrong.append(f"{name} (layer {layer(name)}) imports {target} (layer {layer(target)})")
    assert not wrong, "\n".join(wrong)


CHECK = """
import importlib, sys, traceback
names = sys.argv[1:]
failed = []
for name in names:
    for loaded in [m for m in sys.modules if m.split(".")[0] in ("vpr", "service", "training")]:
        del sys.modules[loaded]  # the project's modules fresh, as in a new interpreter (numpy etc. stay)
    try:
        importlib.import_module(name)
    except Exception as exc:
        failed.append(f"{name}: {type(exc).__name__}: {exc}")
print("\\n".join(failed))
sys.exit(1 if failed else 0)
"""


def test_every_module_imports_alone():
    """Each module first, with none of the project's modules loaded before it: an import cycle shows
    as an ImportError (python -c "import vpr.tiebreak" failed that way, hidden in the suite because
    the tests import vpr.index first)."""
    names = [n for n in modules() if not n.endswith("__main__")]
    cmd = [sys.executable, "-c", CHECK, *names]
    done = subprocess.run(cmd, check=False, cwd=ROOT, capture_output=True, timeout=600)
    assert done.returncode == 0, done.stdout.decode() + done.stderr.decode()[-2000:]
