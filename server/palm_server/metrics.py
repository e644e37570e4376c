"""Prometheus metrics of one server (own registry, so several servers can live in one process)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

STAGES = ("queue", "decode", "encode", "backbone", "sampling", "total")
_MS_BUCKETS = (0.5, 1, 2, 5, 10, 20, 35, 50, 75, 100, 150, 250, 500, 1000, 2500, 5000)


class ServerMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.stage_ms = Histogram("palm_act_stage_ms", "Server-side milliseconds per stage of an Act",
                                  ["stage"], buckets=_MS_BUCKETS, registry=r)
        self.batch_size = Histogram("palm_batch_size", "Requests per model step",
                                    buckets=(1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64), registry=r)
        self.queue_depth = Gauge("palm_queue_depth", "Act requests waiting for the model worker", registry=r)
        self.active_episodes = Gauge("palm_active_episodes", "Open episodes", registry=r)
        self.requests = Counter("palm_requests_total", "Requests by method and transport",
                                ["method", "transport"], registry=r)
        self.errors = Counter("palm_errors_total", "Error replies by gRPC code name and method",
                              ["code", "method"], registry=r)
        self.episodes_closed = Counter("palm_episodes_closed_total", "Episodes closed, by reason",
                                       ["reason"], registry=r)
        self._http = None

    def observe_act(self, timings_ms: dict[str, float]) -> None:
        for stage in STAGES:
            if stage in timings_ms:
                self.stage_ms.labels(stage).observe(timings_ms[stage])

    def serve(self, host: str, port: int) -> int:
        """Expose /metrics over HTTP; returns the bound port."""
        server, _thread = start_http_server(port, addr=host, registry=self.registry)
        self._http = server
        return server.server_address[1]

    def close(self) -> None:
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
            self._http = None
