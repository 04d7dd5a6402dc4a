"""`python -m bench.run products`: each product kernel on this CPU, whether it is exact (vpr.products'
check) and its ms a product at the shapes matching takes (best of --reps, one thread), and the kernel
the product chose here."""

from __future__ import annotations

import functools
import platform
import time

import numpy as np

from vpr import products

# (label, dtype, rows, columns, dimensions): a RootSIFT pair, a large RootSIFT pair, an XFeat pair
SHAPES = (
    ("RootSIFT 700 x 700", np.uint8, 700, 700, 128),
    ("RootSIFT 2,000 x 700", np.uint8, 2000, 700, 128),
    ("XFeat 1,024 x 1,024", np.int8, 1024, 1024, 64),
)


def cpu_flags() -> str:
    """The instruction sets that decide which 8-bit kernels are exact (from /proc/cpuinfo, Linux)."""
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
    except OSError:
        return platform.machine()
    flags = set(next((ln.split(":", 1)[1].split() for ln in text.splitlines() if ln.startswith("flags")), []))
    model = next((ln.split(":", 1)[1].strip() for ln in text.splitlines() if ln.startswith("model name")), "")
    wanted = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8")
    return f"{model or platform.machine()}; " + (
        " ".join(f for f in wanted if f in flags) or "none of avx2/vnni"
    )


def _time(fn, reps: int) -> float:
    fn()
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def bench_products(args) -> None:
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(0)
    print(f"CPU: {cpu_flags()}")
    chosen = {d: products.kernel(d) for d in products.DTYPES}
    print("chosen: " + ", ".join(f"{d} on {k.name} ({k.describe})" for d, k in chosen.items()) + "\n")
    print("| kernel | exact here | " + " | ".join(label for label, *_ in SHAPES) + " |")
    print("|---|---|" + "---|" * len(SHAPES))
    with threadpool_limits(1, "blas"):
        for k in products.KERNELS.values():
            why = products.mismatch(k)
            cells = []
            for _, dtype, m, n, d in SHAPES:
                lo, hi = (0, 256) if dtype == np.uint8 else (-128, 128)
                a, b = (rng.integers(lo, hi, (r, d)).astype(dtype) for r in (m, n))
                fn = k.uint8 if dtype == np.uint8 else k.int8
                cells.append(f"{_time(functools.partial(fn, a, b), args.reps):.2f} ms")
            exact = "yes" if why is None else f"**no**: {why}"
            mark = ", ".join(d for d, c in chosen.items() if c is k)
            print(f"| {k.name}{f' (chosen: {mark})' if mark else ''} | {exact} | " + " | ".join(cells) + " |")
