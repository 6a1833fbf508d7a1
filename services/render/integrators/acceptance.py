"""The Metropolis-Hastings rule that every chain integrator shares (pssmlt, mmlt, mlt).

One chain, one step: the acceptance probability of the proposal y from the current
state x, and the weights of their splats, Veach's expected-value splatting (y weighted
a / I(y), x weighted (1 - a) / I(x)). What differs between the integrators is only
the state a step proposes (primary samples or path vertices) and the transition ratio:
1 for Kelemen's symmetric mutations, T(y->x) / T(x->y) for Veach's.
"""

from __future__ import annotations

import math

from ..jit import lane


@lane
def acceptance(I_x, I_y, ratio, valid):
    """(a, I_y, bad) for one chain: a = min(1, I(y) T(y->x) / (I(x) T(x->y))), 0 for an
    invalid proposal (``valid`` False) or a zero target. A non-finite I(y) or ratio is
    ``bad``: counted by the caller, and rejected (I_y comes back 0). A state with
    I(x) = 0 (a chain that starts dark) accepts any proposal with I(y) > 0."""
    bad = not (math.isfinite(I_y) and math.isfinite(ratio))
    if bad:
        I_y, ratio = 0.0, 0.0
    if not valid:
        I_y = 0.0
    num = I_y * ratio
    a = min(1.0, num / I_x) if I_x > 0.0 else 1.0
    if not (valid and num > 0.0 and math.isfinite(a)):
        a = 0.0
    return a, I_y, bad


@lane
def splat_weights(a, I_x, I_y):
    """(w_y, w_x): the proposal's splat weight a / I(y) and the current state's
    (1 - a) / I(x), 0 where the target is 0."""
    w_y = a / I_y if I_y > 0.0 else 0.0
    w_x = (1.0 - a) / I_x if I_x > 0.0 else 0.0
    return w_y, w_x
