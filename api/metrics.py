"""Prometheus metrics of one app: request latency, samples ingested, model versions, caches."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from starlette.types import ASGIApp, Receive, Scope, Send

from tiles.cache import CacheStats


class CacheCollector:
    """Exports hit/miss/eviction counters and bytes of named caches at scrape time."""

    def __init__(self, caches: dict[str, Callable[[], CacheStats]]) -> None:
        self.caches = caches

    def collect(self) -> Iterator[Metric]:
        events = CounterMetricFamily(
            "mollsvc_cache_events", "Cache lookups by outcome", labels=["cache", "outcome"]
        )
        held = GaugeMetricFamily("mollsvc_cache_bytes", "Bytes held by a cache", labels=["cache"])
        rate = GaugeMetricFamily("mollsvc_cache_hit_rate", "Hits / lookups", labels=["cache"])
        for name, stats_of in self.caches.items():
            s = stats_of()
            events.add_metric([name, "hit"], s.hits)
            events.add_metric([name, "miss"], s.misses)
            events.add_metric([name, "eviction"], s.evictions)
            held.add_metric([name], s.bytes)
            rate.add_metric([name], s.hit_rate)
        yield events
        yield held
        yield rate


class Metrics:
    def __init__(self, caches: dict[str, Callable[[], CacheStats]]) -> None:
        self.registry = CollectorRegistry()
        self.latency = Histogram(
            "mollsvc_request_seconds",
            "HTTP request latency",
            ["method", "route", "status"],
            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 10),
            registry=self.registry,
        )
        self.samples = Counter(
            "mollsvc_samples_ingested",
            "Samples received in applied batches",
            ["mission"],
            registry=self.registry,
        )
        self.model_version = Gauge(
            "mollsvc_model_version",
            "Model version of a mission",
            ["mission"],
            registry=self.registry,
        )
        self.registry.register(CacheCollector(caches))


class LatencyMiddleware:
    """Times every HTTP request by its route template (not its raw path)."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = [500]

        async def send_wrapper(message: dict) -> None:
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            name = getattr(route, "path", "unmatched")
            self.metrics.latency.labels(scope["method"], name, str(status[0])).observe(
                time.perf_counter() - start
            )


class BodyLimitMiddleware:
    """Refuses request bodies over `max_bytes` with 413, whether announced or streamed."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.max_bytes:
            await _too_large(send, self.max_bytes)
            return
        seen = [0]

        async def limited_receive() -> dict:
            message = await receive()
            if message["type"] == "http.request":
                seen[0] += len(message.get("body", b""))
                if seen[0] > self.max_bytes:
                    raise BodyTooLarge
            return message

        try:
            await self.app(scope, limited_receive, send)
        except BodyTooLarge:
            await _too_large(send, self.max_bytes)


class BodyTooLarge(Exception):
    pass


async def _too_large(send: Send, max_bytes: int) -> None:
    body = f'{{"detail": "request body larger than {max_bytes} bytes"}}'.encode()
    await send(
        {
            "type": "http.response.start",
            "status": 413,
            "headers": [(b"content-type", b"application/json"), (b"cache-control", b"no-store")],
        }
    )
    await send({"type": "http.response.body", "body": body})
