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


def test_exr_metadata_keeps_counts_beyond_32_bits(tmp_path) -> None:
    """A long render traces more than 2^31 rays; EXR int attributes are 32-bit."""
    from mltfarm.services.render.imageio import read_exr, write_exr

    meta = {"rays": 5_000_000_000, "samples": 7, "b": 0.25, "ok": True}
    write_exr(tmp_path / "x.exr", np.zeros((2, 3, 3), np.float32), meta)
    _, back = read_exr(tmp_path / "x.exr")
    assert int(back["rays"]) == 5_000_000_000 and back["samples"] == 7 and back["ok"] == 1
