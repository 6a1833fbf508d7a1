"""Where the result store keeps its bytes: a folder (a shared volume), or Redis.

Both take and give whole values by name (``jobs/<id>/units/u3.a1.bin``, ``scenes/<hash>
.scene``, ...). The Redis store needs no disk shared between hosts: each value is a hash
``ns:blob:{<job or scene>}:<name>`` of 1 MiB chunks, each compressed by Blosc2 (LZ4 after a
byte shuffle of 8-byte words, which is where float64 films compress; images and the
merger's checkpoints are kept as they are), plus a ``meta`` field.
The chunks go to a temporary key that is then renamed, so a reader sees a whole value or
none. Every key of a job carries its ``{<job id>}`` tag (one slot on Redis Cluster), and a
per-job index set lists them for deletion.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import tempfile
import threading
from pathlib import Path
from typing import Any, Protocol

import blosc2

CHUNK = 1 << 20
# One thread per call: the callers (merger prefetch, workers) run in parallel already, and
# Blosc's own threads slowed decompression 2-4x on a busy 2-core machine.
blosc2.set_nthreads(1)
# ... but without the GIL (Blosc keeps it by default): the merger's read-ahead threads then
# decompress while its main thread folds and the other thread parses a reply. Chunks are
# 1 MiB, so releasing it costs nothing measurable.
blosc2.set_releasegil(True)
# Replies of 1 MiB chunks are read in pieces this large (redis-py's default is 64 KiB: 16x
# the recv calls and parser feeds per chunk).
READ_SIZE = 1 << 20
RAW_SUFFIXES = (".exr", ".png")  # already compressed
# A reading thread keeps its receive buffer (see _read_bulk_strings) up to this size; a
# larger value (a big scene) gets a buffer of its own, freed with it.
KEEP_RX_BYTES = 64 << 20


class BlobMissingError(FileNotFoundError):
    """No value under that name (never written, deleted, or lost with the server)."""


class Blobs(Protocol):
    def put(self, name: str, data: bytes, fsync: bool = False, compress: bool = True
            ) -> None: ...  # fmt: skip
    def get(self, name: str) -> bytes: ...
    def stamp(self, name: str) -> str: ...
    def get_stamped(self, name: str) -> tuple[bytes, str]: ...
    def exists(self, name: str) -> bool: ...
    def delete(self, name: str) -> None: ...
    def delete_many(self, names: list[str]) -> None: ...
    def delete_tree(self, prefix: str) -> None: ...
    def local_path(self, name: str) -> Path | None: ...
    def spec(self) -> dict[str, Any]: ...


def _file_mode() -> int:
    # mkstemp makes 0600 files; results should get the mode open() would give them.
    # Read once at import, while no other thread can race on the process umask.
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


FILE_MODE = _file_mode()


class FileBlobs:
    """Values as files under ``root``; writes are atomic (temporary file, then rename)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, name: str | Path) -> Path:
        p = (self.root / name).resolve()
        if p != self.root and self.root not in p.parents:
            raise ValueError(f"path escapes the result store: {name}")
        return p

    def put(self, name: str, data: bytes, fsync: bool = False, compress: bool = True
            ) -> None:  # fmt: skip
        """``compress`` is the Redis store's (files are stored as they are)."""
        p = self.path(name)
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=".tmp-" + p.name)
        os.chmod(tmp, FILE_MODE)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                if fsync:
                    f.flush()
                    os.fsync(f.fileno())
            os.replace(tmp, p)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def get(self, name: str) -> bytes:
        try:
            return self.path(name).read_bytes()
        except FileNotFoundError as e:
            raise BlobMissingError(name) from e

    @staticmethod
    def _stamp(st: os.stat_result) -> str:
        return f"{st.st_ino}:{st.st_mtime_ns}:{st.st_size}"

    def stamp(self, name: str) -> str:
        """Changes whenever the value is replaced (for ETags)."""
        try:
            return self._stamp(os.stat(self.path(name)))
        except FileNotFoundError as e:
            raise BlobMissingError(name) from e

    def get_stamped(self, name: str) -> tuple[bytes, str]:
        # writers replace the file (os.replace) while readers read it: the bytes and the
        # stamp come from one open file, so they belong together
        try:
            with open(self.path(name), "rb") as f:
                return f.read(), self._stamp(os.fstat(f.fileno()))
        except FileNotFoundError as e:
            raise BlobMissingError(name) from e

    def exists(self, name: str) -> bool:
        return bool(name) and self.path(name).exists()

    def delete(self, name: str) -> None:
        if name:
            self.path(name).unlink(missing_ok=True)

    def delete_many(self, names: list[str]) -> None:
        for name in names:
            self.delete(name)

    def delete_tree(self, prefix: str) -> None:
        shutil.rmtree(self.path(prefix), ignore_errors=True)

    def local_path(self, name: str) -> Path | None:
        p = self.path(name)
        return p if p.is_file() else None

    def spec(self) -> dict[str, Any]:
        return {"kind": "file", "root": str(self.root)}


