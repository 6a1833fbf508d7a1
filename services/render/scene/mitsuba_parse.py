"""Low-level reading of Mitsuba 3 XML for :mod:`.mitsuba_xml`.

* :func:`parse_file`: a line-numbered element tree (``xml.parsers.expat``; DOCTYPE
  and entity declarations are refused).
* :func:`substitute`: ``<default name= value=>`` plus caller parameters, replacing
  ``$name`` in attribute values.
* :class:`Props`: the typed, named properties of one plugin element, checked against
  the parameters the plugin supports.
* :func:`parse_transform`: ``<transform>`` ops composed as Mitsuba does (each op
  pre-multiplies: ``M = op @ M``).

Every error is a :class:`~.compile.SceneError` that starts ``file.xml:LINE: <element>``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar
from xml.parsers import expat

import numpy as np
from pydantic import BaseModel, ValidationError

from .compile import SceneError

PROPERTY_TAGS = ("float", "integer", "boolean", "string", "rgb", "point", "vector", "transform")
UNSUPPORTED_PROPERTY_TAGS = {"spectrum": "spectra", "texture": "textures"}
TRANSFORM_OPS = ("translate", "rotate", "scale", "matrix", "lookat")
_NUMBER_SPLIT = re.compile(r"[\s,]+")
_PARAM = re.compile(r"\$([A-Za-z_][A-Za-z0-9_]*)")
_M = TypeVar("_M", bound=BaseModel)
Triple = tuple[float, float, float]  # outside Props, whose method float() shadows the type


@dataclass(eq=False)
class Node:
    """One XML element with the line it starts on."""

    tag: str
    attrib: dict[str, str]
    line: int
    children: list[Node] = field(default_factory=list)

    def describe(self) -> str:
        for key in ("type", "name"):
            if key in self.attrib:
                return f'<{self.tag} {key}="{self.attrib[key]}">'
        return f"<{self.tag}>"


class Context:
    """Names the file in messages and collects warnings."""

    def __init__(self, path: Path) -> None:
        self.filename = path.name
        self.warnings: list[str] = []

    def where(self, node: Node) -> str:
        return f"{self.filename}:{node.line}: {node.describe()}"

    def error(self, node: Node, message: str) -> SceneError:
        return SceneError(f"{self.where(node)} {message}")

    def warn(self, node: Node, message: str) -> None:
        self.warnings.append(f"{self.where(node)} {message}")


def validation_lines(err: ValidationError) -> list[str]:
    """One readable line per pydantic error: ``loc: message``."""
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(root)"
        lines.append(f"{loc}: {e['msg']}")
    return lines


def build(ctx: Context, node: Node, cls: type[_M], **kwargs: object) -> _M:
    """Construct a model object, turning validation errors into located SceneErrors."""
    try:
        return cls(**kwargs)
    except ValidationError as e:
        raise ctx.error(node, "has invalid values: " + "; ".join(validation_lines(e))) from None


def parse_file(path: Path, ctx: Context) -> Node:
    """Parse ``path`` into a :class:`Node` tree, refusing DTDs and stray text."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise SceneError(f"{path}: cannot read the scene file: {e.strerror or e}") from e
    parser = expat.ParserCreate()
    roots: list[Node] = []
    stack: list[Node] = []

    def start(tag: str, attrs: dict[str, str]) -> None:
        node = Node(tag, dict(attrs), parser.CurrentLineNumber)
        (stack[-1].children if stack else roots).append(node)
        stack.append(node)

    def end(tag: str) -> None:
        stack.pop()

    def text(data: str) -> None:
        if data.strip() and stack:
            where = f"{ctx.filename}:{parser.CurrentLineNumber}: {stack[-1].describe()}"
            raise SceneError(f"{where} contains unexpected text {data.strip()[:40]!r}")

    def doctype(*_: object) -> None:
        raise SceneError(
            f"{ctx.filename}:{parser.CurrentLineNumber}: <!DOCTYPE> and entity declarations"
            " are not supported"
        )

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    parser.CharacterDataHandler = text
    parser.StartDoctypeDeclHandler = doctype
    parser.EntityDeclHandler = doctype
    try:
        parser.Parse(data, True)
    except expat.ExpatError as e:
        raise SceneError(
            f"{ctx.filename}:{e.lineno}: malformed XML: {expat.ErrorString(e.code)}"
        ) from e
    return roots[0]


