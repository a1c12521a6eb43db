"""Prometheus metrics, one registry per server (tests build several servers in a process)."""
from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client import CONTENT_TYPE_LATEST  # noqa: F401  (re-exported for /metrics)

_MS = (1, 2, 5, 10, 20, 35, 50, 75, 100, 150, 200, 300, 500, 1000, 2000, 5000)


class Metrics:
    def __init__(self):
        r = self.registry = CollectorRegistry()
        self.requests = Counter("vldrive_requests_total", "Requests by transport, route and code",
                                ["transport", "route", "code"], registry=r)
        self.queue_ms = Histogram("vldrive_step_queue_ms", "Time a step waited for the engine",
                                  buckets=_MS, registry=r)
        self.model_ms = Histogram("vldrive_step_model_ms", "Batched model step incl. controller",
                                  buckets=_MS, registry=r)
        self.total_ms = Histogram("vldrive_step_total_ms", "Engine receipt to answer",
                                  buckets=_MS, registry=r)
        self.batch_size = Histogram("vldrive_batch_size", "Sessions per batched step",
                                    buckets=(1, 2, 4, 8, 16, 32, 64, 128), registry=r)
        self.live_sessions = Gauge("vldrive_live_sessions", "Live sessions", registry=r)
        self.evictions = Counter("vldrive_session_evictions_total", "Sessions expired by TTL",
                                 registry=r)
        self.rejections = Counter("vldrive_rejections_total", "Work refused, by reason",
                                  ["reason"], registry=r)
        self.queue_depth = Gauge("vldrive_queue_depth", "Pending engine jobs", registry=r)

    def render(self) -> bytes:
        return generate_latest(self.registry)
