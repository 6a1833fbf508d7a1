"""Prometheus metrics, read from the state store at scrape time (every API replica reports
the same farm-wide numbers)."""

from __future__ import annotations

from mltfarm.services.jobs import JobState
from mltfarm.services.queue.base import TASK_SECONDS_BUCKETS
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily

COUNTERS = {
    "tasks_done": "Tasks whose result was accepted",
    "tasks_failed": "Task attempts that failed",
    "leases_expired": "Leases that expired (worker lost) and were handed out again",
    "stale_rejected": "Late reports (result, failure, hand-back) of a superseded attempt, "
    "rejected by fencing",
    "merged_results": "Unit results added by the merger",
    "merge_seconds": "Seconds the merger spent adding results",
}


class FarmCollector:
    def __init__(self, backend) -> None:
        self.backend = backend

    def collect(self):
        m = self.backend.metrics()
        g = GaugeMetricFamily("mltfarm_jobs", "Jobs by state", labels=["state"])
        for s in JobState:
            g.add_metric([s.value], m["jobs_by_state"].get(s.value, 0))
        yield g
        q = GaugeMetricFamily(
            "mltfarm_queue_depth", "Queued tasks by priority", labels=["priority"]
        )
        for p, n in sorted(m["queue_depth"].items()):
            q.add_metric([str(p)], n)
        yield q
        yield GaugeMetricFamily("mltfarm_workers", "Live workers", value=m["workers"])
        c = m["counters"]
        for name, doc in COUNTERS.items():
            yield CounterMetricFamily(f"mltfarm_{name}", doc, value=c.get(name, 0.0))
        secs = c.get("merge_seconds", 0.0)
        yield GaugeMetricFamily(
            "mltfarm_merge_results_per_second",
            "Merger throughput while busy",
            value=c.get("merged_results", 0.0) / secs if secs else 0.0,
        )
        buckets, acc = [], 0.0
        for b in TASK_SECONDS_BUCKETS:
            acc += c.get(f"task_seconds_le:{b}", 0.0)
            buckets.append((str(float(b)), acc))
        acc += c.get("task_seconds_le:+Inf", 0.0)
        buckets.append(("+Inf", acc))
        yield HistogramMetricFamily(
            "mltfarm_task_seconds",
            "Task latency (kernel seconds)",
            buckets=buckets,
            sum_value=c.get("task_seconds_sum", 0.0),
        )


def render_metrics(backend) -> tuple[bytes, str]:
    reg = CollectorRegistry(auto_describe=False)
    reg.register(FarmCollector(backend))
    return generate_latest(reg), CONTENT_TYPE_LATEST
