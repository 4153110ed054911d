"""Prometheus metrics, the same names in every service (label ``service``).

- ``breathvl_stage_latency_seconds{service,stage}``: histogram per stage
  (``perception``, ``registration``, ``semantic``, ``frame``, ``gateway``, ...);
- ``breathvl_frames_total{service,outcome}``: ``tracked``, ``dropped``, ``rejected``;
- ``breathvl_proposals_total{service,outcome}``: ``received``, ``used``, ``rejected``;
- ``breathvl_errors_total{service,kind}``: errors by kind (``bad_frame``,
  ``unknown_patient``, ``stage_unavailable``, ...);
- ``breathvl_sessions_active{service}``: open ``Track`` sessions;
- ``breathvl_maps_cached{service}``: airway maps held in memory;
- ``breathvl_viewer_events_total{service,outcome}``: the live viewer's events
  (``published``, ``dropped`` when its queue is full, ``failed`` when Redis erred);
- the ``openai`` semantic backend's counters (:data:`VLM_STATS`, read from its
  clients at scrape time): ``breathvl_vlm_requests_total{service}`` (HTTP requests,
  retries included), ``breathvl_vlm_retries_total{service}``,
  ``breathvl_vlm_answers_total{service}`` (valid answers),
  ``breathvl_vlm_rejects_total{service,reason}``,
  ``breathvl_vlm_tokens_total{service,kind}`` (``prompt``, ``completion``),
  ``breathvl_vlm_request_seconds{service}`` (histogram of one frame's exchange),
  ``breathvl_vlm_landmarks_dropped_total{service,cause}``,
  ``breathvl_vlm_depth_clamped_total{service}``,
  ``breathvl_vlm_circuit_open{service}`` (1 while the breaker is open) and
  ``breathvl_vlm_circuit_opened_total{service}``.

gRPC-only services serve ``/metrics`` on ``BREATHVL_METRICS_PORT``; the gateway
serves it on its REST port.
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Iterator
from typing import Any, Protocol

from prometheus_client import REGISTRY, Counter, Gauge, Histogram, start_http_server
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    Metric,
)

_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.25, 0.5, 1.0,
            2.5, 5.0, 10.0)

STAGE_LATENCY = Histogram("breathvl_stage_latency_seconds", "Wall time per stage, s",
                          ["service", "stage"], buckets=_BUCKETS)
FRAMES = Counter("breathvl_frames_total", "Frames by outcome", ["service", "outcome"])
PROPOSALS = Counter("breathvl_proposals_total", "Semantic proposals by outcome",
                    ["service", "outcome"])
ERRORS = Counter("breathvl_errors_total", "Errors by kind", ["service", "kind"])
SESSIONS = Gauge("breathvl_sessions_active", "Open Track sessions", ["service"])
CHECKPOINTS = Counter("breathvl_checkpoints_total", "Session checkpoints written, by occasion",
                      ["service", "occasion"])
MAPS_CACHED = Gauge("breathvl_maps_cached", "Airway maps held in memory", ["service"])
VIEWER_EVENTS = Counter("breathvl_viewer_events_total", "Live viewer events by outcome",
                        ["service", "outcome"])


def serve_metrics(port: int, bind: str) -> None:
    """Serve ``/metrics`` on ``bind:port`` in a background thread (0 = off)."""
    if port:
        start_http_server(port, addr=bind)


class _StatsSource(Protocol):
    def stats(self) -> Any: ...


class VlmStatsCollector:
    """Prometheus collector of the ``openai`` backend's counters: reads
    ``stats()`` (:class:`breathvl.semantic.openai.client.VlmStats`) of every client
    added, at scrape time (the library keeps plain counters and needs no server).
    Clients are held weakly; several clients of one service are summed."""

    def __init__(self) -> None:
        self._sources: weakref.WeakKeyDictionary[_StatsSource, str] = weakref.WeakKeyDictionary()
        self._lock = threading.Lock()

    def add(self, service: str, source: _StatsSource) -> None:
        with self._lock:
            self._sources[source] = service

    def _families(self) -> dict[str, Any]:
        return {
            "requests": CounterMetricFamily("breathvl_vlm_requests", "HTTP requests to the "
                                            "model server, retries included", labels=["service"]),
            "retries": CounterMetricFamily("breathvl_vlm_retries", "Retried requests",
                                           labels=["service"]),
            "answers": CounterMetricFamily("breathvl_vlm_answers", "Valid model answers",
                                           labels=["service"]),
            "rejects": CounterMetricFamily("breathvl_vlm_rejects", "Rejected frames by reason",
                                           labels=["service", "reason"]),
            "tokens": CounterMetricFamily("breathvl_vlm_tokens", "Tokens by kind (usage)",
                                          labels=["service", "kind"]),
            "latency": HistogramMetricFamily("breathvl_vlm_request_seconds", "Wall time of "
                                             "one frame's exchange with the model server, s",
                                             labels=["service"]),
            "dropped": CounterMetricFamily("breathvl_vlm_landmarks_dropped", "Landmarks "
                                           "dropped from valid answers, by cause",
                                           labels=["service", "cause"]),
            "clamped": CounterMetricFamily("breathvl_vlm_depth_clamped", "Answers whose "
                                           "insertion depth was outside [0, 1]",
                                           labels=["service"]),
            "open": GaugeMetricFamily("breathvl_vlm_circuit_open", "1 while the circuit "
                                      "breaker of a model server is open", labels=["service"]),
            "opened": CounterMetricFamily("breathvl_vlm_circuit_opened", "Times the circuit "
                                          "breaker opened", labels=["service"]),
        }

    def describe(self) -> Iterator[Metric]:
        yield from self._families().values()

    def collect(self) -> Iterator[Metric]:
        with self._lock:
            sources = list(self._sources.items())
        totals: dict[str, dict[str, Any]] = {}
        for source, service in sources:
            s = source.stats()
            t = totals.setdefault(service, {"scalars": {}, "rejects": {}, "tokens": {},
                                            "dropped": {}, "buckets": None, "sum": 0.0,
                                            "open": 0})
            for key, value in (("requests", s.requests), ("retries", s.retries),
                               ("answers", s.answers), ("clamped", s.depth_clamped),
                               ("opened", s.circuit_opened)):
                t["scalars"][key] = t["scalars"].get(key, 0) + value
            for into, items in (("rejects", s.rejects), ("dropped", s.landmarks_dropped),
                                ("tokens", {"prompt": s.prompt_tokens,
                                            "completion": s.completion_tokens})):
                for k, v in items.items():
                    t[into][k] = t[into].get(k, 0) + v
            counts = list(s.latency_counts)
            if t["buckets"] is None:
                t["buckets"] = (tuple(s.latency_buckets_s), counts)
            else:
                t["buckets"] = (t["buckets"][0], [a + b for a, b in zip(t["buckets"][1], counts,
                                                                       strict=True)])
            t["sum"] += s.latency_sum_s
            t["open"] = max(t["open"], int(s.circuit_open))
        fam = self._families()
        for service, t in totals.items():
            for key, value in t["scalars"].items():
                fam[key].add_metric([service], value)
            for key in ("rejects", "tokens", "dropped"):
                for label, value in sorted(t[key].items()):
                    fam[key].add_metric([service, label], value)
            bounds, counts = t["buckets"]
            cumulative, running = [], 0
            for bound, n in zip((*bounds, float("inf")), counts, strict=True):
                running += n
                cumulative.append(("+Inf" if bound == float("inf") else repr(float(bound)),
                                   running))
            fam["latency"].add_metric([service], cumulative, sum_value=t["sum"])
            fam["open"].add_metric([service], t["open"])
        yield from fam.values()


VLM_STATS = VlmStatsCollector()
"""The collector the vlm service adds its ``OpenAIClient`` to."""
REGISTRY.register(VLM_STATS)
