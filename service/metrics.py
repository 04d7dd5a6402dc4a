"""Prometheus metrics through prometheus-client: request counts, per-stage latency histograms, the index's
size, and the process metrics operators graph first (resident memory, CPU seconds, open files). One
registry per app, so several apps in one process (the tests) never share counts."""

from __future__ import annotations

import threading

from prometheus_client import CollectorRegistry, Counter, Histogram, ProcessCollector, generate_latest
from prometheus_client.core import GaugeMetricFamily

BUCKETS_MS = (5, 10, 25, 50, 100, 250, 500, 1000, 2500, 5000, 10000)


class _Gauges:
    """A collector reading the values it reports at scrape time (the index's size is the index's)."""

    def __init__(self):
        self.values: dict[str, float] = {}

    def collect(self):
        for name, value in self.values.items():
            g = GaugeMetricFamily(name, name.replace("_", " "))
            g.add_metric([], value)
            yield g


class Metrics:
    def __init__(self):
        self._lock = threading.Lock()
        self.registry = CollectorRegistry()
        self._requests = Counter(
            "vpr_requests",
            "HTTP requests by method, route and status.",
            ("method", "route", "status"),
            registry=self.registry,
        )
        self._latency = Histogram(
            "vpr_stage_latency_ms",
            "Query latency per pipeline stage in milliseconds.",
            ("stage",),
            buckets=BUCKETS_MS,
            registry=self.registry,
        )
        ProcessCollector(registry=self.registry)  # process_resident_memory_bytes, _cpu_seconds_total, ...
        self._gauges = _Gauges()
        self.registry.register(self._gauges)

    def count(self, method: str, route: str, status: int) -> None:
        self._requests.labels(method, route, str(status)).inc()

    def observe(self, stage: str, ms: float) -> None:
        self._latency.labels(stage).observe(ms)

    def render(self, gauges: dict[str, float]) -> str:
        """The Prometheus text exposition, with these gauges at their current values."""
        with self._lock:  # two scrapes at once must not swap each other's gauge values
            self._gauges.values = dict(gauges)
            return generate_latest(self.registry).decode()
