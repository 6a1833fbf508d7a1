"""The uniforms of one step of Veach's MLT chain (:mod:`.mlt`), named in one place.

A step of chain c reads block ``step`` of the chain's stream (``uniform(key_c, step *
step_dims(M) + dim)``, :func:`.pss.uniforms`): :class:`Step` first, then the block of
the mutation the step picked, each starting at :attr:`Step.MUTATION`. M is max_depth
(paths of up to M + 1 vertices); the walks take :data:`PER_HIT` numbers per hit
(BSDF lobe, direction u0, u1), M + 1 hits at most.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

from ..jit import kernel
from ..streams import uniform

PER_HIT = 3  # per hit of a walk: the BSDF's lobe and two direction numbers


class Step(IntEnum):
    """The block of one step."""

    KIND = 0  # which mutation (among the applicable ones)
    ACCEPT = 1  # the acceptance test
    MUTATION = 2  # the mutation's own numbers (the enums below count from here)


class Bidir(IntEnum):
    """The bidirectional mutation's numbers (offsets of the eye side: :func:`bidir_eye`)."""

    DELETE = 0  # how many vertices to delete
    POSITION = 1  # where the deleted run starts
    ADD = 2  # how many to insert
    SPLIT = 3  # how many of them come from the light side
    LIGHT = 4  # 5: a fresh light sample (select, point 2, direction 2) or a direction (3)
    LIGHT_WALK = 9  # PER_HIT per hit of the light-side walk


def bidir_eye(M: int) -> int:
    """Start of the eye side: an image point (2) or a direction at the kept eye end (3),
    then the eye-side walk from ``bidir_eye(M) + 3``."""
    return int(Bidir.LIGHT_WALK) + PER_HIT * (M + 1)


def bidir_eye_walk(M: int) -> int:
    return bidir_eye(M) + 3


def bidir_dims(M: int) -> int:
    # the eye walk's last hit never samples a direction: 2 + 3 (M + 1) cover it
    return bidir_eye(M) + 2 + PER_HIT * (M + 1)


class LensSubpath(IntEnum):
    RASTER_X = 0  # the new image point, on the unit square
    RASTER_Y = 1
    WALK = 2  # PER_HIT per hit of the walk to the first non-specular vertex


def lens_subpath_dims(M: int) -> int:
    return int(LensSubpath.WALK) + PER_HIT * (M + 1)


class Perturb(IntEnum):
    """The lens and caustic perturbations, and the multi-chain perturbation's lens part."""

    RADIUS = 0  # the size of the move (exponential between its two radii / angles)
    ANGLE = 1  # its direction
    CHAINS = 2  # multi-chain: 2 per later specular chain (size, direction)


def multichain_dims(M: int) -> int:
    return int(Perturb.CHAINS) + 2 * (M + 1)


def step_dims(M: int) -> int:
    return int(Step.MUTATION) + max(bidir_dims(M), lens_subpath_dims(M), multichain_dims(M))


@kernel
def step_uniforms(keys, step, D, head, body):
    """Block ``step`` of every chain's stream, pss.uniforms(keys, step, D) (the same
    bits), split at Step.MUTATION: head (n, 2) and the mutation's numbers body."""
    base = np.uint64(step) * np.uint64(D)
    h = head.shape[1]
    for i in range(keys.shape[0]):
        for j in range(D):
            x = uniform(keys[i], base + np.uint64(j))
            if j < h:
                head[i, j] = x
            else:
                body[i, j - h] = x
