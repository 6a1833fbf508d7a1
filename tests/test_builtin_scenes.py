"""The built-in scenes: valid, compiled, closed where it matters, lit as intended.

Geometry checks cast rays with embreex directly (test-only; the renderer goes
through ``accel.py``). Run with ``-s`` to see the measured door and pool fractions.
"""

from __future__ import annotations

import json
import math
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh
from mltfarm.services.render.scene import builtin
from mltfarm.services.render.scene.builtin_geometry import look_at
from mltfarm.services.render.scene.compile import compile_scene
from mltfarm.services.render.scene.compiled import (
    DIELECTRIC,
    DIFFUSE,
    LIGHT_AREA,
    LIGHT_SPOT,
    CompiledScene,
)
from mltfarm.services.render.scene.model import SceneDescription

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
NAMES = list(builtin.SCENES)
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


@cache
def desc(name: str) -> SceneDescription:
    return SceneDescription.model_validate_json((EXAMPLES / f"{name}.json").read_text())


@cache
def compiled(name: str) -> CompiledScene:
    return compile_scene(desc(name), EXAMPLES)


class Tracer:
    """Closest-hit queries on a compiled scene's triangles (float32 at the boundary)."""

    def __init__(self, cs: CompiledScene) -> None:
        self.cs = cs
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(self.scene, cs.vertices.astype(np.float32), cs.indices.astype(np.int32))
        p = cs.vertices[cs.indices]
        ng = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        self.area = 0.5 * np.linalg.norm(ng, axis=1)
        self.ng = ng / np.maximum(2.0 * self.area[:, None], 1e-300)
        self.centroid = p.mean(axis=1)

    def trace(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """o, d: (n, 3). Returns prim (n,) int (-1 = miss) and t (n,) float64."""
        res = self.scene.run(
            np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32), output=1
        )
        return np.asarray(res["primID"]).astype(np.int64), np.asarray(res["tfar"], np.float64)

    def one_sided(self, prim: np.ndarray) -> np.ndarray:
        """(n,) bool: the hit triangle's material is black from behind."""
        m = self.cs.materials
        mat = self.cs.tri_material[prim]
        return ~m.twosided[mat] & (m.kind[mat] != DIELECTRIC)


@cache
def tracer(name: str) -> Tracer:
    return Tracer(compiled(name))


def camera_rays(cs: CompiledScene, nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole rays through an nx x ny grid of pixel centres (Mitsuba's +z forward)."""
    tx = math.tan(cs.fov_x / 2)
    ty = tx * cs.height / cs.width
    u = (np.arange(nx) + 0.5) / nx
    v = (np.arange(ny) + 0.5) / ny
    U, V = np.meshgrid(u, v)
    d_cam = np.stack([(1 - 2 * U) * tx, (1 - 2 * V) * ty, np.ones_like(U)], -1).reshape(-1, 3)
    d = d_cam @ cs.cam_to_world[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.broadcast_to(cs.cam_to_world[:3, 3], d.shape).copy(), d


def uniform_sphere(rng: np.random.Generator, n: int) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def cosine_hemisphere(rng: np.random.Generator, n: np.ndarray) -> np.ndarray:
    """Cosine-weighted directions about unit normals n (k, 3)."""
    k = n.shape[0]
    r1, r2 = rng.random(k), rng.random(k)
    r, phi = np.sqrt(r1), 2 * np.pi * r2
    local = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(1 - r1)], -1)
    a = np.where(np.abs(n[:, :1]) > 0.9, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]])
    t = np.cross(a, n)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    b = np.cross(n, t)
    return local[:, :1] * t + local[:, 1:2] * b + local[:, 2:] * n


