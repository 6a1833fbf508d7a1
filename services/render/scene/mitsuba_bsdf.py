"""Mitsuba 3 ``<bsdf>`` elements to model materials (part of :mod:`.mitsuba_xml`).

Supported: ``diffuse``, ``twosided`` (wrapping one BSDF without transmission),
``conductor``/``roughconductor`` with ``material="none"`` (a perfect mirror, the
Mitsuba 3 default) or explicit ``eta``/``k``, isotropic ``roughconductor`` (ggx or
beckmann), ``dielectric`` with float or named IORs. Defaults are Mitsuba 3's.
"""

from __future__ import annotations

from .mitsuba_parse import Context, Node, Props, build, check_attributes
from .model import Conductor, Dielectric, Diffuse, Material, RoughConductor

BSDF_TYPES = ("diffuse", "twosided", "conductor", "roughconductor", "dielectric")

# Mitsuba 3's named indices of refraction (src/core/ior.h), checked against 3.9.1.
IOR_TABLE = {
    "vacuum": 1.0, "helium": 1.000036, "hydrogen": 1.000132, "air": 1.000277,
    "carbon dioxide": 1.00045, "water": 1.333, "acetone": 1.36, "ethanol": 1.361,
    "carbon tetrachloride": 1.461, "glycerol": 1.4729, "benzene": 1.501,
    "silicone oil": 1.52045, "bromine": 1.661, "water ice": 1.31, "fused quartz": 1.458,
    "pyrex": 1.47, "acrylic glass": 1.49, "polypropylene": 1.49, "bk7": 1.5046,
    "sodium chloride": 1.544, "amber": 1.55, "pet": 1.575, "diamond": 2.419,
}  # fmt: skip

_CONDUCTOR_PARAMS = ("material", "eta", "k", "specular_reflectance")
_ROUGH_PARAMS = (*_CONDUCTOR_PARAMS, "distribution", "alpha", "alpha_u", "alpha_v",
                 "sample_visible")  # fmt: skip
_DIELECTRIC_PARAMS = ("int_ior", "ext_ior", "specular_reflectance", "specular_transmittance")
_ONE = (1.0, 1.0, 1.0)