def walk(node: Node) -> Iterable[Node]:
    """All elements below and including ``node`` (iterative: nesting depth is unbounded)."""
    todo = [node]
    while todo:
        n = todo.pop()
        yield n
        todo.extend(reversed(n.children))


def substitute(root: Node, ctx: Context, params: dict[str, str] | None) -> None:
    """Apply ``<default>`` values and caller ``params`` to ``$name`` in attributes."""
    values: dict[str, str] = {}
    defaults = [c for c in root.children if c.tag == "default"]
    for node in defaults:
        check_attributes(ctx, node, required=("name", "value"))
        name = node.attrib["name"]
        if name in values:
            raise ctx.error(node, f"defines parameter '{name}' twice")
        values[name] = node.attrib["value"]
    values.update(params or {})
    for node in walk(root):
        if node.tag == "default":
            continue
        for key, value in node.attrib.items():
            if "$" not in value:
                continue

            def repl(m: re.Match[str], node: Node = node) -> str:
                if m.group(1) not in values:
                    raise ctx.error(
                        node,
                        f"uses undefined parameter ${m.group(1)} (declare it with"
                        f' <default name="{m.group(1)}" value="..."/> or pass it)',
                    )
                return values[m.group(1)]

            node.attrib[key] = _PARAM.sub(repl, value)


def check_attributes(
    ctx: Context, node: Node, required: Iterable[str] = (), optional: Iterable[str] = ()
) -> None:
    required = tuple(required)
    allowed = set(required) | set(optional)
    for key in node.attrib:
        if key not in allowed:
            raise ctx.error(
                node,
                f'has unsupported attribute "{key}" (supported: {", ".join(sorted(allowed))})',
            )
    for key in required:
        if key not in node.attrib:
            raise ctx.error(node, f'is missing the required attribute "{key}"')


def numbers(ctx: Context, node: Node, attr: str, counts: tuple[int, ...]) -> list[float]:
    """The finite numbers of attribute ``attr`` (comma or space separated)."""
    text = node.attrib[attr]
    parts = [p for p in _NUMBER_SPLIT.split(text.strip()) if p]
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise ctx.error(node, f'has an invalid number in {attr}="{text}"') from None
    if len(vals) not in counts:
        want = " or ".join(str(c) for c in counts)
        raise ctx.error(node, f'needs {want} numbers in {attr}="{text}", got {len(vals)}')
    if not all(math.isfinite(v) for v in vals):
        raise ctx.error(node, f'has a non-finite number in {attr}="{text}"')
    return vals


def _xyz(ctx: Context, node: Node, default: float | None) -> np.ndarray:
    """``value="x, y, z"`` (or one value for all three) or x/y/z attributes."""
    if "value" in node.attrib:
        if any(k in node.attrib for k in "xyz"):
            raise ctx.error(node, 'cannot combine "value" with x/y/z attributes')
        v = numbers(ctx, node, "value", (1, 3))
        return np.array(v * 3 if len(v) == 1 else v, dtype=np.float64)
    out = []
    for k in "xyz":
        if k in node.attrib:
            out.append(numbers(ctx, node, k, (1,))[0])
        elif default is None:
            raise ctx.error(node, f'is missing the required attribute "{k}"')
        else:
            out.append(default)
    return np.array(out, dtype=np.float64)