def _tag(name: str) -> str:
    """The hash tag of a value: its job id (``jobs/<id>/...``), else its folder (scenes,
    one slot per scene)."""
    parts = name.split("/")
    if len(parts) >= 2 and parts[0] == "jobs":
        return parts[1]
    return name


def compress_chunks(data: bytes | bytearray | memoryview) -> list[bytes]:
    view = memoryview(data)
    return [
        blosc2.compress2(
            view[i : i + CHUNK],
            typesize=8,
            clevel=1,
            codec=blosc2.Codec.LZ4,
            filters=[blosc2.Filter.SHUFFLE],
        )  # fmt: skip
        for i in range(0, len(view), CHUNK)
    ] or [b""]


def _uninitialized_bytearray() -> Any:
    """``bytearray(n)`` without zeroing it (CPython's C API; elsewhere zeroed): every byte
    of a decoded value is written anyway, and zeroing a film was 7 % of the merger's CPU."""
    try:
        import ctypes

        make = ctypes.pythonapi.PyByteArray_FromStringAndSize
        make.restype, make.argtypes = ctypes.py_object, [ctypes.c_void_p, ctypes.c_ssize_t]
        return lambda n: make(None, n)
    except (AttributeError, OSError):
        return bytearray


_new_bytearray = _uninitialized_bytearray()


