"""The integrators, registered by name: pt, bdpt, pssmlt, mmlt, mlt.

Import :func:`get` / :func:`names` from here; the registry itself is
:mod:`.base`, which the shared modules consult for :class:`~.base.Traits`.
"""

from .base import Integrator, Traits, get, names, register, traits
from .metropolis import MLT, MMLT, PSSMLT
from .sampled import BDPT, PT

for _integrator in (PT, BDPT, PSSMLT, MMLT, MLT):
    register(_integrator)

__all__ = ["Integrator", "Traits", "get", "names", "register", "traits"]
