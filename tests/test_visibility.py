"""Visibility consistency against the target's range image (real generated scans, real Open3D normals)."""

import numpy as np
import pytest

from registration import se3
from registration.preprocess import estimate_normals, point_spacing_mm
from registration.synthetic import ScannerConfig, make_pair
from registration.visibility import RangeImage, VisibilityConfig

LIMIT = VisibilityConfig().max_violation


@pytest.fixture(scope="module")
def scan_pair():
    p = make_pair(41, family="bracket", n_points=30_000)
    spacing = point_spacing_mm(p.target)
    image = RangeImage.for_scan(p.target, spacing)
    normals = estimate_normals(p.source, 3.0 * spacing, 20)
    return p, spacing, image, normals


def test_the_truth_is_visible_and_a_pose_in_front_of_the_surface_is_not(scan_pair):
    p, spacing, image, normals = scan_pair
    assert image is not None, "a generated scan is in its sensor frame"
    truth = image.violations(p.T_target_source, p.source, normals, 3.0 * spacing)
    assert truth.total < LIMIT
    # The same pose moved 10 spacings towards the target's sensor: the source floats in the beams' free space.
    towards = -p.target.mean(axis=0) / np.linalg.norm(p.target.mean(axis=0))
    closer = se3.make_T(None, 10.0 * spacing * towards) @ p.T_target_source
    v = image.violations(closer, p.source, normals, 3.0 * spacing)
    assert v.free_space > 0.3