class Bsdfs:
    """The scene's materials: top-level BSDFs by id (built on first use, so
    references may point forward) plus those nested in shapes."""

    def __init__(self, ctx: Context) -> None:
        self.ctx = ctx
        self.nodes: dict[str, Node] = {}  # top-level id -> element
        self.materials: dict[str, Material] = {}
        self._building: set[str] = set()

    def register(self, node: Node) -> None:
        bid = node.attrib.get("id")
        if bid is None:
            self.ctx.warn(node, "has no id, so no shape can use it; it is ignored")
            return
        if bid in self.nodes:
            first = self.nodes[bid].line
            raise self.ctx.error(node, f"reuses id '{bid}' (first defined on line {first})")
        self.nodes[bid] = node

    def build_all(self) -> None:
        for bid, node in self.nodes.items():
            self.by_id(bid, node)

    def taken(self, name: str) -> bool:
        return name in self.materials or name in self.nodes

    def by_id(self, bid: str, ref: Node) -> Material:
        if bid in self.materials:
            return self.materials[bid]
        if bid not in self.nodes:
            known = ", ".join(sorted(self.nodes)) or "none"
            raise self.ctx.error(ref, f"refers to unknown bsdf id '{bid}' (known: {known})")
        if bid in self._building:
            raise self.ctx.error(ref, f"refers to bsdf '{bid}' recursively")
        self._building.add(bid)
        self.materials[bid] = self.parse(self.nodes[bid])
        self._building.discard(bid)
        return self.materials[bid]

    def ref(self, node: Node) -> Material:
        check_attributes(self.ctx, node, required=("id",), optional=("name",))
        return self.by_id(node.attrib["id"], node)

    def parse(self, node: Node) -> Material:
        """The material of a ``<bsdf>`` element."""
        kind = node.attrib.get("type")
        ctx = self.ctx
        if kind == "twosided":
            return self._twosided(node)
        if kind == "diffuse":
            props = Props(ctx, node, ("reflectance",))
            return build(ctx, node, Diffuse, reflectance=props.rgb("reflectance", (0.5,) * 3))
        if kind in ("conductor", "roughconductor"):
            return self._conductor(node, rough=kind == "roughconductor")
        if kind == "dielectric":
            props = Props(ctx, node, _DIELECTRIC_PARAMS)
            return build(
                ctx,
                node,
                Dielectric,
                int_ior=self._ior(props, "int_ior", "bk7"),
                ext_ior=self._ior(props, "ext_ior", "air"),
                specular_reflectance=props.rgb("specular_reflectance", _ONE),
                specular_transmittance=props.rgb("specular_transmittance", _ONE),
            )
        raise ctx.error(node, f"is not supported (supported bsdf types: {', '.join(BSDF_TYPES)})")

    def _twosided(self, node: Node) -> Material:
        props = Props(self.ctx, node, (), nested=("bsdf", "ref"))
        if len(props.nested) != 1:
            raise self.ctx.error(
                node,
                "must wrap exactly one <bsdf> or <ref> (different front and back BSDFs"
                " are not supported)",
            )
        inner = props.nested[0]
        mat = self.ref(inner) if inner.tag == "ref" else self.parse(inner)
        if isinstance(mat, Dielectric):
            raise self.ctx.error(
                node,
                "cannot wrap a dielectric (Mitsuba only allows BSDFs without transmission"
                " inside twosided)",
            )
        if mat.twosided:
            raise self.ctx.error(node, "wraps a BSDF that is already two-sided")
        return mat.model_copy(update={"twosided": True})

    def _ior(self, props: Props, name: str, default: str) -> float:
        node = props.values.get(name)
        if node is None or node.tag != "string":
            return props.float(name, IOR_TABLE[default])
        value = props.string(name, default)
        key = value.strip().lower()
        if key in IOR_TABLE:
            return IOR_TABLE[key]
        try:
            return float(key)
        except ValueError:
            known = ", ".join(IOR_TABLE)
            raise self.ctx.error(
                node, f'names an unknown IOR "{value}" (known: {known}; or give a <float>)'
            ) from None

    def _conductor(self, node: Node, rough: bool) -> Material:
        ctx = self.ctx
        props = Props(ctx, node, _ROUGH_PARAMS if rough else _CONDUCTOR_PARAMS)
        material = props.string("material", "none")
        if material != "none":
            raise ctx.error(
                props.where("material"),
                f'sets material "{material}", which is not supported (supported:'
                ' material="none", a perfect mirror, or explicit <rgb name="eta"> and'
                ' <rgb name="k">)',
            )
        eta = k = None
        if props.has("eta") or props.has("k"):  # Mitsuba's defaults: eta 0, k 1
            eta, k = props.rgb("eta", (0.0, 0.0, 0.0)), props.rgb("k", _ONE)
        spec = props.rgb("specular_reflectance", _ONE)
        if not rough:
            return build(ctx, node, Conductor, eta=eta, k=k, specular_reflectance=spec)
        dist = props.string("distribution", "beckmann")
        if dist not in ("ggx", "beckmann"):
            raise ctx.error(
                props.where("distribution"),
                f'sets distribution "{dist}", which is not supported (supported: ggx, beckmann)',
            )
        props.bool("sample_visible", True)  # a sampling strategy: no effect on the image
        alpha = props.float("alpha", 0.1)
        if props.has("alpha_u") or props.has("alpha_v"):
            if props.has("alpha"):
                raise ctx.error(node, "cannot combine alpha with alpha_u/alpha_v")
            au, av = props.float("alpha_u", 0.1), props.float("alpha_v", 0.1)
            if au != av:
                raise ctx.error(
                    node,
                    f"is anisotropic (alpha_u={au} != alpha_v={av}), which is not supported"
                    " (give one 'alpha')",
                )
            alpha = au
        return build(
            ctx, node, RoughConductor, distribution=dist, alpha=alpha, eta=eta, k=k,
            specular_reflectance=spec,
        )  # fmt: skip
