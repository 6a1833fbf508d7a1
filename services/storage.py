"""The result store: scenes, task results, merge checkpoints and outputs, by name.

Names (every name the farm records is one of these)::

    scenes/<content_hash>.scene     pickled {"cls": "module:Class", "arrays": to_arrays()}
    jobs/<id>/source/...            the uploaded scene (file store only: kept for operators)
    jobs/<id>/boot/b<i>.a<k>.bin    bootstrap part i written by attempt k
    jobs/<id>/norm.a<k>.bin         the normalization
    jobs/<id>/units/u<i>.a<k>.bin   unit film i (the unit result codec)
    jobs/<id>/merge/prefix.bin      merger checkpoint: canonical sum of units 0..k-1
    jobs/<id>/preview.png           progressive preview
    jobs/<id>/result.exr, .png      final outputs

The bytes live in a folder (``MLTFARM_RESULT_STORE=file``, ``MLTFARM_STORAGE_DIR``; a shared
volume between hosts) or in Redis (``redis``: nothing shared but the Redis URL), see
:mod:`.blobs`. Only farm components write here, so scene pickles are trusted data.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import pickle
import shutil
import tempfile
from pathlib import Path
from typing import Any

from .blobs import FILE_MODE, BlobMissingError, Blobs, FileBlobs, RedisBlobs, open_blobs

__all__ = ["Storage", "BlobMissingError", "FILE_MODE"]


class Storage:
    def __init__(self, root: str | Path | None = None, blobs: Blobs | None = None) -> None:
        if blobs is None:
            if root is None:
                raise ValueError("give a folder or a blob store")
            blobs = FileBlobs(root)
        self.blobs = blobs

    @classmethod
    def from_settings(cls, fs: Any) -> Storage:
        if fs.result_store == "redis":
            return cls(blobs=RedisBlobs(fs.redis_url, fs.namespace, fs.redis_cluster))
        return cls(fs.storage_dir)

    @classmethod
    def from_spec(cls, spec: dict[str, Any]) -> Storage:
        return cls(blobs=open_blobs(spec))

    def spec(self) -> dict[str, Any]:
        """What a child process needs to open the same store (:meth:`from_spec`)."""
        return self.blobs.spec()

    @property
    def root(self) -> Path | None:
        """The folder of a file store (None for Redis)."""
        return self.blobs.root if isinstance(self.blobs, FileBlobs) else None

    def path(self, rel: str | Path) -> Path:
        """The file of ``rel`` in a file store (for tools and tests that want files)."""
        if not isinstance(self.blobs, FileBlobs):
            raise TypeError("the Redis result store has no files")
        return self.blobs.path(rel)

    # -- generic ----------------------------------------------------------------------------
    def write_bytes(self, rel: str, data: bytes, fsync: bool = False, compress: bool = True
                    ) -> str:  # fmt: skip
        self.blobs.put(rel, data, fsync, compress)
        return rel

    def read_bytes(self, rel: str) -> bytes:
        return self.blobs.get(rel)

    def exists(self, rel: str) -> bool:
        return self.blobs.exists(rel)

    def delete(self, rel: str) -> None:
        self.blobs.delete(rel)

    def delete_many(self, rels: list[str]) -> None:
        self.blobs.delete_many(rels)

    def local_path(self, rel: str) -> Path | None:
        """A file to serve ``rel`` from, if the store has one (else read its bytes)."""
        return self.blobs.local_path(rel) if rel else None

    def tmp_path(self, rel: str) -> Path:
        """A temporary file for writers that need a filename (EXR, PNG); :meth:`commit` it."""
        suffix = Path(rel).suffix
        if isinstance(self.blobs, FileBlobs):
            p = self.blobs.path(rel)
            p.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=".tmp-", suffix=suffix)
        else:
            fd, tmp = tempfile.mkstemp(prefix="mltfarm-", suffix=suffix)
        os.close(fd)
        os.chmod(tmp, FILE_MODE)
        return Path(tmp)

    def commit(self, tmp: Path, rel: str) -> str:
        if isinstance(self.blobs, FileBlobs):
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            os.replace(tmp, self.blobs.path(rel))
        else:
            self.blobs.put(rel, tmp.read_bytes(), fsync=True)
            tmp.unlink(missing_ok=True)
        return rel

    def stamp(self, rel: str) -> str:
        """A token that changes whenever ``rel`` is replaced (ETags)."""
        return self.blobs.stamp(rel)

    def read_stamped(self, rel: str) -> tuple[bytes, str]:
        """The bytes of ``rel`` and the stamp of exactly that version."""
        return self.blobs.get_stamped(rel)

    @contextlib.contextmanager
    def as_file(self, rel: str):
        """A local file with the value of ``rel`` (for readers that want a filename)."""
        p = self.local_path(rel)
        if p is not None:
            yield p
            return
        tmp = self.tmp_path(rel)
        try:
            tmp.write_bytes(self.read_bytes(rel))
            yield tmp
        finally:
            tmp.unlink(missing_ok=True)

    def export(self, rel: str, dest: Path) -> Path:
        """Copy (or, from a file store, move) ``rel`` to a local file."""
        src = self.local_path(rel)
        if src is not None:
            shutil.move(str(src), dest)
        else:
            dest.write_bytes(self.read_bytes(rel))
        return dest

    # -- scenes -------------------------------------------------------------------------------
    @staticmethod
    def scene_rel(content_hash: str) -> str:
        return f"scenes/{content_hash}.scene"

    def save_scene(self, scene) -> str:
        rel = self.scene_rel(scene.content_hash)
        if not self.exists(rel):
            cls = type(scene)
            blob = {"cls": f"{cls.__module__}:{cls.__qualname__}", "arrays": scene.to_arrays()}
            self.write_bytes(rel, pickle.dumps(blob, protocol=pickle.HIGHEST_PROTOCOL), True)
        return rel

    def load_scene(self, content_hash: str):
        blob = pickle.loads(self.read_bytes(self.scene_rel(content_hash)))
        mod, _, qual = blob["cls"].partition(":")
        cls = importlib.import_module(mod)
        for part in qual.split("."):
            cls = getattr(cls, part)
        return cls.from_arrays(blob["arrays"])

    # -- jobs -----------------------------------------------------------------------------------
    @staticmethod
    def job_dir(job_id: str) -> str:
        return f"jobs/{job_id}"

    @staticmethod
    def task_result_rel(job_id: str, tid: str, attempt: int) -> str:
        kind = tid[0]
        if kind in ("n", "c"):  # the normalization, auto's choice (kept with the job)
            return f"jobs/{job_id}/{'norm' if kind == 'n' else 'choice'}.a{attempt}.bin"
        folder = {"p": "pilot", "b": "boot", "u": "units"}[kind]
        return f"jobs/{job_id}/{folder}/{tid}.a{attempt}.bin"

    @staticmethod
    def checkpoint_rel(job_id: str) -> str:
        return f"jobs/{job_id}/merge/prefix.bin"

    @staticmethod
    def preview_rel(job_id: str) -> str:
        return f"jobs/{job_id}/preview.png"

    @staticmethod
    def result_rel(job_id: str, ext: str) -> str:
        return f"jobs/{job_id}/result.{ext}"

    def source_root(self) -> Path:
        """Where :meth:`source_dir` makes scratch folders (the Redis store keeps no source)."""
        return Path(tempfile.gettempdir())

    def source_dir(self, job_id: str) -> Path:
        """A folder for the uploaded scene: kept in a file store, scratch otherwise (removed
        by :meth:`drop_source`)."""
        if isinstance(self.blobs, FileBlobs):
            p = self.blobs.path(f"jobs/{job_id}/source")
        else:
            p = self.source_root() / f"mltfarm-source-{job_id}"
        p.mkdir(parents=True, exist_ok=True)
        return p

    def drop_source(self, job_id: str) -> None:
        if not isinstance(self.blobs, FileBlobs):
            shutil.rmtree(self.source_dir(job_id), ignore_errors=True)

    def delete_job(self, job_id: str) -> None:
        self.blobs.delete_tree(self.job_dir(job_id))
        with contextlib.suppress(OSError):
            self.drop_source(job_id)

    def cleanup_intermediates(self, job_id: str) -> None:
        """Drop films, parts and checkpoints of a finished job; keep outputs and source."""
        for sub in ("units", "boot", "pilot", "merge"):
            self.blobs.delete_tree(f"jobs/{job_id}/{sub}")
