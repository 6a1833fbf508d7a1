"""The primary sample layout of the bidirectional integrators, in one place.

A bidirectional sample is one row of uniforms, read by the walk and connection
kernels at named columns instead of hand-computed offsets:

* the camera block (:class:`CameraDim`): the film position, then one
  :class:`BounceDim` block per bounce of the camera subpath;
* the light block (:class:`LightDim`): the light choice, the position on it, the
  emission direction, then one :class:`BounceDim` block per bounce;
* the connection block: bdpt and pssmlt give every camera vertex t its own
  :class:`ConnectDim` block (the light sample of strategy (1, t)); mmlt has one strategy
  coordinate (:attr:`Layout.strategy`) and one shared block.

Kernels take a :class:`Layout` (a NamedTuple of ints) and index rows with it, so a
layout is a value that numba sees as a tuple of integers.
"""

from __future__ import annotations

from enum import IntEnum
from typing import NamedTuple


class CameraDim(IntEnum):
    """Columns of the camera block."""

    FILM_X = 0
    FILM_Y = 1
    BOUNCES = 2  # first BounceDim block


class LightDim(IntEnum):
    """Columns of the light block."""

    SELECT = 0
    POS_U0 = 1
    POS_U1 = 2
    DIR_U0 = 3
    DIR_U1 = 4
    BOUNCES = 5  # first BounceDim block


class BounceDim(IntEnum):
    """Columns of one bounce of a random walk (a BSDF sample)."""

    LOBE = 0
    U0 = 1
    U1 = 2
    COUNT = 3


class ConnectDim(IntEnum):
    """Columns of the light sample that strategy (1, t) connects to."""

    SELECT = 0
    U0 = 1
    U1 = 2
    COUNT = 3


class Layout(NamedTuple):
    """Where each block of a sample starts, and how wide the sample is."""

    camera: int  # first column of the camera block
    light: int  # first column of the light block
    connect: int  # first column of the connection blocks
    connect_stride: int  # columns between the blocks of t and t + 1 (0: one shared block)
    strategy: int  # mmlt's strategy coordinate (-1: all strategies are evaluated)
    dims: int  # columns in all


def camera_dims(max_depth: int) -> int:
    return int(CameraDim.BOUNCES) + int(BounceDim.COUNT) * max_depth


def light_dims(max_depth: int) -> int:
    return int(LightDim.BOUNCES) + int(BounceDim.COUNT) * max_depth


def all_strategies(max_depth: int) -> Layout:
    """bdpt and pssmlt: camera, light, then one connection block per camera vertex
    t = 1 .. max_depth + 1."""
    c, l = camera_dims(max_depth), light_dims(max_depth)
    n = int(ConnectDim.COUNT)
    return Layout(0, c, c + l, n, -1, c + l + n * (max_depth + 1))


def one_strategy(max_depth: int) -> Layout:
    """mmlt (and mlt's start states): camera, light, the strategy coordinate, then one
    connection block."""
    c, l = camera_dims(max_depth), light_dims(max_depth)
    return Layout(0, c, c + l + 1, 0, c + l, c + l + 1 + int(ConnectDim.COUNT))
