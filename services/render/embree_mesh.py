"""Upload an indexed triangle mesh into an ``embreex`` scene with two memcpys.

embreex's ``TriangleMesh`` fills Embree's buffers one element at a time through Python
indexing of the numpy array (``tri_vertices[i, j, 0]`` per float): 1M triangles took
3.7-6 s as a float32/float64 soup and 1.9 s indexed on our 2-core machine, while Embree's
BVH build of the same mesh takes ~0.3 s. Embree's C API has no such cost: this module
calls ``rtcNewGeometry`` / ``rtcSetNewGeometryBuffer`` / ``rtcAttachGeometry`` of the
very ``libembree4`` that embreex loaded (ctypes) on the ``RTCScene`` an
``EmbreeScene`` wraps, and copies each buffer with one ``memmove``.

embreex does not expose its ``RTCScene`` pointer, so it is read from the Cython object,
whose C layout (from embreex's ``rtcore_scene.pxd``) is ``PyObject_HEAD; RTCScene
scene_i; int is_committed; EmbreeDevice device``. The layout is *proven* before any
pointer is used: the public ``is_committed`` must read back a marker we set, the
``device`` slot must hold the EmbreeDevice we passed, and Embree must report that scene's
device as that device's handle. Anything else (another embreex build, another Python)
returns ``None`` and the caller falls back to embreex's own, slow, copy. The scene flags
(robust mode) are embreex's and are not touched.
"""

from __future__ import annotations

import ctypes
import glob
import os
from functools import cache
from typing import Any

import numpy as np

# Embree 4 enums (rtcore_common.h, rtcore_buffer.h, rtcore_geometry.h)
_GEOMETRY_TYPE_TRIANGLE = 0
_BUFFER_TYPE_INDEX = 0
_BUFFER_TYPE_VERTEX = 1
_FORMAT_UINT3 = 0x5003
_FORMAT_FLOAT3 = 0x9003
_PTR = ctypes.sizeof(ctypes.c_void_p)
_MARKER = 0x5A17C0DE


@cache
def _library() -> Any:
    """The libembree4 embreex was linked against (already loaded: dlopen reuses it)."""
    import embreex

    root = os.path.dirname(os.path.dirname(os.path.abspath(embreex.__file__)))
    found = sorted(glob.glob(os.path.join(root, "embreex.libs", "libembree4*.so*")))
    if not found:
        return None
    lib = ctypes.CDLL(found[0])
    vp, u32, sz = ctypes.c_void_p, ctypes.c_uint, ctypes.c_size_t
    for name, res, args in (
        ("rtcGetSceneDevice", vp, [vp]),
        ("rtcReleaseDevice", None, [vp]),
        ("rtcGetDeviceError", ctypes.c_int, [vp]),
        ("rtcNewGeometry", vp, [vp, ctypes.c_int]),
        ("rtcSetNewGeometryBuffer", vp, [vp, ctypes.c_int, u32, ctypes.c_int, sz, sz]),
        ("rtcCommitGeometry", None, [vp]),
        ("rtcAttachGeometry", u32, [vp, vp]),
        ("rtcReleaseGeometry", None, [vp]),
    ):
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = res, args
    return lib


def library() -> Any:
    """The ctypes handle of the libembree4 embreex loaded, or None (for the query
    kernels of :mod:`.embree_query`, which look up their entry points in it)."""
    return _library()


def new_scene() -> tuple[Any, int | None]:
    """A fresh ``embreex`` scene (default flags: robust) and its RTCScene handle, or
    None for the handle if this embreex's object layout is not the one we know."""
    from embreex import rtcore, rtcore_scene

    device = rtcore.EmbreeDevice()
    scene = rtcore_scene.EmbreeScene(device)
    try:
        return scene, _scene_handle(scene, device)
    except (OSError, AttributeError, ValueError):
        return scene, None


def _scene_handle(scene: Any, device: Any) -> int | None:
    lib = _library()
    if lib is None or type(scene).__basicsize__ < 2 * _PTR + 16 + _PTR:
        return None
    if type(device).__basicsize__ < 3 * _PTR:
        return None
    head = 2 * _PTR  # PyObject_HEAD: refcount, type
    saved = scene.is_committed
    scene.is_committed = _MARKER
    try:
        marker = ctypes.c_int.from_address(id(scene) + head + _PTR).value
    finally:
        scene.is_committed = saved
    dev_obj = ctypes.c_void_p.from_address(id(scene) + head + 2 * _PTR).value
    if marker != _MARKER or dev_obj != id(device):
        return None
    handle = ctypes.c_void_p.from_address(id(scene) + head).value
    dev_handle = ctypes.c_void_p.from_address(id(device) + head).value
    if not handle or not dev_handle:
        return None
    got = lib.rtcGetSceneDevice(handle)  # retains the device: release it again
    if got:
        lib.rtcReleaseDevice(got)
    return int(handle) if got == dev_handle else None


def attach_triangles(handle: int, vertices: np.ndarray, indices: np.ndarray) -> int:
    """Add one indexed triangle geometry to the scene ``handle``; returns its geomID.

    vertices: (V, 3) float32 C-contiguous; indices: (F, 3) int32/uint32 C-contiguous, all
    in [0, V). Embree owns copies of both (``rtcSetNewGeometryBuffer``), so the arrays
    may be freed afterwards. Raises RuntimeError if Embree reports an error.
    """
    if vertices.dtype != np.float32 or not vertices.flags.c_contiguous or vertices.ndim != 2:
        raise ValueError("vertices must be (V, 3) C-contiguous float32")
    if indices.dtype not in (np.int32, np.uint32) or not indices.flags.c_contiguous:
        raise ValueError("indices must be (F, 3) C-contiguous int32")
    lib = _library()
    device = lib.rtcGetSceneDevice(handle)
    try:
        geom = lib.rtcNewGeometry(device, _GEOMETRY_TYPE_TRIANGLE)
        if not geom:
            raise RuntimeError(f"rtcNewGeometry failed (error {lib.rtcGetDeviceError(device)})")
        nv, nt = vertices.shape[0], indices.shape[0]
        vb = lib.rtcSetNewGeometryBuffer(geom, _BUFFER_TYPE_VERTEX, 0, _FORMAT_FLOAT3, 12, nv)
        ib = lib.rtcSetNewGeometryBuffer(geom, _BUFFER_TYPE_INDEX, 0, _FORMAT_UINT3, 12, nt)
        if not vb or not ib:
            lib.rtcReleaseGeometry(geom)
            raise RuntimeError(f"Embree buffer allocation failed for {nt} triangles")
        ctypes.memmove(vb, vertices.ctypes.data, vertices.nbytes)
        ctypes.memmove(ib, indices.ctypes.data, indices.nbytes)
        lib.rtcCommitGeometry(geom)
        geom_id = lib.rtcAttachGeometry(handle, geom)
        lib.rtcReleaseGeometry(geom)  # the scene holds its own reference
        err = lib.rtcGetDeviceError(device)
        if err != 0:
            raise RuntimeError(f"Embree error {err} while uploading {nt} triangles")
        return int(geom_id)
    finally:
        lib.rtcReleaseDevice(device)