def decompress(chunks: list[bytes] | list[memoryview], size: int) -> bytearray:
    if len(chunks) != max(1, -(-size // CHUNK)):
        raise ValueError(f"{len(chunks)} chunks for {size} bytes")
    if size == 0:
        return bytearray()
    out = _new_bytearray(size)
    view = memoryview(out)
    for i, c in enumerate(chunks):
        n = min(CHUNK, size - i * CHUNK)
        if blosc2.get_cbuffer_sizes(c)[0] != n:  # so that no byte of `out` is left unwritten
            raise ValueError(f"chunk {i} does not hold {n} bytes")
        blosc2.decompress2(c, dst=view[i * CHUNK : i * CHUNK + n])
    return out


class _Rx:
    """A thread's receive buffer for :func:`_read_bulk_strings`."""

    def __init__(self, size: int = 1 << 20) -> None:
        self.buf = bytearray(size)
        self.mv = memoryview(self.buf)


def _read_bulk_strings(sock: Any, rx: _Rx) -> list[memoryview]:
    """One RESP reply that is an array (or RESP3 map) of bulk strings, read from ``sock``
    straight into ``rx``'s buffer: the strings are views of it, valid until the thread's
    next read. (redis-py's parser copies each value twice more, into its reader and then
    into a bytes object: for a film, a third of the merger's cost of reading it.)"""
    import redis

    buf, mv = rx.buf, rx.mv
    filled = pos = 0

    def fill(end: int) -> None:  # receive until buf[:end] is filled
        nonlocal buf, mv, filled
        if end > len(buf):
            new = bytearray(max(end, 2 * len(buf)))
            nmv = memoryview(new)
            nmv[:filled] = mv[:filled]
            buf, mv = new, nmv
        while filled < end:
            n = sock.recv_into(mv[filled:])
            if not n:
                raise redis.ConnectionError("the server closed the connection")
            filled += n

    def line() -> bytes:
        nonlocal pos
        while (i := buf.find(b"\r\n", pos, filled)) < 0:
            fill(filled + 1)
        out = bytes(mv[pos:i])
        pos = i + 2
        return out

    head = line()
    if head[:1] == b"-":
        raise redis.ResponseError(head[1:].decode(errors="replace"))
    if head[:1] not in (b"*", b"%"):
        raise redis.InvalidResponse(f"not an array reply: {head[:40]!r}")
    n = max(0, int(head[1:])) * (2 if head[:1] == b"%" else 1)
    spans = []
    for _ in range(n):
        h = line()
        if h[:1] != b"$":
            raise redis.InvalidResponse(f"not a bulk string: {h[:40]!r}")
        size = int(h[1:])
        fill(pos + size + 2)
        if mv[pos + size : pos + size + 2] != b"\r\n":
            raise redis.InvalidResponse("a bulk string without its terminator")
        spans.append((pos, size))
        pos += size + 2
    if filled != pos:  # more than this reply: the connection is out of step
        raise redis.InvalidResponse("bytes after the reply")
    if len(buf) <= KEEP_RX_BYTES:
        rx.buf, rx.mv = buf, mv
    return [mv[a : a + k] for a, k in spans]


TMP_TTL_SECONDS = 3600
# KEYS: the written temporary key, the value's key, the job's index (one slot: one tag)
_COMMIT = """
redis.call('RENAME', KEYS[1], KEYS[2])
redis.call('PERSIST', KEYS[2])
redis.call('SADD', KEYS[3], ARGV[1])
return 1
"""


class RedisBlobs:
    """Values in Redis (standalone or cluster), chunked and compressed."""

    def __init__(self, url: str, namespace: str = "mltfarm", cluster: bool | None = None):
        self.url, self.ns, self.cluster = url, namespace, cluster
        self._r: Any = None
        self._commit: Any = None
        self._tls = threading.local()  # each thread's receive buffer

    @property
    def r(self) -> Any:
        if self._r is None:
            from .queue.redis_backend import connect

            r = connect(self.url, self.cluster, decode=False, read_size=READ_SIZE)
            self._commit = r.register_script(_COMMIT)
            self._r = r
        return self._r

    def key(self, name: str) -> str:
        return f"{self.ns}:blob:{{{_tag(name)}}}:{name}"

    def index(self, name: str) -> str:
        return f"{self.ns}:blob:{{{_tag(name)}}}:index"

    def put(self, name: str, data: bytes, fsync: bool = False, compress: bool = True
            ) -> None:  # fmt: skip
        """``compress=False``: the chunks as they are (an image is compressed already; a
        value written often and read rarely costs more to compress than it saves)."""
        raw = not compress or name.endswith(RAW_SUFFIXES)
        view = memoryview(data)  # raw chunks are slices of it, not copies
        chunks = [view[i : i + CHUNK] for i in range(0, len(view), CHUNK)] if raw \
            else compress_chunks(data)  # fmt: skip
        meta = {"codec": "raw" if raw else "blosc2", "size": len(data), "chunks": len(chunks),
                "stamp": secrets.token_hex(8)}  # fmt: skip
        key = self.key(name)
        tmp = f"{key}:tmp-{secrets.token_hex(4)}"
        p = self.r.pipeline(transaction=False)
        p.hset(tmp, "meta", json.dumps(meta))
        for i in range(0, len(chunks), 8):
            p.hset(tmp, mapping={str(j): chunks[j] for j in range(i, min(i + 8, len(chunks)))})
        p.expire(tmp, TMP_TTL_SECONDS)  # a writer that dies here leaves no garbage for long
        p.execute()
        self._commit(keys=[tmp, key, self.index(name)], args=[name])

    def get(self, name: str) -> bytes:
        return self.get_stamped(name)[0]

    def _hgetall_raw(self, key: str) -> dict[bytes, memoryview] | None:
        """HGETALL ``key``, read into this thread's receive buffer (the values are views
        of it, valid until the thread's next read). None if that failed: the client's
        own path then retries, follows cluster redirects and raises its errors."""
        import redis

        try:
            r = self.r
            if isinstance(r, redis.RedisCluster):
                pool = r.get_redis_connection(r.get_node_from_key(key)).connection_pool
            else:
                pool = r.connection_pool
            conn = pool.get_connection()
        except (redis.RedisError, OSError, AttributeError):
            return None
        try:
            conn.send_command("HGETALL", key)
            sock = getattr(conn, "_sock", None)
            if sock is None:
                raise redis.ConnectionError("no socket")
            rx = getattr(self._tls, "rx", None)
            if rx is None:
                rx = self._tls.rx = _Rx()
            vals = _read_bulk_strings(sock, rx)
        except (redis.RedisError, OSError):
            conn.disconnect()  # mid-reply or out of step: never reuse it
            return None
        except BaseException:
            conn.disconnect()
            raise
        finally:
            pool.release(conn)
        return {bytes(vals[i]): vals[i + 1] for i in range(0, len(vals) - 1, 2)}

    def get_stamped(self, name: str) -> tuple[bytes, str]:
        # one read: the rename makes it all one version
        h: dict[bytes, Any] | None = self._hgetall_raw(self.key(name))
        if h is None:
            h = self.r.hgetall(self.key(name))
        if not h or b"meta" not in h:
            raise BlobMissingError(name)
        meta = json.loads(bytes(h[b"meta"]))
        chunks = [h[str(i).encode()] for i in range(int(meta["chunks"]))]
        if meta["codec"] == "raw":
            return b"".join(chunks), meta["stamp"]
        # a bytearray, not a copy to bytes: 10 MB films are decoded in place by the merger
        return decompress(chunks, int(meta["size"])), meta["stamp"]  # type: ignore[return-value]

    def stamp(self, name: str) -> str:
        m = self.r.hget(self.key(name), "meta")
        if m is None:
            raise BlobMissingError(name)
        return str(json.loads(m)["stamp"])

    def exists(self, name: str) -> bool:
        return bool(name) and bool(self.r.exists(self.key(name)))

    def delete(self, name: str) -> None:
        if name:
            p = self.r.pipeline(transaction=True)
            p.delete(self.key(name))
            p.srem(self.index(name), name)
            p.execute()

    def delete_many(self, names: list[str]) -> None:
        """Several values in one round trip (the merger drops the units a checkpoint
        covers). Per value, as :meth:`delete`: the value first, then its index entry."""
        names = [n for n in names if n]
        for i in range(0, len(names), 256):
            p = self.r.pipeline(transaction=False)
            for n in names[i : i + 256]:
                p.delete(self.key(n))
                p.srem(self.index(n), n)
            p.execute()

    def delete_tree(self, prefix: str) -> None:
        idx = self.index(prefix.rstrip("/") + "/")
        names = [n.decode() for n in self.r.smembers(idx)]
        doomed = [n for n in names if n.startswith(prefix.rstrip("/") + "/")]
        for i in range(0, len(doomed), 256):
            part = doomed[i : i + 256]
            p = self.r.pipeline(transaction=True)
            p.delete(*[self.key(n) for n in part])
            p.srem(idx, *part)
            p.execute()

    def local_path(self, name: str) -> Path | None:
        return None

    def spec(self) -> dict[str, Any]:
        return {"kind": "redis", "url": self.url, "namespace": self.ns, "cluster": self.cluster}


def open_blobs(spec: dict[str, Any]) -> Blobs:
    if spec.get("kind") == "redis":
        return RedisBlobs(spec["url"], spec.get("namespace", "mltfarm"), spec.get("cluster"))
    return FileBlobs(spec["root"])
