"""Embree ray queries from kernels: ``rtcIntersectK`` / ``rtcOccludedK`` ray packets.

embreex's ``scene.run`` traces one ``rtcIntersect1`` per ray behind a Cython loop and
allocates its six output arrays per call. This module calls the packet entry points of
the very ``libembree4`` embreex loaded, on the ``RTCScene`` embreex built (the handle
:mod:`.embree_mesh` proves), from a numba kernel: one call per K rays, K the widest
packet of 8 where Embree runs it natively (AVX and later), else 4: one width for every
farm machine, whatever its widest (16 with AVX-512 was measured no faster than 8).
Embree's packet traversal reports the same closest hit and barycentrics as its single
ray traversal (the same watertight triangle test per ray); measured on cornell and door
it is 8-20% faster per ray. The kernel calls the function by address (an intrinsic
builds the indirect call), so nothing machine specific is cached.

A packet is Embree's ``RTCRayHitK`` (rtcore_ray.h): structure-of-arrays, field f of lane
j at float32 index ``f * K + j``; the fields are the :data:`RAY_FIELDS` offsets. Integer
fields are written through a uint32 view of the same buffer.
"""

from __future__ import annotations

import ctypes
from typing import Any

import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from . import embree_mesh
from .jit import kernel, lane

# RTCRayHitK field offsets (units of K float32): RTCRayK, then RTCHitK
ORG_X, ORG_Y, ORG_Z, TNEAR, DIR_X, DIR_Y, DIR_Z, TIME, TFAR, MASK, ID, FLAGS = range(12)
U, V, PRIM_ID, GEOM_ID, INST_ID = 15, 16, 17, 18, 19
FIELDS = 24  # buffer slots per lane: the 21 Embree 4.4 uses (instPrimID), rounded up
INVALID = np.uint32(0xFFFFFFFF)
NO_HIT_TFAR = np.float32(1e37)  # embreex's tfar for rays without a tmax
ALIGN = 64
# rtcore_device.h: RTC_DEVICE_PROPERTY_NATIVE_RAY{4,8,16}_SUPPORTED
_NATIVE = ((8, 33), (4, 32))


@intrinsic
def _packet_call(typingctx: Any, fn: Any, valid: Any, scene: Any, rays: Any) -> Any:
    """``fn(valid.data, scene, rays.data, NULL)`` for the address fn of an Embree packet
    query (``void rtcIntersectK(const int*, RTCScene, RTCRayHitK*, args*)``)."""
    sig = types.void(fn, valid, scene, rays)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        i8p = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.VoidType(), [i8p, i8p, i8p, i8p])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        vd = context.make_array(signature.args[1])(context, builder, args[1]).data
        rd = context.make_array(signature.args[3])(context, builder, args[3]).data
        builder.call(f, [builder.bitcast(vd, i8p), builder.inttoptr(args[2], i8p),
                         builder.bitcast(rd, i8p), ir.Constant(i8p, None)])  # fmt: skip
        return context.get_dummy_value()

    return sig, codegen


@lane
def _load_packet(K, b, m, valid, f, w, o, d, tfar, has_tfar):
    """Lanes j < m of the packet get rays b + j; the rest are masked off (valid 0) and
    hold a copy of ray b, so that Embree never sees garbage."""
    for j in range(K):
        valid[j] = -1 if j < m else 0
        r = b + j if j < m else b
        f[ORG_X * K + j], f[ORG_Y * K + j], f[ORG_Z * K + j] = o[r, 0], o[r, 1], o[r, 2]
        f[DIR_X * K + j], f[DIR_Y * K + j], f[DIR_Z * K + j] = d[r, 0], d[r, 1], d[r, 2]
        f[TNEAR * K + j], f[TIME * K + j] = 0.0, 0.0
        f[TFAR * K + j] = tfar[r] if has_tfar else NO_HIT_TFAR
        w[MASK * K + j], w[ID * K + j], w[FLAGS * K + j] = INVALID, 0, 0
        w[PRIM_ID * K + j], w[GEOM_ID * K + j], w[INST_ID * K + j] = INVALID, INVALID, INVALID


