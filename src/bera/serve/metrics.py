"""``GET /metrics``: request counts, latency and batch-size histograms, erase and fallback
rates, in the Prometheus text format (``prometheus_client``, one registry per app so two apps
in one process, as in the tests, count apart)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

LATENCY_BUCKETS = (0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0, 2.0, 5.0, 10.0)
BATCH_BUCKETS = (1, 2, 4, 8, 12, 16, 24, 32, 48, 64)


class Metrics:
    """The server's counters.

    Args:
        defense: the defense's name, a constant label of every frame counter.
    """

    content_type = CONTENT_TYPE_LATEST

    def __init__(self, defense: str):
        self.registry = r = CollectorRegistry()
        self.defense = defense
        self.requests = Counter("bera_requests", "HTTP requests by endpoint and status code", ("endpoint", "status"), registry=r)
        self.latency = Histogram("bera_request_latency_seconds", "POST /act latency, request in to reply out",
                                 buckets=LATENCY_BUCKETS, registry=r)
        self.batch = Histogram("bera_batch_frames", "frames per defended forward pass", buckets=BATCH_BUCKETS, registry=r)
        self.batch_seconds = Histogram("bera_batch_seconds", "seconds per defended forward pass", buckets=LATENCY_BUCKETS,
                                       registry=r)
        self.frames = Counter("bera_frames", "frames answered", ("defense",), registry=r)
        self.erased = Counter("bera_frames_erased", "frames with at least one erased patch", ("defense",), registry=r)
        self.fallback = Counter("bera_frames_fallback", "frames answered with the safe action (the defense failed)",
                                ("defense",), registry=r)
        self.erase_rate = Gauge("bera_erase_rate", "erased / answered frames since start", ("defense",), registry=r)
        self.fallback_rate = Gauge("bera_fallback_rate", "fallback / answered frames since start", ("defense",), registry=r)
        self._n = self._n_erased = self._n_fallback = 0

    def request(self, endpoint: str, status: int, seconds: float | None = None) -> None:
        self.requests.labels(endpoint, str(status)).inc()
        if seconds is not None:
            self.latency.observe(seconds)

    def on_batch(self, frames: int, seconds: float) -> None:
        self.batch.observe(frames)
        self.batch_seconds.observe(seconds)

    def frame(self, erased: bool, fallback: bool) -> None:
        d = self.defense
        self._n += 1
        self._n_erased += bool(erased)
        self._n_fallback += bool(fallback)
        self.frames.labels(d).inc()
        if erased:
            self.erased.labels(d).inc()
        if fallback:
            self.fallback.labels(d).inc()
        self.erase_rate.labels(d).set(self._n_erased / self._n)
        self.fallback_rate.labels(d).set(self._n_fallback / self._n)

    def render(self) -> bytes:
        return generate_latest(self.registry)
