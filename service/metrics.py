"""Prometheus text-format metrics without a client library: request counts and latency histograms."""

from __future__ import annotations

import threading
from collections import defaultdict

BUCKETS_MS = (5, 10, 25, 50, 100, 250, 500, 1000, 2500, 5000, 10000)


class Metrics:
    def __init__(self):
        self._lock = threading.Lock()
        self.requests: dict[tuple[str, str, int], int] = defaultdict(int)
        self.hist: dict[str, list[int]] = defaultdict(lambda: [0] * (len(BUCKETS_MS) + 1))
        self.sums: dict[str, float] = defaultdict(float)

    def count(self, method: str, route: str, status: int) -> None:
        with self._lock:
            self.requests[(method, route, status)] += 1

    def observe(self, stage: str, ms: float) -> None:
        with self._lock:
            h = self.hist[stage]
            for i, b in enumerate(BUCKETS_MS):
                if ms <= b:
                    h[i] += 1
                    break
            else:
                h[-1] += 1
            self.sums[stage] += ms

    def render(self, gauges: dict[str, float]) -> str:
        lines = [
            "# HELP vpr_requests_total HTTP requests by method, route and status.",
            "# TYPE vpr_requests_total counter",
        ]
        with self._lock:
            for (method, route, status), n in sorted(self.requests.items()):
                lines.append(f'vpr_requests_total{{method="{method}",route="{route}",status="{status}"}} {n}')
            lines += [
                "# HELP vpr_stage_latency_ms Query latency per pipeline stage in milliseconds.",
                "# TYPE vpr_stage_latency_ms histogram",
            ]
            for stage, h in sorted(self.hist.items()):
                cum = 0
                for b, n in zip(BUCKETS_MS, h):
                    cum += n
                    lines.append(f'vpr_stage_latency_ms_bucket{{stage="{stage}",le="{b}"}} {cum}')
                cum += h[-1]
                lines.append(f'vpr_stage_latency_ms_bucket{{stage="{stage}",le="+Inf"}} {cum}')
                lines.append(f'vpr_stage_latency_ms_sum{{stage="{stage}"}} {self.sums[stage]:.3f}')
                lines.append(f'vpr_stage_latency_ms_count{{stage="{stage}"}} {cum}')
        for name, value in gauges.items():
            lines += [f"# TYPE {name} gauge", f"{name} {value}"]
        return "\n".join(lines) + "\n"