def look_at(origin: np.ndarray, target: np.ndarray, up: np.ndarray | None) -> np.ndarray | None:
    """Mitsuba's ``Transform4f::look_at`` (columns: left, up, dir, origin); None if degenerate."""
    d = target - origin
    if np.linalg.norm(d) == 0:
        return None
    d = d / np.linalg.norm(d)
    if up is None:  # Mitsuba: up = coordinate_system(dir).first (Duff et al. 2017)
        sign = 1.0 if d[2] >= 0 else -1.0  # dr::sign(-0.0) == +1
        a = -1.0 / (sign + d[2])
        b = d[0] * d[1] * a
        up = np.array([1.0 + sign * d[0] * d[0] * a, sign * b, -sign * d[0]])
    left = np.cross(up, d)
    if np.linalg.norm(left) < 1e-12:
        return None
    left /= np.linalg.norm(left)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, np.cross(d, left), d, origin
    return m


def rotation(axis: np.ndarray, degrees: float) -> np.ndarray:
    """drjit's ``rotate``: ``c I + s [a]x + (1-c) a a^T``; the axis is NOT normalized."""
    t = math.radians(degrees)
    c, s = math.cos(t), math.sin(t)
    x, y, z = axis
    cross = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]], dtype=np.float64)
    m = np.eye(4)
    m[:3, :3] = c * np.eye(3) + s * cross + (1 - c) * np.outer(axis, axis)
    return m


def _transform_op(ctx: Context, op: Node) -> np.ndarray:
    m = np.eye(4)
    if op.tag in ("translate", "scale"):
        check_attributes(ctx, op, optional=("x", "y", "z", "value"))
        v = _xyz(ctx, op, 0.0 if op.tag == "translate" else 1.0)
        if op.tag == "translate":
            m[:3, 3] = v
        else:
            m[:3, :3] = np.diag(v)
        return m
    if op.tag == "rotate":
        check_attributes(ctx, op, required=("angle",), optional=("x", "y", "z", "value"))
        axis = _xyz(ctx, op, 0.0)
        norm = float(np.linalg.norm(axis))
        if norm == 0:
            raise ctx.error(op, "needs a non-zero rotation axis (x, y, z)")
        if abs(norm - 1.0) > 1e-3:
            raise ctx.error(
                op,
                f"has an axis of length {norm:.6g}: Mitsuba 3 does not normalize rotation"
                " axes (the result would not be a rotation); give a unit axis",
            )
        return rotation(axis, numbers(ctx, op, "angle", (1,))[0])
    if op.tag == "matrix":
        check_attributes(ctx, op, required=("value",))
        vals = numbers(ctx, op, "value", (16, 9))
        if len(vals) == 16:
            return np.array(vals, dtype=np.float64).reshape(4, 4)
        m[:3, :3] = np.array(vals).reshape(3, 3)
        return m
    if op.tag == "lookat":
        check_attributes(ctx, op, required=("origin", "target"), optional=("up",))
        o, t = (np.array(numbers(ctx, op, k, (3,))) for k in ("origin", "target"))
        up = np.array(numbers(ctx, op, "up", (3,))) if "up" in op.attrib else None
        la = look_at(o, t, up)
        if la is None:
            raise ctx.error(op, "is degenerate (origin == target, or up parallel to the view)")
        return la
    raise ctx.error(
        op, f"is not supported inside <transform> (supported: {', '.join(TRANSFORM_OPS)})"
    )


def parse_transform(ctx: Context, node: Node) -> np.ndarray:
    """Compose the ops of a ``<transform>`` in document order: ``M = op @ M``."""
    m = np.eye(4)
    for op in node.children:
        m = _transform_op(ctx, op) @ m
    if not np.all(np.isfinite(m)):
        raise ctx.error(node, "is not finite")
    if np.any(m[3] != (0.0, 0.0, 0.0, 1.0)):
        raise ctx.error(node, "is projective (bottom row not 0 0 0 1), which is not supported")
    return m


