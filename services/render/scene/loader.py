"""Load a scene from a native JSON file, a Mitsuba 3 XML file or a built-in name.

``load_scene("cornell")`` resolves ``examples/cornell.json`` in the repository or
the installed ``builtin/`` package data. Every failure is a :class:`SceneError`
with a readable message (pydantic errors become one line each).
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

from pydantic import ValidationError

from .compile import SceneError, compile_scene
from .compiled import CompiledScene
from .mitsuba_parse import validation_lines
from .mitsuba_xml import import_mitsuba_xml
from .model import SceneDescription

log = logging.getLogger(__name__)

_HERE = Path(__file__).resolve().parent
# Repository checkout first (services/render/scene -> repo root), then package data.
BUILTIN_DIRS = (_HERE.parents[2] / "examples", _HERE / "builtin")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")


@dataclass
class LoadedScene:
    description: SceneDescription
    base_dir: Path  # mesh filenames resolve against this folder
    source: Path
    warnings: list[str] = field(default_factory=list)
    sample_count: int | None = None  # spp hint from a Mitsuba sampler
    shape_origins: list[str] = field(default_factory=list)  # "file.xml:LINE" per shape


def builtin_names() -> list[str]:
    """Names that :func:`load_scene` resolves without a path."""
    return sorted({p.stem for d in BUILTIN_DIRS if d.is_dir() for p in d.glob("*.json")})


def resolve_source(source: str | Path) -> Path:
    """The file a source names: a .json/.xml path, or a built-in scene name."""
    if isinstance(source, Path) or Path(source).suffix.lower() in (".json", ".xml"):
        path = Path(source)
        if not path.is_file():
            raise SceneError(f"scene file not found: {path}")
        if path.suffix.lower() not in (".json", ".xml"):
            raise SceneError(f"{path}: unsupported scene format (expected .json or .xml)")
        return path
    if _NAME.match(source):
        for d in BUILTIN_DIRS:
            if (d / f"{source}.json").is_file():
                return d / f"{source}.json"
    if Path(source).is_file():
        raise SceneError(f"{source}: unsupported scene format (expected .json or .xml)")
    names = ", ".join(builtin_names()) or "none installed"
    raise SceneError(f"unknown scene '{source}': not a .json/.xml file nor a built-in ({names})")


def read_scene(
    source: str | Path, *, base_dir: Path | None = None, params: dict[str, str] | None = None
) -> LoadedScene:
    """Load a scene with everything the import knows (warnings, spp hint, origins).

    ``params`` substitute ``$name`` in Mitsuba XML (ignored for JSON).
    """
    path = resolve_source(source)
    base = Path(base_dir) if base_dir is not None else path.parent
    if path.suffix.lower() == ".xml":
        imp = import_mitsuba_xml(path, params)
        origins = [f"{path.name}:{line}" for line in imp.shape_lines]
        return LoadedScene(imp.description, base, path, imp.warnings, imp.sample_count, origins)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise SceneError(f"{path}: cannot read the scene file: {e}") from e
    try:
        desc = SceneDescription.model_validate_json(text)
    except ValidationError as e:
        lines = validation_lines(e)
        raise SceneError(
            f"{path.name}: invalid scene ({len(lines)} error{'s' * (len(lines) > 1)}):\n  "
            + "\n  ".join(lines)
        ) from None
    return LoadedScene(desc, base, path)


def load_scene(
    source: str | Path, *, base_dir: Path | None = None, params: dict[str, str] | None = None
) -> tuple[SceneDescription, Path]:
    """(description, base_dir) for a .json path, an .xml path or a built-in name.

    ``base_dir`` defaults to the scene file's folder. Import warnings are logged.
    """
    loaded = read_scene(source, base_dir=base_dir, params=params)
    for w in loaded.warnings:
        log.warning("%s", w)
    return loaded.description, loaded.base_dir


def load_compiled(
    source: str | Path, *, base_dir: Path | None = None, params: dict[str, str] | None = None
) -> CompiledScene:
    """Load and compile a scene; import warnings land in ``CompiledScene.warnings``."""
    loaded = read_scene(source, base_dir=base_dir, params=params)
    try:
        compiled = compile_scene(loaded.description, loaded.base_dir)
    except SceneError as e:
        raise SceneError(_locate(str(e), loaded)) from e
    compiled.warnings = [*loaded.warnings, *compiled.warnings]
    return compiled


def _locate(message: str, loaded: LoadedScene) -> str:
    """Prefix compile errors about ``shapes[i]`` with the XML line of that shape."""
    m = re.match(r"shapes\[(\d+)\]", message)
    if m and int(m.group(1)) < len(loaded.shape_origins):
        return f"{loaded.shape_origins[int(m.group(1))]}: {message}"
    return f"{loaded.source.name}: {message}"


def scene_schema_json() -> str:
    """The JSON Schema of the native format, as checked in at docs/scene-schema.json."""
    return json.dumps(SceneDescription.model_json_schema(), indent=2) + "\n"
