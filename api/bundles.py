"""Safe intake of uploaded scene bundles (.zip, .tar, .tar.gz, ...).

Rejected: absolute names, ``..`` components, backslashes and drive letters, links and
special files, more than ``max_members`` members, and more than ``max_total`` bytes once
uncompressed (counted while extracting, not trusted from headers), so a zip bomb stops at
the cap.
"""

from __future__ import annotations

import re
import stat
import tarfile
import zipfile
from pathlib import Path, PurePosixPath

CHUNK = 1 << 20
SCENE_SUFFIXES = (".xml", ".json")


class BundleError(ValueError):
    """A bundle that is refused; the message says why."""


class TooLargeError(BundleError):
    pass


def safe_member_name(name: str) -> PurePosixPath:
    if not name or "\x00" in name:
        raise BundleError("empty or NUL member name in bundle")
    if "\\" in name:
        raise BundleError(f"backslash in bundle member name: {name!r}")
    if name.startswith("/") or re.match(r"^[A-Za-z]:", name):
        raise BundleError(f"absolute path in bundle: {name!r}")
    p = PurePosixPath(name)
    if any(part == ".." for part in p.parts):
        raise BundleError(f"path traversal in bundle: {name!r}")
    parts = [x for x in p.parts if x not in ("", ".")]
    if not parts:
        raise BundleError(f"bad member name in bundle: {name!r}")
    return PurePosixPath(*parts)


class _Budget:
    def __init__(self, max_total: int, max_members: int) -> None:
        self.left = max_total
        self.max_total = max_total
        self.members = 0
        self.max_members = max_members

    def member(self) -> None:
        self.members += 1
        if self.members > self.max_members:
            raise TooLargeError(f"bundle has more than {self.max_members} members")

    def declare(self, size: int) -> None:
        if size > self.left:
            raise TooLargeError(f"bundle is larger than {self.max_total} bytes uncompressed")

    def take(self, n: int) -> None:
        self.left -= n
        if self.left < 0:
            raise TooLargeError(f"bundle is larger than {self.max_total} bytes uncompressed")


def _target(dest: Path, rel: PurePosixPath) -> Path:
    out = (dest / rel).resolve()
    if dest not in out.parents:
        raise BundleError(f"bundle member escapes the folder: {rel}")
    return out


def _copy(src, out: Path, budget: _Budget) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "wb") as f:
        while chunk := src.read(CHUNK):
            budget.take(len(chunk))
            f.write(chunk)


def extract_bundle(archive: Path, dest: Path, max_total: int, max_members: int) -> list[str]:
    """Extract into ``dest``; returns member paths (posix, relative). Raises BundleError."""
    dest = dest.resolve()
    dest.mkdir(parents=True, exist_ok=True)
    budget = _Budget(max_total, max_members)
    names: list[str] = []
    if zipfile.is_zipfile(archive):
        try:
            with zipfile.ZipFile(archive) as zf:
                infos = zf.infolist()
                if len(infos) > max_members:
                    raise TooLargeError(f"bundle has more than {max_members} members")
                total = 0
                for info in infos:
                    rel = safe_member_name(info.filename)
                    mode = (info.external_attr >> 16) & 0o170000
                    if mode and mode not in (stat.S_IFREG, stat.S_IFDIR):
                        raise BundleError(f"link or special file in bundle: {info.filename!r}")
                    total += info.file_size
                    budget.declare(total)
                for info in infos:
                    budget.member()
                    rel = safe_member_name(info.filename)
                    if info.is_dir():
                        _target(dest, rel).mkdir(parents=True, exist_ok=True)
                        continue
                    with zf.open(info) as src:
                        _copy(src, _target(dest, rel), budget)
                    names.append(rel.as_posix())
        except (zipfile.BadZipFile, zipfile.LargeZipFile, NotImplementedError, EOFError) as e:
            raise BundleError(f"corrupt zip bundle: {e}") from e
        return names
    try:
        with tarfile.open(archive, mode="r:*") as tf:
            while (m := tf.next()) is not None:
                budget.member()
                rel = safe_member_name(m.name)
                if m.isdir():
                    _target(dest, rel).mkdir(parents=True, exist_ok=True)
                    continue
                if not m.isfile():
                    raise BundleError(f"link or special file in bundle: {m.name!r}")
                budget.declare(m.size)
                member = tf.extractfile(m)
                if member is None:
                    raise BundleError(f"unreadable bundle member: {m.name!r}")
                _copy(member, _target(dest, rel), budget)
                names.append(rel.as_posix())
    except tarfile.TarError as e:
        raise BundleError(f"not a zip or tar bundle ({e})") from e
    except (EOFError, OSError) as e:
        if isinstance(e, BundleError):
            raise
        raise BundleError(f"corrupt bundle: {e}") from e
    return names


def find_scene_file(names: list[str], wanted: str | None) -> str:
    if wanted:
        rel = safe_member_name(wanted).as_posix()
        if rel not in names:
            raise BundleError(f"scene_file {wanted!r} is not in the bundle")
        return rel
    cands = [n for n in names if n.lower().endswith(SCENE_SUFFIXES)]
    top = [n for n in cands if "/" not in n]
    pick = top if len(top) == 1 else cands
    xml = [n for n in pick if n.lower().endswith(".xml")]
    if len(pick) == 1:
        return pick[0]
    if len(xml) == 1:
        return xml[0]
    raise BundleError(
        "cannot tell which file is the scene: give scene_file "
        f"(candidates: {', '.join(cands[:10]) or 'none'})"
    )