class Props:
    """The named properties and nested elements of one plugin element.

    ``params`` are the property names the plugin supports (None: any, ignored),
    ``nested`` the tags of nested elements it accepts. Anything else is an error.
    """

    def __init__(
        self,
        ctx: Context,
        node: Node,
        params: Iterable[str] | None,
        nested: Iterable[str] = (),
    ) -> None:
        self.ctx, self.node = ctx, node
        self.values: dict[str, Node] = {}
        self.nested: list[Node] = []
        check_attributes(ctx, node, optional=("type", "id", "name"))
        names = None if params is None else sorted(params)
        nested = tuple(nested)
        for child in node.children:
            if child.tag in UNSUPPORTED_PROPERTY_TAGS:
                what = UNSUPPORTED_PROPERTY_TAGS[child.tag]
                raise ctx.error(
                    child,
                    f"is not supported: mltfarm has no {what}; give a constant <rgb> or <float>",
                )
            if child.tag in PROPERTY_TAGS:
                if "name" not in child.attrib:
                    raise ctx.error(child, 'is missing the required attribute "name"')
                name = child.attrib["name"]
                if names is not None and name not in names:
                    supported = ", ".join(names) or "none"
                    raise ctx.error(
                        child,
                        f"is not a supported parameter of {node.describe()} (line {node.line};"
                        f" supported parameters: {supported})",
                    )
                if name in self.values:
                    raise ctx.error(child, f"sets parameter '{name}' a second time")
                self.values[name] = child
            elif child.tag in nested:
                self.nested.append(child)
            else:
                inside = ", ".join(f"<{t}>" for t in (*PROPERTY_TAGS, *nested))
                raise ctx.error(
                    child,
                    f"is not supported inside {node.describe()} (line {node.line};"
                    f" supported: {inside})",
                )

    def has(self, name: str) -> bool:
        return name in self.values

    def _get(self, name: str, tags: tuple[str, ...]) -> Node | None:
        node = self.values.get(name)
        if node is not None and node.tag not in tags:
            want = " or ".join(f"<{t}>" for t in tags)
            raise self.ctx.error(node, f"has the wrong type: '{name}' must be {want}")
        return node

    def _value(self, node: Node) -> str:
        check_attributes(self.ctx, node, required=("name", "value"))
        return node.attrib["value"]

    def float(self, name: str, default: float) -> float:
        node = self._get(name, ("float", "integer"))
        if node is None:
            return default
        self._value(node)
        return numbers(self.ctx, node, "value", (1,))[0]

    def int(self, name: str, default: int | None) -> int | None:
        node = self._get(name, ("integer",))
        if node is None:
            return default
        try:
            return int(self._value(node))
        except ValueError:
            value = node.attrib["value"]
            raise self.ctx.error(node, f'has an invalid integer value="{value}"') from None

    def bool(self, name: str, default: bool) -> bool:
        node = self._get(name, ("boolean",))
        if node is None:
            return default
        v = self._value(node).strip().lower()
        if v not in ("true", "false"):
            raise self.ctx.error(node, f'must have value "true" or "false", got "{v}"')
        return v == "true"

    def string(self, name: str, default: str) -> str:
        node = self._get(name, ("string",))
        return default if node is None else self._value(node)

    def rgb(self, name: str, default: Triple) -> Triple:
        node = self._get(name, ("rgb", "float", "integer"))
        if node is None:
            return default
        self._value(node)
        v = numbers(self.ctx, node, "value", (1, 3) if node.tag == "rgb" else (1,))
        return (v[0], v[0], v[0]) if len(v) == 1 else (v[0], v[1], v[2])

    def vec3(self, name: str, default: Triple) -> Triple:
        node = self._get(name, ("point", "vector"))
        if node is None:
            return default
        check_attributes(self.ctx, node, required=("name",), optional=("value", "x", "y", "z"))
        x, y, z = _xyz(self.ctx, node, None)
        return (float(x), float(y), float(z))

    def transform(self, name: str) -> np.ndarray | None:
        node = self._get(name, ("transform",))
        if node is None:
            return None
        check_attributes(self.ctx, node, required=("name",))
        return parse_transform(self.ctx, node)

    def ignore(self, name: str, why: str) -> None:
        """Accept a parameter that has no effect here, with a warning if present."""
        if name in self.values:
            self.ctx.warn(self.values[name], f"is ignored: {why}")

    def where(self, name: str) -> Node:
        return self.values.get(name, self.node)
