"""The result store: a directory (a shared volume under compose) for scenes, films and outputs.

Layout under ``root`` (every path the farm records is relative to it)::

    scenes/<content_hash>.scene     pickled {"cls": "module:Class", "arrays": to_arrays()}
    jobs/<id>/source/...            the uploaded scene (native JSON, or an extracted bundle)
    jobs/<id>/boot/b<i>.a<k>.bin    bootstrap part i written by attempt k
    jobs/<id>/norm.a<k>.bin         the normalization
    jobs/<id>/units/u<i>.a<k>.bin   unit film i (kernel UnitResult bytes)
    jobs/<id>/merge/prefix.bin      merger checkpoint: canonical sum of units 0..k-1
    jobs/<id>/preview.png           progressive preview
    jobs/<id>/result.exr, .png      final outputs

Writes are atomic (temporary file in the same folder, then ``os.replace``). Only farm
components write here, so scene pickles are trusted data.
"""

from __future__ import annotations

import importlib
import os
import pickle
import shutil
import tempfile
from pathlib import Path


def _file_mode() -> int:
    # mkstemp makes 0600 files; results should get the mode open() would give them.
    # Read once at import, while no other thread can race on the process umask.
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


FILE_MODE = _file_mode()


class Storage:
    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, rel: str | Path) -> Path:
        p = (self.root / rel).resolve()
        if p != self.root and self.root not in p.parents:
            raise ValueError(f"path escapes the result store: {rel}")
        return p

    # -- generic ----------------------------------------------------------------------------
    def write_bytes(self, rel: str, data: bytes, fsync: bool = False) -> str:
        p = self.path(rel)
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
        return rel

    def read_bytes(self, rel: str) -> bytes:
        return self.path(rel).read_bytes()

    def exists(self, rel: str) -> bool:
        return bool(rel) and self.path(rel).exists()

    def delete(self, rel: str) -> None:
        if rel:
            self.path(rel).unlink(missing_ok=True)

    def tmp_path(self, rel: str) -> Path:
        """A temporary file next to ``rel`` for writers that need a filename (EXR, PNG)."""
        p = self.path(rel)
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=".tmp-", suffix=p.suffix)
        os.close(fd)
        os.chmod(tmp, FILE_MODE)
        return Path(tmp)

    def commit(self, tmp: Path, rel: str) -> str:
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, self.path(rel))
        return rel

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
        if kind == "n":
            return f"jobs/{job_id}/norm.a{attempt}.bin"
        folder = {"b": "boot", "u": "units"}[kind]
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

    def source_dir(self, job_id: str) -> Path:
        p = self.path(f"jobs/{job_id}/source")
        p.mkdir(parents=True, exist_ok=True)
        return p

    def delete_job(self, job_id: str) -> None:
        shutil.rmtree(self.path(self.job_dir(job_id)), ignore_errors=True)

    def cleanup_intermediates(self, job_id: str) -> None:
        """Drop films, parts and checkpoints of a finished job; keep outputs and source."""
        for sub in ("units", "boot", "merge"):
            shutil.rmtree(self.path(f"jobs/{job_id}/{sub}"), ignore_errors=True)


# -- unit result files ----------------------------------------------------------------------------
_RESULT_MAGIC = b"MLTFUR1\n"


def encode_result(r) -> bytes:
    """A unit result as ``magic, header length, JSON header, raw film bytes``.

    Decoding is a zero-copy ``np.frombuffer`` (several times faster than the kernel's npz),
    which matters to the merger. Results with more than ``film`` and ``counts`` use the
    kernel's own ``to_bytes``."""
    import dataclasses
    import json

    import numpy as np

    names = {f.name for f in dataclasses.fields(r)} if dataclasses.is_dataclass(r) else set()
    if names != {"film", "counts"}:
        return r.to_bytes()
    film = np.ascontiguousarray(r.film)
    counts = {str(k): float(v) for k, v in r.counts.items()}
    head = json.dumps({"shape": film.shape, "dtype": film.dtype.str, "counts": counts}).encode()
    return b"".join([_RESULT_MAGIC, len(head).to_bytes(8, "little"), head, film.tobytes()])


def decode_result(kernel, data: bytes):
    import json

    import numpy as np

    if not data.startswith(_RESULT_MAGIC):
        return kernel.UnitResult.from_bytes(data)
    n = int.from_bytes(data[8:16], "little")
    head = json.loads(data[16 : 16 + n])
    film = np.frombuffer(data, dtype=np.dtype(head["dtype"]), offset=16 + n)
    return kernel.UnitResult(film=film.reshape(head["shape"]), counts=dict(head["counts"]))
