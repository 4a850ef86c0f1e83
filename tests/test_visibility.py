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
