"""run_channels: both fine channels on one pair, in parallel threads or one after the other."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from registration import metrics, se3
from registration.channels import run_channels
from registration.icp import ICPConfig
from registration.ndt import NDTConfig
from registration.preprocess import prepare
from registration.synthetic import make_pair

OFFSET = {"rotation": "fixed", "rotation_deg": 10.0, "translation": "fixed", "translation_mm": 50.0}


@pytest.fixture(scope="module")
def pair():
    return make_pair(5, family="manifold", size_mm=200.0, n_points=20_000, noise_mm=0.05, **OFFSET)


def test_returns_both_channels_aligned(pair):
    init = se3.make_T(None, pair.target.mean(0) - pair.source.mean(0))
    icp, ndt = run_channels(pair.source, pair.target, init)
    assert (icp.method, ndt.method) == ("multiscale_icp", "multiscale_ndt")
    for r in (icp, ndt):
        assert r.converged, r.message
        assert metrics.gt_point_rmse_mm(pair.clean_source, r.T_target_source, pair.T_target_source) < 0.1
        assert r.seconds > 0 and r.iterations


def test_parallel_equals_sequential(pair):
    init = se3.make_T(None, pair.target.mean(0) - pair.source.mean(0))
    a = run_channels(pair.source, pair.target, init, parallel=True)
    b = run_channels(pair.source, pair.target, init, parallel=False)
    for x, y in zip(a, b, strict=True):
        assert metrics.gt_point_rmse_mm(pair.clean_source, x.T_target_source, y.T_target_source) < 1e-3


def test_a_prepared_pair_gives_the_answer_of_a_fresh_one(pair):
    init = se3.make_T(None, pair.target.mean(0) - pair.source.mean(0))
    p = prepare(pair.source, pair.target, None)
    fresh = run_channels(pair.source, pair.target, init, parallel=False)
    reused = run_channels(pair.source, pair.target, init, parallel=False, prepared=p)
    # Each channel builds its levels on caches of its own (Prepared.with_own_caches): the caller's stay as they were.
    assert not p._levels and not p._clouds
    again = run_channels(pair.source, pair.target, init, parallel=False, prepared=p)
    for x, y, z in zip(fresh, reused, again, strict=True):
        assert metrics.gt_point_rmse_mm(pair.clean_source, x.T_target_source, y.T_target_source) < 1e-6
        assert metrics.gt_point_rmse_mm(pair.clean_source, y.T_target_source, z.T_target_source) < 1e-9
    # A prepared pair goes to Ray workers by pickle: the Open3D clouds stay behind, the voxel levels travel.
    p.build([4.0, 8.0])
    p.cached_clouds(("anything",), lambda: ("an Open3D cloud",))
    back = pickle.loads(pickle.dumps(p.with_init(init)))
    assert back._clouds == {} and back._levels and np.array_equal(back.init_T_target_source, init)


def test_a_verification_voxel_travels_only_with_the_pose_it_verified(pair):
    init = se3.make_T(None, pair.target.mean(0) - pair.source.mean(0))
    p = prepare(pair.source, pair.target, None).with_init(init, init_voxel_mm=8.0)
    cfg = ICPConfig(verified_start_voxels=0.5)
    same, _ = run_channels(pair.source, pair.target, init, cfg, parallel=False, prepared=p)
    moved = se3.make_T(None, [1.0, 0.0, 0.0]) @ init
    other, _ = run_channels(pair.source, pair.target, moved, cfg, parallel=False, prepared=p)
    assert same.extra["verified_start"] and same.extra["voxels_mm"][0] <= 4.0 + 1e-9
    assert not other.extra["verified_start"]


def test_configs_reach_the_channels(pair):
    icp, ndt = run_channels(
        pair.source,
        pair.target,
        np.eye(4),
        icp_config=ICPConfig(voxels_mm=[8.0, 4.0], final_level=False),
        ndt_config=NDTConfig(resolutions_mm=[16.0, 8.0]),
    )
    assert [lv["voxel_mm"] for lv in icp.extra["levels"]] == [8.0, 4.0]
    assert ndt.extra["resolutions_mm"] == [16.0, 8.0]


def test_bad_input_raises_before_the_channels():
    with pytest.raises(ValueError, match="target"):
        run_channels(np.zeros((100, 3)), np.zeros((100, 4)), np.eye(4))


def test_work_queued_behind_the_channels_runs_and_a_raising_channel_is_a_result(pair):
    from registration.channels import channel_pool, collect_channels, submit_channels

    init = se3.make_T(None, pair.target.mean(0) - pair.source.mean(0))
    futures = submit_channels(pair.source, pair.target, init)
    behind = channel_pool().submit(lambda: len(pair.target))  # what the pipeline does with the fusion surface
    icp, ndt = collect_channels(futures, init)
    assert behind.result() == len(pair.target) and icp.converged and ndt.converged
    bad = channel_pool().submit(lambda: 1 / 0)
    icp2, ndt2 = collect_channels((bad, futures[1]), init)
    assert not icp2.converged and "ZeroDivisionError" in icp2.message and ndt2 is ndt


def test_processes_mode_gives_the_threads_answer(pair):
    init = se3.make_T(None, pair.target.mean(0) - pair.source.mean(0))
    a = run_channels(pair.source, pair.target, init, mode="processes")
    b = run_channels(pair.source, pair.target, init)
    for x, y in zip(a, b, strict=True):
        assert x.method == y.method and x.converged
        assert metrics.gt_point_rmse_mm(pair.clean_source, x.T_target_source, y.T_target_source) < 1e-3


def test_each_channel_builds_its_levels_on_caches_of_its_own():
    # A level is summed from the nearest finer level already cached. The coarse stage leaves its levels in the pair's
    # cache, and the ICP and NDT threads fill it as they go: the channels must give what they give on a pair nobody
    # has touched, as the flow's channel tasks see it, whatever was cached and whichever thread ran first.
    pair = make_pair(7, n_points=20_000, noise_mm=0.05)
    init = pair.T_target_source @ se3.make_T(se3.rotation_about_axis([0.3, 1.0, 0.2], 2.0), [1.5, -1.0, 0.5])
    fresh = run_channels(
        pair.source, pair.target, init, parallel=False, prepared=prepare(pair.source, pair.target, init)
    )
    used = prepare(pair.source, pair.target, init)
    for voxel in (2.3, 5.1, 11.7):  # what the coarse stage or the other channel may have built first
        used.level("source", voxel * used.spacing_mm)
        used.level("target", voxel * used.spacing_mm)
    for parallel in (False, True):
        again = run_channels(pair.source, pair.target, init, parallel=parallel, prepared=used)
        for a, b in zip(fresh, again, strict=True):
            np.testing.assert_allclose(a.T_target_source, b.T_target_source, rtol=0, atol=1e-9, err_msg=a.method)