def test_a_pose_beside_the_silhouette_is_background(scan_pair):
    p, spacing, image, normals = scan_pair
    extent = np.ptp(p.target, axis=0).max()
    # Half the part's size sideways (perpendicular to the mean ray): part of it lands where the beams hit nothing.
    ray = p.target.mean(axis=0) / np.linalg.norm(p.target.mean(axis=0))
    side = np.cross(ray, [0.0, 0.0, 1.0] if abs(ray[2]) < 0.9 else [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    beside = se3.make_T(None, 0.5 * extent * side) @ p.T_target_source
    v = image.violations(beside, p.source, normals, 3.0 * spacing)
    assert v.background + v.outside > 0.1


def test_what_the_sensor_could_see(scan_pair):
    p, spacing, image, _ = scan_pair
    # The test compares a point with the nearest return of its 3x3 pixel neighbourhood (4.5 spacings): on this oblique
    # view's sloped faces the target's own points lie up to ~10 spacings behind that. The same points pushed 25
    # spacings further along their rays are behind its surface (occluded), and beside the silhouette is off the scan.
    assert image.seen(p.target, 10.0 * spacing).mean() > 0.9
    rays = p.target / np.linalg.norm(p.target, axis=1, keepdims=True)
    assert image.seen(p.target + 25.0 * spacing * rays, 10.0 * spacing).mean() < 0.01
    assert image.seen(p.target + 5.0 * spacing * rays, 1.0 * spacing).mean() < 0.01
    ray = rays.mean(axis=0) / np.linalg.norm(rays.mean(axis=0))
    side = np.cross(ray, [0.0, 0.0, 1.0] if abs(ray[2]) < 0.9 else [1.0, 0.0, 0.0])
    beside = p.target + 2.0 * np.ptp(p.target, axis=0).max() * side / np.linalg.norm(side)
    assert not image.seen(beside, 10.0 * spacing).any()


def test_a_cloud_around_the_origin_is_not_a_scan():
    rng = np.random.default_rng(0)
    sphere = rng.normal(size=(5000, 3))
    sphere *= 100.0 / np.linalg.norm(sphere, axis=1, keepdims=True)
    assert RangeImage.for_scan(sphere, 2.0) is None
    assert RangeImage.for_scan(sphere + [0.0, 0.0, 1000.0], 2.0) is not None  # the same, 1 m in front of a sensor


def test_holes_in_the_target_do_not_rule_the_truth_out():
    # Three regions of the view cropped out (fixtures): no returns there, but nothing seen through them either. The
    # truth's source points in the holes are background inside the outline, which does not count.
    p = make_pair(70_004, n_points=60_000, noise_mm=0.1, scanner=ScannerConfig(erasure_regions=3))
    spacing = point_spacing_mm(p.target)
    image = RangeImage.for_scan(p.target, spacing)
    v = image.violations(p.T_target_source, p.source, estimate_normals(p.source, 3.0 * spacing, 20), 3.0 * spacing)
    assert v.background > 0.01, "the holes are there"
    assert v.total < LIMIT


def test_a_hole_beside_a_farther_surface_does_not_rule_the_truth_out():
    # A gearbox housing with a hole cropped at a step: the 3x3 fill gives the hole's rim pixels the returns of the
    # farther surface beside it, and the truth's points of the cropped near surface lie in front of those (0.40 % of
    # the sample when they counted, over the limit). Free space counts only on pixels with a return of their own.
    from registration.preprocess import prepare
    from registration.visibility import pose_violation, scan_view

    p = make_pair(70_012, n_points=60_000, noise_mm=0.1, scanner=ScannerConfig(erasure_regions=3))
    prepared = prepare(p.source, p.target, None)
    config = VisibilityConfig()
    image, sample, _ = scan_view(prepared, config)
    q = se3.apply(p.T_target_source, sample)
    _, _, i, j, r_target = image._lookup(q)
    in_front = np.linalg.norm(q, axis=1) < r_target - config.depth_spacings * prepared.spacing_mm
    assert (in_front & ~image.has_return[i, j]).mean() > LIMIT, "the rim's filled pixels are there"
    assert pose_violation(prepared, p.T_target_source, config) < LIMIT


def test_a_source_turned_about_its_sensor_stays_a_raw_scan():
    # make_pair(pivot="sensor"): view B in its own sensor frame, turned about that sensor. The sensor stays at the
    # source's origin, so the truth's translation is where B's sensor sits in A's frame, and both sensors see the
    # truth as they should.
    from registration.preprocess import prepare
    from registration.visibility import pose_violations

    p = make_pair(42, family="gearbox_housing", n_points=20_000, rotation="uniform", pivot="sensor")
    T_ab = se3.invert(p.T_world_target_sensor) @ p.T_world_source_sensor
    np.testing.assert_allclose(p.T_target_source[:3, 3], T_ab[:3, 3], atol=1e-6)
    prepared = prepare(p.source, p.target, None)
    forward, reverse = pose_violations(prepared, p.T_target_source, VisibilityConfig(source_is_scan=True))
    assert forward < LIMIT and reverse < LIMIT, (forward, reverse)
    # Off by default: the bench's protocols move the source off its sensor frame.
    assert pose_violations(prepared, p.T_target_source, VisibilityConfig())[1] is None
    # Moved 10 spacings towards its own sensor, the target floats in the source's free space.
    spacing = point_spacing_mm(p.source)
    towards = -p.source.mean(axis=0) / np.linalg.norm(p.source.mean(axis=0))
    T_moved = p.T_target_source @ se3.make_T(None, -10.0 * spacing * towards)
    assert pose_violations(prepared, T_moved, VisibilityConfig(source_is_scan=True))[1] > 10 * LIMIT


def test_surface_variation_is_zero_on_a_plane_and_above_the_gate_in_a_blob():
    from registration.preprocess import knn_index, nearest, pca_planes

    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(-1, 1, (500, 2)), np.zeros(500)]
    blob = rng.normal(size=(500, 3))
    gate = VisibilityConfig().max_surface_variation
    fits = {}
    for name, points, lo, hi in (("plane", plane, 0.0, 1e-9), ("blob", blob, 2 * gate, 1 / 3 + 1e-9)):
        neighbours, _ = nearest(knn_index(points), points, 30)
        _, fits[name], variation = pca_planes(points, neighbours, variation=True)
        assert np.all((variation >= lo) & (variation <= hi)), (name, variation.min(), variation.max())
    np.testing.assert_allclose(np.abs(fits["plane"][:, 2]), 1.0, atol=1e-9)


def test_a_prefetched_scan_view_is_the_one_the_test_reads_and_gives_the_same_violations(scan_pair):
    # The pipeline builds the target's range image on its channel threads while the coarse stage starts; the
    # coarse stage's first test must wait for that one, not build a second, and read what a fresh pair reads.
    from concurrent.futures import ThreadPoolExecutor

    from registration.preprocess import prepare
    from registration.visibility import pose_violation, prefetch_scan_view, scan_view

    p = scan_pair[0]
    config = VisibilityConfig()
    off = se3.make_T(se3.rotation_about_axis([0.0, 0.0, 1.0], 180.0), [0.0, 0.0, 0.0]) @ p.T_target_source
    fresh = prepare(p.source, p.target, None)
    early = prepare(p.source, p.target, None)
    with ThreadPoolExecutor(2) as pool:
        prefetch_scan_view(early, config, pool)
        image, _, normals = scan_view(early, config)
    assert image is early.cached_clouds(("range_image", config.pixel_spacings), lambda: None)
    assert normals is early.cached_clouds(("source_sample_normals", config.sample_points), lambda: None)
    for T in (p.T_target_source, off):
        assert pose_violation(early, T, config) == pose_violation(fresh, T, config)
    assert pose_violation(early, off, config) > LIMIT >= pose_violation(early, p.T_target_source, config)


def test_a_built_scan_view_travels_with_the_pair_and_reads_as_a_fresh_one(scan_pair):
    # The flow's load task builds the views once; the coarse and fuse tasks get the pair through Ray's object store.
    # What pickles (range images, samples, normals) must arrive, what does not (Open3D clouds, a view still being
    # built on a thread) must be dropped, and the arrived view must rule on a pose as a fresh pair's does.
    import pickle
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from registration.preprocess import prepare
    from registration.visibility import build_views, pose_violations

    p = scan_pair[0]
    config = VisibilityConfig(source_is_scan=True)
    off = se3.make_T(se3.rotation_about_axis([0.0, 0.0, 1.0], 180.0), [0.0, 0.0, 0.0]) @ p.T_target_source
    loaded = prepare(p.source, p.target, None)
    build_views(loaded, config)
    loaded.cached_clouds(("not portable",), lambda: "an Open3D cloud")
    release = threading.Event()
    with ThreadPoolExecutor(1) as pool:
        loaded.prefetch(("in flight",), lambda: release.wait(), pool, portable=True)
        arrived = pickle.loads(pickle.dumps(loaded))
        release.set()
    image_key = ("range_image", config.pixel_spacings)
    assert arrived.cached_clouds(image_key, lambda: None) is not None
    assert arrived.cached_clouds(("not portable",), lambda: None) is None
    assert arrived.cached_clouds(("in flight",), lambda: "made again") == "made again"
    fresh = prepare(p.source, p.target, None)
    for T in (p.T_target_source, off):
        assert pose_violations(arrived, T, config) == pose_violations(fresh, T, config)
    forward, reverse = pose_violations(arrived, off, config)
    assert min(forward, reverse) > LIMIT >= max(pose_violations(arrived, p.T_target_source, config))
