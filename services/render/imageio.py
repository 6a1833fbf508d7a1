"""EXR output and sRGB PNG previews through OpenImageIO."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

METADATA_PREFIX = "mltfarm:"


def write_exr(path: Path | str, img: np.ndarray, metadata: dict[str, object] | None = None) -> None:
    """Write (H, W, 3) float32 RGB with zip compression; metadata become string,
    int or float attributes named ``mltfarm:<key>`` (ints beyond 32 bits as decimal strings,
    other values as JSON)."""
    import OpenImageIO as oiio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.ascontiguousarray(img, dtype=np.float32)
    h, w = img.shape[:2]
    spec = oiio.ImageSpec(w, h, 3, "float")
    spec.attribute("compression", "zip")
    for key, value in sorted((metadata or {}).items()):
        name = METADATA_PREFIX + key
        if isinstance(value, bool):
            spec.attribute(name, int(value))
        elif isinstance(value, int) and not -(2**31) <= value < 2**31:
            # EXR int attributes are 32-bit (OIIO raises bad_cast): a long render's ray
            # count is written as its decimal string
            spec.attribute(name, str(value))
        elif isinstance(value, int | float | str):
            spec.attribute(name, value)
        else:
            spec.attribute(name, json.dumps(value, sort_keys=True))
    # Keep the file a pure function of pixels and metadata (bitwise reproducible).
    spec.attribute("DateTime", "")
    spec.attribute("Software", "mltfarm")
    tmp = path.with_suffix(path.suffix + ".tmp")
    out = oiio.ImageOutput.create(str(path))
    if out is None or not out.open(str(tmp), spec):
        raise OSError(f"cannot write {path}: {oiio.geterror()}")
    ok = out.write_image(img)
    out.close()
    if not ok:
        raise OSError(f"cannot write {path}: {oiio.geterror()}")
    tmp.replace(path)


def read_exr(path: Path | str) -> tuple[np.ndarray, dict[str, object]]:
    """Read an EXR back: (H, W, C) float32 and its ``mltfarm:`` metadata."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OSError(f"cannot read {path}: {oiio.geterror()}")
    spec = inp.spec()
    img = inp.read_image("float")
    inp.close()
    meta: dict[str, object] = {}
    for attr in spec.extra_attribs:
        if attr.name.startswith(METADATA_PREFIX):
            meta[attr.name[len(METADATA_PREFIX) :]] = attr.value
    return np.asarray(img, dtype=np.float32), meta


def tonemap_srgb(img: np.ndarray, exposure: float = 1.0) -> np.ndarray:
    """(H, W, 3) linear -> (H, W, 3) uint8 sRGB; non-finite pixels become black."""
    x = np.nan_to_num(np.asarray(img, dtype=np.float64) * exposure, nan=0.0, posinf=0.0)
    x = np.clip(x, 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return (srgb * 255.0 + 0.5).astype(np.uint8)


def write_png(path: Path | str, img: np.ndarray, exposure: float = 1.0) -> None:
    import OpenImageIO as oiio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    px = np.ascontiguousarray(tonemap_srgb(img, exposure))
    h, w = px.shape[:2]
    out = oiio.ImageOutput.create(str(path))
    if out is None or not out.open(str(path), oiio.ImageSpec(w, h, 3, "uint8")):
        raise OSError(f"cannot write {path}: {oiio.geterror()}")
    out.write_image(px)
    out.close()