@kernel
def intersect_packets(fn, scene, K, valid, f, w, o, d, tfar, has_tfar, prim, u, v):
    """Closest hits of rays (o, d) (n, 3) float32, tfar (n,) float32 if has_tfar: prim
    (n,) int32 triangle id or -1, u, v (n,) float32 Embree barycentrics."""
    n = o.shape[0]
    for b in range(0, n, K):
        m = min(K, n - b)
        _load_packet(K, b, m, valid, f, w, o, d, tfar, has_tfar)
        _packet_call(fn, valid, scene, w)  # type: ignore[call-arg]
        for j in range(m):
            p = w[PRIM_ID * K + j]
            prim[b + j] = -1 if p == INVALID else np.int32(p)
            u[b + j], v[b + j] = f[U * K + j], f[V * K + j]


@kernel
def occluded_packets(fn, scene, K, valid, f, w, o, d, tfar, visible):
    """visible (n,) bool: nothing blocks o + t d for t in (0, tfar) (Embree sets an
    occluded ray's tfar to -inf)."""
    n = o.shape[0]
    for b in range(0, n, K):
        m = min(K, n - b)
        _load_packet(K, b, m, valid, f, w, o, d, tfar, True)
        _packet_call(fn, valid, scene, w)  # type: ignore[call-arg]
        for j in range(m):
            visible[b + j] = not (f[TFAR * K + j] < 0.0)


def _aligned(n: int, dtype: Any) -> np.ndarray:
    """A zeroed (n,) array whose data is ALIGN-byte aligned (Embree's packets need K*4)."""
    size = n * np.dtype(dtype).itemsize
    raw = np.zeros(size + ALIGN, np.uint8)
    off = (-raw.ctypes.data) % ALIGN
    return raw[off : off + size].view(dtype)


class Packets:
    """Packet queries on one committed RTCScene ``handle`` (see the module docstring).

    o, d: (n, 3) float32 C-contiguous; outputs are preallocated by the caller. One
    query at a time (the packet buffer is shared), as a worker process runs them."""

    def __init__(self, handle: int, width: int, intersect: int, occluded: int) -> None:
        self.handle, self.width = np.uint64(handle), width
        self._fi, self._fo = np.uint64(intersect), np.uint64(occluded)
        self._f = _aligned(FIELDS * width, np.float32)
        self._w = self._f.view(np.uint32)
        self._valid = _aligned(width, np.int32)
        self._no_tfar = np.zeros(1, np.float32)

    def intersect(self, o: np.ndarray, d: np.ndarray, tfar: np.ndarray | None,
                  prim: np.ndarray, u: np.ndarray, v: np.ndarray) -> None:  # fmt: skip
        t = self._no_tfar if tfar is None else tfar
        intersect_packets(self._fi, self.handle, self.width, self._valid, self._f, self._w,
                          o, d, t, tfar is not None, prim, u, v)  # fmt: skip

    def occluded(self, o: np.ndarray, d: np.ndarray, tfar: np.ndarray, visible: np.ndarray
                 ) -> None:  # fmt: skip
        occluded_packets(self._fo, self.handle, self.width, self._valid, self._f, self._w,
                         o, d, tfar, visible)  # fmt: skip


def packets(handle: int | None) -> Packets | None:
    """Packet queries on the committed scene ``handle``, or None (no proven handle, or
    an Embree without packet support): the caller then uses embreex's ``run``."""
    lib = embree_mesh.library()
    if handle is None or lib is None:
        return None
    try:
        get = lib.rtcGetDeviceProperty
        get.restype, get.argtypes = ctypes.c_ssize_t, [ctypes.c_void_p, ctypes.c_int]
        device = lib.rtcGetSceneDevice(handle)
        try:
            width = next((k for k, prop in _NATIVE if get(device, prop)), 0)
        finally:
            lib.rtcReleaseDevice(device)
        if not width:
            return None

        def address(name: str) -> int:
            return int(ctypes.cast(getattr(lib, name), ctypes.c_void_p).value or 0)

        fi, fo = address(f"rtcIntersect{width}"), address(f"rtcOccluded{width}")
    except AttributeError:
        return None
    return Packets(handle, width, fi, fo) if fi and fo else None
