"""The job records' one codec (services/render/job.py)."""

from __future__ import annotations

import numpy as np
import pytest
from mltfarm.services.render.job import Normalization, UnitResult


@pytest.mark.parametrize("shape", [(12, 16, 3), (2, 5, 7, 3), (0, 4, 3)])
def test_a_unit_result_round_trips_bitwise(shape) -> None:
    film = np.random.default_rng(1).normal(size=shape)
    flat = film.reshape(-1)
    specials = [np.inf, -np.inf, np.nan, -0.0, 5e-324]
    flat[: min(len(specials), flat.size)] = specials[: flat.size]
    r = UnitResult(film=film, counts={"samples": 3.0, "nonfinite": 1.0})
    data = r.to_bytes()
    back = UnitResult.from_bytes(data)
    assert back.film.shape == film.shape and back.film.tobytes() == film.tobytes()
    assert back.counts == r.counts
    assert (len(data) - film.nbytes) % 8 == 0  # the film starts on an 8-byte boundary


def test_other_bytes_are_refused_and_other_records_use_npz() -> None:
    with pytest.raises(ValueError, match="magic"):
        UnitResult.from_bytes(b"not a film")
    n = Normalization(b=0.5, chain_start=np.arange(3), chain_depth=np.zeros(3, np.int64))
    back = Normalization.from_bytes(n.to_bytes())
    assert back.b == 0.5 and np.array_equal(back.chain_start, n.chain_start)