def sample_emitters(tr: Tracer, rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    """Area-uniform points on all emissive triangles: (p, triangle ids)."""
    tris = np.nonzero(tr.cs.tri_light >= 0)[0]
    w = tr.area[tris] / tr.area[tris].sum()
    t = rng.choice(tris, size=n, p=w)
    a, b = rng.random(n), rng.random(n)
    flip = a + b > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    p = tr.cs.vertices[tr.cs.indices[t]]
    return p[:, 0] + a[:, None] * (p[:, 1] - p[:, 0]) + b[:, None] * (p[:, 2] - p[:, 0]), t


def points_in_box(rng: np.random.Generator, lo, hi, n: int) -> np.ndarray:  # noqa: ANN001
    return np.asarray(lo) + rng.random((n, 3)) * (np.asarray(hi) - np.asarray(lo))


# --- files and structure -------------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_checked_in_file_equals_generator(name: str) -> None:
    path = EXAMPLES / f"{name}.json"
    text = builtin.scene_to_json(builtin.SCENES[name]())
    assert path.read_text() == text, (
        f"{path} is stale: run python -m mltfarm.services.render.scene.builtin --write examples/"
    )
    assert path.stat().st_size < 2_000_000
    assert json.loads(text)["format"] == "mltfarm-scene"


def test_write_examples_cli(tmp_path: Path) -> None:
    assert builtin.main(["--write", str(tmp_path), "cornell", "door"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cornell.json", "door.json"]
    assert (tmp_path / "door.json").read_text() == (EXAMPLES / "door.json").read_text()
    with pytest.raises(SystemExit):
        builtin.main(["--write", str(tmp_path), "nope"])


def test_look_at_matches_mitsuba_cornell_sensor() -> None:
    # mi.cornell_box()'s sensor to_world, i.e. Transform4f.look_at((0,0,3.9), (0,0,0), (0,1,0))
    expect = np.array([[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 3.9], [0, 0, 0, 1]], float)
    np.testing.assert_allclose(look_at((0, 0, 3.9), (0, 0, 0), (0, 1, 0)), expect, atol=1e-12)
    m = np.array(look_at((1, 2, 3), (4, -1, 0.5), (0, 1, 0)))
    d = np.array([3, -3, -2.5]) / np.linalg.norm([3, -3, -2.5])
    np.testing.assert_allclose(m[:3, 2], d)
    left = np.cross([0, 1, 0], d) / np.linalg.norm(np.cross([0, 1, 0], d))
    np.testing.assert_allclose(m[:3, 0], left)
    np.testing.assert_allclose(m[:3, 1], np.cross(d, left))
    np.testing.assert_allclose(m[:3, 3], [1, 2, 3])


SPEC = {
    # name: (film, light kinds, material kinds, triangle bounds)
    "cornell": ((256, 256), [LIGHT_AREA], {DIFFUSE}, (36, 36)),
    "door": ((360, 200), [LIGHT_AREA], {DIFFUSE}, (100, 2000)),
    "egg": ((200, 200), [LIGHT_SPOT], {DIFFUSE, DIELECTRIC}, (4000, 20000)),
    "pool": ((320, 200), [LIGHT_AREA], {DIFFUSE, DIELECTRIC}, (20000, 60000)),
}


@pytest.mark.parametrize("name", NAMES)
def test_scene_compiles_with_expected_content(name: str) -> None:
    film, light_kinds, mat_kinds, (tmin, tmax) = SPEC[name]
    d, cs = desc(name), compiled(name)
    assert d.name == name
    assert (cs.width, cs.height) == film
    assert cs.lights.kind.tolist() == light_kinds
    assert set(cs.materials.kind.tolist()) == mat_kinds
    assert tmin <= cs.n_triangles <= tmax, cs.n_triangles
    assert not cs.has_environment
    assert np.all(cs.lights.power > 0)
    dielectrics = {k: m for k, m in d.materials.items() if m.type == "dielectric"}
    if name == "egg":
        assert dielectrics["glass"].int_ior == 1.5
        spot = d.lights[0]
        assert spot.type == "spot" and 15.0 <= spot.cutoff_angle <= 20.0
    if name == "pool":
        assert dielectrics["water"].int_ior == 1.33


# --- visibility and orientation --------------------------------------------------------------

MIN_CAMERA_HITS = {"cornell": 0.8, "door": 0.999, "egg": 0.999, "pool": 0.98}


@pytest.mark.parametrize("name", NAMES)
def test_camera_sees_front_faces(name: str) -> None:
    tr = tracer(name)
    o, d = camera_rays(tr.cs, 64, 40)
    prim, _ = tr.trace(o, d)
    hit = prim >= 0
    assert hit.mean() >= MIN_CAMERA_HITS[name], hit.mean()
    ph = prim[hit]
    backfacing = np.einsum("ij,ij->i", d[hit], tr.ng[ph]) > 0
    assert not np.any(backfacing & tr.one_sided(ph)), "camera sees the black back of a surface"
    assert len(np.unique(tr.cs.tri_material[ph])) >= 2


@pytest.mark.parametrize("name", ["cornell", "door", "pool"])
def test_area_lights_face_into_the_scene(name: str) -> None:
    tr = tracer(name)
    tris = np.nonzero(tr.cs.tri_light >= 0)[0]
    o = tr.centroid[tris] + 1e-4 * tr.ng[tris]
    prim, t = tr.trace(o, tr.ng[tris])
    assert np.all(prim >= 0) and np.all(t > 0.5), "emitters must face the scene"
    # ...and the lit surfaces are hit from the front
    hit_n = tr.ng[prim]
    assert np.all(np.einsum("ij,ij->i", hit_n, tr.ng[tris]) < 0)


def test_egg_spot_aims_at_the_egg() -> None:
    tr, d = tracer("egg"), desc("egg")
    m = np.array(d.lights[0].to_world)
    prim, _ = tr.trace(m[None, :3, 3], m[None, :3, 2])
    assert prim[0] >= 0 and tr.cs.materials.names[tr.cs.tri_material[prim[0]]] == "glass"


CLOSED_REGIONS = {
    # name: boxes of free space inside a closed volume (kept clear of furniture)
    "door": [
        ((-2.4, 1.2, 0.1), (2.4, 2.5, 4.9)),  # dark room, above the table and chest
        ((-2.4, 0.1, -4.0), (2.4, 2.5, -0.2)),  # bright room
    ],
    "egg": [((-2.4, 1.0, -2.4), (2.4, 2.9, 2.4))],
    "pool": [((-1.45, -1.15, -2.35), (1.45, -0.1, 2.35))],  # inside the water
}


@pytest.mark.parametrize("name", list(CLOSED_REGIONS))
def test_closed_volumes_do_not_leak(name: str) -> None:
    tr = tracer(name)
    rng = np.random.default_rng(1)
    for lo, hi in CLOSED_REGIONS[name]:
        o = points_in_box(rng, lo, hi, 20000)
        d = uniform_sphere(rng, 20000)
        prim, _ = tr.trace(o, d)
        assert np.all(prim >= 0), f"{(prim < 0).sum()} rays escaped from {lo}..{hi}"
        back = np.einsum("ij,ij->i", d, tr.ng[prim]) > 0
        assert not np.any(back & tr.one_sided(prim)), "a one-sided surface faces outward"


def test_egg_mesh_is_closed_and_outward() -> None:
    shape = next(s for s in desc("egg").shapes if s.type == "mesh")
    v, f, n = (
        np.array(a, dtype=np.float64) for a in (shape.vertices, shape.indices, shape.normals)
    )
    f = f.astype(np.int64)
    edges = np.sort(np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2), "egg mesh is not watertight"
    p = v[f]
    volume = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6
    assert volume > 0, "egg triangles wind inward"
    fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    assert np.all(np.einsum("ijk,ik->ij", n[f], fn) > 0.9), "vertex normals disagree with faces"
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)


def test_pool_water_surface_points_up() -> None:
    d, tr = desc("pool"), tracer("pool")
    water = np.nonzero(np.array(tr.cs.materials.names)[tr.cs.tri_material] == "water")[0]
    assert 20000 <= len(water) <= 60000
    assert np.all(tr.ng[water, 1] > 0.8)  # slopes below ~37 degrees
    n = np.array(next(s for s in d.shapes if s.type == "mesh").normals)
    assert np.all(n[:, 1] > 0.8)
    heights = tr.cs.vertices[tr.cs.indices[water], 1]
    assert 0.02 < heights.max() < 0.15 and -0.15 < heights.min() < -0.02
    # the water's edges lie on the pool walls, closing the water volume
    sx, sz = builtin.POOL_SIZE[0] / 2, builtin.POOL_SIZE[1] / 2
    v = tr.cs.vertices[np.unique(tr.cs.indices[water])]
    assert np.allclose(np.abs(v[:, 0]).max(), sx) and np.allclose(np.abs(v[:, 2]).max(), sz)


# --- light transport figures ---------------------------------------------------------------


def door_gap_fraction(n: int, bounces: int, seed: int = 7) -> tuple[float, float]:
    """Fraction of the lamp's power that leaves the bright room through the door gap.

    Cosine-weighted emission from the lamp; a ray has left when it first hits something
    on the dark side (z > 0) other than the door. Returns (direct, with interreflection):
    the latter follows diffuse bounces inside the bright room, continuing with the
    luminance albedo as probability (Russian roulette, unbiased for the power fraction).
    """
    tr = tracer("door")
    cs = tr.cs
    rng = np.random.default_rng(seed)
    door_mat = cs.materials.names.index("door")
    albedo = cs.materials.reflectance @ LUMINANCE
    o, t = sample_emitters(tr, rng, n)
    n_ = tr.ng[t]
    d = cosine_hemisphere(rng, n_)
    o = o + 1e-5 * n_
    alive = np.ones(n, bool)
    escaped = np.zeros(n, bool)
    direct = 0.0
    for bounce in range(bounces + 1):
        idx = np.nonzero(alive)[0]
        if idx.size == 0:
            break
        prim, tt = tr.trace(o[idx], d[idx])
        assert np.all(prim >= 0), "a lamp ray left the scene"
        p = o[idx] + tt[:, None] * d[idx]
        out = (p[:, 2] > 1e-6) & (cs.tri_material[prim] != door_mat)
        escaped[idx[out]] = True
        if bounce == 0:
            direct = out.mean()
        ng = tr.ng[prim]
        front = np.einsum("ij,ij->i", d[idx], ng) < 0
        survive = ~out & front & (rng.random(idx.size) < albedo[cs.tri_material[prim]])
        alive[idx] = False
        s = idx[survive]
        alive[s] = True
        o[s] = p[survive] + 1e-5 * ng[survive]
        d[s] = cosine_hemisphere(rng, ng[survive])
    return float(direct), float(escaped.mean())


def test_door_light_passes_only_through_the_gap() -> None:
    direct, total = door_gap_fraction(400_000, bounces=30)
    msg = f"{direct:.3%} of the lamp's power leaves directly, {total:.3%} with interreflection"
    print(f"\ndoor gap: {msg}")
    assert 0.0002 <= direct <= 0.005
    assert direct < total < 0.02


def test_door_lamp_is_not_directly_visible() -> None:
    tr = tracer("door")
    o, d = camera_rays(tr.cs, tr.cs.width, tr.cs.height)
    prim, _ = tr.trace(o, d)
    assert np.all(prim >= 0)
    assert not np.any(tr.cs.tri_light[prim] >= 0)
    # every camera ray ends in the dark room
    p = o + _[:, None] * d
    assert np.all(p[:, 2] > -1e-3)


def light_solid_angle(tr: Tracer, p: np.ndarray, k: int = 200_000) -> float:
    """Solid angle of the area lights seen from point p (ignoring occluders/refraction)."""
    rng = np.random.default_rng(3)
    q, t = sample_emitters(tr, rng, k)
    area = tr.area[tr.cs.tri_light >= 0].sum()
    w = q - p
    r2 = np.einsum("ij,ij->i", w, w)
    cos_l = np.clip(-np.einsum("ij,ij->i", w, tr.ng[t]) / np.sqrt(r2), 0, None)
    return float(area * np.mean(cos_l / r2))


def test_pool_light_covers_about_one_percent_of_the_hemisphere() -> None:
    tr = tracer("pool")
    bottom = -builtin.POOL_DEPTH
    centre = light_solid_angle(tr, np.array([0.0, bottom, 0.0])) / (2 * np.pi)
    sx, sz = builtin.POOL_SIZE[0] / 2, builtin.POOL_SIZE[1] / 2
    corner = light_solid_angle(tr, np.array([sx - 0.1, bottom, sz - 0.1])) / (2 * np.pi)
    msg = f"{centre:.2%} of the hemisphere above the bottom's centre, {corner:.2%} near a corner"
    print(f"\npool light: {msg}")
    assert 0.003 <= centre <= 0.03
    assert 0.001 <= corner <= centre
