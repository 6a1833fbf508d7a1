"""The farm on a real 3-master Redis Cluster (loopback ports, started and stopped by the
test): every script runs on one job's slot, and a worker killed mid-task costs nothing."""

from __future__ import annotations

import signal

import pytest
import redis

from .conftest import FAKE
from .farmproc import Farm, assert_merged_once, reference, result_exr

pytestmark = [pytest.mark.redis, pytest.mark.timeout(300)]
SLOW = {"integrator": "pt", "spp": 40, "seed": 5}  # 10 fake units of 0.5 s
MLT = {"integrator": "pssmlt", "mpp": 16, "seed": 2}


def test_farm_on_a_redis_cluster_survives_a_killed_worker(redis_cluster, tmp_path,
                                                          tmp_path_factory):  # fmt: skip
    farm = Farm(tmp_path / "farm", redis_cluster.url, FAKE, lease=2.0)
    try:
        farm.up(workers=2)
        c = farm.client()
        slow = c.submit("slow", SLOW)
        mlt = c.submit("tiny", MLT)
        farm.wait_for(lambda: c.job(slow["id"])["progress"]["units_done"] >= 2, 60, "2 units")
        farm.signal("worker0", signal.SIGKILL)
        for job, scene, settings in ((slow, "slow", SLOW), (mlt, "tiny", MLT)):
            done = c.wait(job["id"], poll=0.2, timeout=120)
            assert done["state"] == "done", done
            assert_merged_once(done)
            assert result_exr(farm, job["id"]) == reference(tmp_path_factory, FAKE, scene,
                                                            settings)  # fmt: skip
        rc = redis.RedisCluster.from_url(redis_cluster.url, decode_responses=True)
        slots_by_job = {}
        for job in (slow, mlt):
            keys = list(rc.scan_iter(match=f"*{{{job['id']}}}*", count=1000))
            assert len(keys) >= 4, keys
            slots_by_job[job["id"]] = {rc.keyslot(k) for k in keys}
            assert len(slots_by_job[job["id"]]) == 1, keys  # one job, one slot
        assert int(float(rc.hget("{mltfarm}:metrics", "leases_expired") or 0)) >= 1
    finally:
        farm.down()
