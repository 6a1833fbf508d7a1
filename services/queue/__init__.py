"""The farm's task queue and state store: a protocol with a Redis and an in-memory
implementation (the embedded local farm). See :mod:`mltfarm.services.redis_keys`."""

from .base import Backend, ClaimedTask, Outcome

__all__ = ["Backend", "ClaimedTask", "Outcome", "backend_for", "open_backend"]


def open_backend(
    url: str | None, namespace: str = "mltfarm", config=None, cluster: bool | None = None
) -> Backend:
    """``memory://`` (or None) gives an in-process backend; anything else is a Redis URL
    (a cluster node is detected unless ``cluster`` says)."""
    if not url or url.startswith("memory:"):
        from .memory import MemoryBackend

        return MemoryBackend(config)
    from .redis_backend import RedisBackend

    return RedisBackend(url, namespace=namespace, config=config, cluster=cluster)


def backend_for(fs) -> Backend:
    """The backend a FarmSettings names, configured with its lease and retry settings."""
    from .base import QueueConfig

    return open_backend(fs.redis_url, fs.namespace, QueueConfig.from_settings(fs), fs.redis_cluster)
