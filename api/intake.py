"""Turn a submission (built-in name, inline JSON, uploaded file or bundle) into a job.

Every problem with the input raises :class:`InputError` with an HTTP status and a message;
nothing the user sends can cause a 500 here.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from typing import Any

from mltfarm.services.jobs import LimitError, check_limits, make_job, new_job_id
from mltfarm.services.kernel_api import Kernel
from mltfarm.services.settings import FarmSettings
from mltfarm.services.storage import Storage
from pydantic import ValidationError

from .bundles import BundleError, TooLargeError, extract_bundle, find_scene_file
from .schemas import JobSettings

NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")


class InputError(Exception):
    def __init__(self, status: int, detail: str) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail


def validation_message(e: ValidationError) -> str:
    parts = []
    for err in e.errors()[:5]:
        loc = ".".join(str(x) for x in err.get("loc", ()))
        parts.append(f"{loc}: {err.get('msg')}" if loc else str(err.get("msg")))
    more = f" (+{e.error_count() - 5} more)" if e.error_count() > 5 else ""
    return "; ".join(parts) + more


def builtin_names(kernel) -> set[str]:
    names = set(getattr(kernel, "BUILTIN", {}) or {})
    try:
        from mltfarm.services.render.scene.loader import builtin_names as bn

        names |= set(bn())
    except Exception:
        pass
    return names


_REFS = (
    re.compile(r'"filename"\s*:\s*"([^"]*)"'),  # native JSON
    re.compile(r'\bfilename\s*=\s*"([^"]*)"'),  # XML attributes
    re.compile(r'name\s*=\s*"filename"\s+value\s*=\s*"([^"]*)"'),  # Mitsuba <string>
    re.compile(r'value\s*=\s*"([^"]*)"\s+name\s*=\s*"filename"'),
)


def check_references(scene_file: Path, root: Path) -> None:
    """Refuse a scene that names files outside its own upload (absolute paths, ``..``)."""
    text = scene_file.read_text(errors="replace")
    root = root.resolve()
    for rx in _REFS:
        for name in rx.findall(text):
            p = Path(name)
            target = (scene_file.parent / p).resolve()
            if (
                p.is_absolute()
                or name.startswith("~")
                or (target != root and root not in target.parents)
            ):
                raise InputError(400, f"scene refers to a file outside its bundle: {name!r}")


class Intake:
    def __init__(self, storage: Storage, kernel: Kernel, fs: FarmSettings) -> None:
        self.storage, self.kernel, self.fs = storage, kernel, fs

    def _load(self, source: str | Path, root: Path | None = None):
        if root is not None:
            check_references(Path(source), root)
        try:
            return self.kernel.load_job_scene(source)
        except (MemoryError, RecursionError) as e:
            raise InputError(413, f"scene too large to load: {type(e).__name__}") from e
        except ValidationError as e:
            raise InputError(422, f"invalid scene: {validation_message(e)}") from e
        except Exception as e:  # SceneError, OSError (missing mesh), ValueError, parse errors
            folder = str(self.storage.root or self.storage.source_root())  # not shown to clients
            msg = " ".join(str(e).replace(folder, "").split()) or type(e).__name__
            raise InputError(422, f"invalid scene: {msg[:1000]}") from e

    def submit(self, params: JobSettings, source: dict[str, Any], slots: int = 1
               ) -> tuple[Any, dict]:  # fmt: skip
        """``source`` is {"name": str} | {"inline": dict} | {"file": Path, "filename": str}
        | {"bundle": Path, "scene_file": str | None}; ``slots`` is the farm's live task
        slots (a time budget plans its chains for them). Returns (job, plan record)."""
        job_id = new_job_id()
        try:
            scene = self._scene(job_id, source)
            try:
                check_limits(params, scene.width, scene.height, self.fs)
            except LimitError as e:
                raise InputError(422, str(e)) from e
            settings = params.to_settings_dict()
            for key in ("priority", "scene"):  # job fields, not render settings
                settings.pop(key, None)
            try:
                s = self.kernel.RenderSettings.from_dict(settings)
                if params.time_budget and not ({"spp", "mpp"} & params.model_fields_set):
                    s = self.kernel.for_time_budget(scene, s, slots)  # the deadline ends it
                plan = self.kernel.plan(scene, s)
            except (ValueError, TypeError, AssertionError) as e:
                raise InputError(422, f"invalid settings: {e}") from e
            self.storage.save_scene(scene)
            name = source.get("name") or getattr(scene, "name", "") or "scene"
            job, rec = make_job(scene, s, plan, params, params.priority, str(name))
            job.id = job_id
            return job, rec
        except BaseException:
            self.storage.delete_job(job_id)
            raise
        finally:
            self.storage.drop_source(job_id)  # scratch copy, unless the store keeps it

    def _scene(self, job_id: str, source: dict[str, Any]):
        if "name" in source:
            name = source["name"]
            if not NAME.match(name) or name not in builtin_names(self.kernel):
                known = ", ".join(sorted(builtin_names(self.kernel))) or "none"
                raise InputError(422, f"unknown built-in scene {name[:64]!r} (known: {known})")
            return self._load(name)
        src = self.storage.source_dir(job_id)
        if "inline" in source:
            text = json.dumps(source["inline"])
            if len(text) > self.fs.max_inline_scene_bytes:
                raise InputError(413, "inline scene is too large")
            path = src / "scene.json"
            path.write_text(text)
            return self._load(path, src)
        if "file" in source:
            suffix = Path(source.get("filename") or "").suffix.lower()
            if suffix not in (".json", ".xml"):
                raise InputError(415, "scene file must be .json or .xml (or send a bundle)")
            path = src / f"scene{suffix}"
            shutil.copyfile(source["file"], path)
            return self._load(path, src)
        if "bundle" in source:
            try:
                names = extract_bundle(
                    source["bundle"],
                    src,
                    self.fs.max_bundle_uncompressed,
                    self.fs.max_bundle_members,
                )
                rel = find_scene_file(names, source.get("scene_file"))
            except TooLargeError as e:
                raise InputError(413, str(e)) from e
            except BundleError as e:
                raise InputError(400, str(e)) from e
            return self._load(src / rel, src)
        raise InputError(400, "no scene given")
