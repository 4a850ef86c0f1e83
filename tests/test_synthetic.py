"""Synthetic parts, scanner and pairs: watertight meshes, exact ground truth, measured overlap, determinism."""

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from registration import metrics, se3
from registration.synthetic import (
    FAMILIES,
    PairConfig,
    PartScanner,
    ScannerConfig,
    make_pair,
    make_part,
    overlap_fraction,
    point_spacing_mm,
    scan_views,
)

reg = o3d.pipelines.registration


def _euler_genus(vertices: np.ndarray, triangles: np.ndarray) -> int:
    # Closed 2-manifold: every edge has two faces, so E = 3F/2 and V - E + F = 2 - 2g.
    return (2 - (len(vertices) - len(triangles) * 3 // 2 + len(triangles))) // 2


@pytest.mark.parametrize("family", FAMILIES)
def test_parts_are_watertight_with_the_expected_holes(family):
    for seed in range(3):
        part = make_part(family, seed)
        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(part.vertices), o3d.utility.Vector3iVector(part.triangles.astype(np.int32))
        )
        assert mesh.is_edge_manifold(allow_boundary_edges=False)
        assert mesh.is_vertex_manifold()
        assert mesh.is_orientable()
        expected = part.params["expected_genus"]
        assert expected >= 1, "every family has through-holes"
        assert part.params["genus"] == expected
        assert _euler_genus(part.vertices, part.triangles) == expected
        assert 80.0 <= part.params["size_mm"] <= 800.0
        assert np.isclose(np.ptp(part.vertices, axis=0).max(), part.params["size_mm"])


def test_short_pump_body_narrows_its_stubs():
    # Seed 286265377 draws a body too short for its stub radius; it used to raise "high - low < 0".
    part = make_part("pump_body", 286265377)
    assert part.params["genus"] == part.params["expected_genus"]


def test_part_size_and_seed():
    a, b = make_part("bracket", 4, size_mm=250.0), make_part("bracket", 4, size_mm=250.0)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.triangles, b.triangles)
    assert np.isclose(np.ptp(a.vertices, axis=0).max(), 250.0)
    assert not np.array_equal(make_part("bracket", 5, size_mm=250.0).vertices, a.vertices)
    with pytest.raises(ValueError, match="unknown part family"):
        make_part("teapot", 0)


def _robust_icp(pair, start: np.ndarray) -> np.ndarray:
    """Point-to-plane ICP on the clean clouds with the scanner's true normals and a Tukey kernel."""
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pair.clean_source))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pair.clean_target))
    tgt.normals = o3d.utility.Vector3dVector(pair.target_normals)
    sp = point_spacing_mm(pair.clean_target)
    est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(0.3 * sp))
    return reg.registration_icp(
        src, tgt, 2 * sp, start, est, reg.ICPConvergenceCriteria(1e-12, 1e-12, 100)
    ).transformation


@pytest.mark.parametrize("seed", [0, 4])
def test_ground_truth_is_a_fixed_point_of_icp(seed):
    pair = make_pair(seed, size_mm=200.0)
    assert se3.is_rigid(pair.T_target_source)
    T = _robust_icp(pair, pair.T_target_source)
    assert metrics.gt_point_rmse_mm(pair.clean_source, T, pair.T_target_source) < 0.01
    # And from a start 0.1 mm / 0.05 deg off, ICP comes back to the ground truth.
    nudged = pair.T_target_source @ se3.exp_se3([0.0005, -0.0005, 0.0003, 0.1, -0.1, 0.1])
    T = _robust_icp(pair, nudged)
    assert metrics.gt_point_rmse_mm(pair.clean_source, T, pair.T_target_source) < 0.01


def test_pair_defaults_reach_the_papers_overlap_and_follow_the_protocol():
    for seed in range(3):
        pair = make_pair(seed, n_points=5000)
        assert pair.overlap >= 0.85
        assert len(pair.source) == len(pair.clean_source) == 5000
        assert pair.family in FAMILIES
        z, y, x = se3.euler_zyx_from_matrix(pair.T_target_source[:3, :3])
        assert all(-1e-6 <= a <= 60.0 + 1e-6 for a in (z, y, x))
    fixed = make_pair(7, n_points=3000, rotation="fixed", rotation_deg=20.0, translation="fixed", translation_mm=500.0)
    assert np.isclose(se3.rotation_angle_deg(fixed.T_target_source[:3, :3]), 20.0)
    shift = fixed.clean_source.mean(axis=0) - se3.apply(fixed.T_target_source, fixed.clean_source).mean(axis=0)
    assert np.isclose(np.linalg.norm(shift), 500.0, atol=1e-6)


def test_same_seed_same_pair_bitwise():
    cfg = PairConfig(n_points=3000, noise_mm=0.1, outlier_fraction=0.02)
    a, b = make_pair(11, cfg), make_pair(11, cfg)
    for name in ("source", "target", "T_target_source", "clean_source"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.overlap == b.overlap and a.part_id == b.part_id
    assert not np.array_equal(make_pair(12, cfg).source, a.source)


def test_overlap_is_measured():
    view = scan_views(make_part("cover", 3, size_mm=200.0), 1, ScannerConfig(n_points=4000), np.random.default_rng(0))
    pts = view[0].points
    assert overlap_fraction(pts, pts) == 1.0
    left, right = pts[pts[:, 0] < np.median(pts[:, 0]) - 5], pts[pts[:, 0] > np.median(pts[:, 0]) + 5]
    assert overlap_fraction(left, right) < 0.02
    half = pts[pts[:, 0] < np.median(pts[:, 0])]
    assert abs(overlap_fraction(pts, half) - 0.5) < 0.05


def test_noise_and_outliers_are_where_they_say():
    pair = make_pair(3, n_points=4000, noise_mm=0.2, outlier_fraction=0.05, rotation="none", translation="none")
    inl = ~pair.source_outlier
    assert pair.source_outlier.sum() == round(0.05 * inl.sum())
    d = np.linalg.norm(pair.source[inl] - pair.clean_source[inl], axis=1)
    assert 0.1 < np.sqrt(np.mean(d**2)) < 0.3
    # Range noise is along the beam: sensor origin, clean and noisy points are collinear (target is view A).
    v = pair.target[~pair.target_outlier]
    c = pair.clean_target[~pair.target_outlier]
    cross = np.linalg.norm(np.cross(v, c), axis=1) / np.linalg.norm(c, axis=1)
    assert cross.max() < 1e-6


def test_cli_writes_a_dataset_that_reads_back(tmp_path):
    from typer.testing import CliRunner

    from medpnet.cli import app
    from storage import clouds, datasets
    from storage.mcap_ingest import read_inbox_part

    out = tmp_path / "ds"
    args = ["synth", "--out", str(out), "--parts", "3", "--views", "3", "--seed", "5", "--points", "3000"]
    result = CliRunner().invoke(app, [*args, "--noise", "0.05", "--inbox", "--date", "2026-12-01", "--quiet"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    assert summary["parts"] == 3 and summary["clouds"] == 9 and summary["pairs"] == 6
    manifest = datasets.read_manifest(out)
    assert [e["family"] for e in manifest["parts"]] == ["gearbox_housing", "pump_body", "bracket"]
    pairs = datasets.read_pairs(out / "pairs.json")
    assert len(pairs) == 6 and all(p["overlap"] >= 0.85 for p in pairs)
    by_file = {v["file"]: v["T_world_sensor"] for e in manifest["parts"] for v in e["views"]}
    for p in pairs:
        # The pair's truth is the two views' true sensor poses composed, and the files are the sensor-frame scans.
        T = se3.invert(by_file[p["target"]]) @ by_file[p["source"]]
        assert np.allclose(T, p["T_target_source"], atol=1e-9)
        src, tgt = clouds.read_points(p["source"]), clouds.read_points(p["target"])
        assert overlap_fraction(se3.apply(T, src), tgt) > 0.8
    mesh = clouds.read_mesh(manifest["parts"][0]["mesh"])
    assert _euler_genus(mesh.vertices, mesh.triangles) == manifest["parts"][0]["params"]["expected_genus"]
    # The inbox reads back through the ingest reader; robot poses agree with the truth within the robot's noise.
    part_dir = out / "inbox" / "2026-12-01" / manifest["parts"][1]["part_id"]
    log = read_inbox_part(part_dir)
    assert log.scan_date == "2026-12-01" and log.family == "pump_body" and len(log.views) == 3
    for k, view in enumerate(log.views):
        T_reported = view.T_world_tcp @ view.T_tcp_sensor
        T_true = log.truth_T_world_sensor[k]
        assert metrics.rotation_error_deg(T_reported, T_true) < 0.2
        assert metrics.translation_error_mm(T_reported, T_true) < 2.0
        assert np.array_equal(view.points, clouds.read_points(manifest["parts"][1]["views"][k]["file"]))
    # Same command, same seed: the same bytes.
    again = tmp_path / "again"
    result = CliRunner().invoke(app, ["synth", "--out", str(again), *args[3:], "--noise", "0.05", "--quiet"])
    assert result.exit_code == 0, result.output
    for e in manifest["parts"]:
        for v in e["views"]:
            rel = Path(v["file"]).relative_to(out)
            assert (again / rel).read_bytes() == Path(v["file"]).read_bytes()


def test_scanner_effects():
    part = make_part("manifold", 2, size_mm=200.0)
    cfg = ScannerConfig(n_points=4000, grazing_start_deg=30.0, grazing_end_deg=31.0, clumps=3, clump_points=25)
    (view,) = scan_views(part, 1, cfg, np.random.default_rng(1))
    surface = ~view.outlier
    assert view.outlier.sum() == 75
    # No return survives past the grazing cut-off: incidence from the true normals and the beam.
    beams = view.clean_points[surface] / np.linalg.norm(view.clean_points[surface], axis=1, keepdims=True)
    incidence = np.degrees(np.arccos(np.abs(np.sum(beams * view.normals[surface], axis=1))))
    assert incidence.max() <= 31.0 + 1e-6
    # Erasure leaves holes: the same pose scanned again covers the first scan, unless regions were erased.
    dense = ScannerConfig(n_points=20000)
    full = PartScanner(part, dense, np.random.default_rng(2))
    T = full.random_pose(np.random.default_rng(3))
    erased = PartScanner(part, dense.model_copy(update={"erasure_regions": 3}), np.random.default_rng(2))
    a, b = full.scan(T, np.random.default_rng(4)).points, full.scan(T, np.random.default_rng(5)).points
    c = erased.scan(T, np.random.default_rng(4)).points
    assert overlap_fraction(a, b) > 0.99
    assert overlap_fraction(a, c) < 0.97


def test_part_symmetry_tells_a_symmetry_of_the_part_from_a_wrong_pose():
    # `bench so3`'s pair 329, a gearbox housing, whose coarse miss is 180 deg off: the part (centred on its bounding
    # box) maps onto itself by a half turn about its z axis, not about x, nor by a 30 deg turn.
    from bench.coarse import so3_pair
    from registration import se3
    from registration.synthetic.pairs import part_symmetry

    p = so3_pair(329, points=2000, light=True)
    assert part_symmetry(p, p.T_target_source) == 1.0

    def posed(axis, deg):  # the pose whose error is that turn of the part, in its own (world) frame
        S = se3.make_T(se3.rotation_about_axis(axis, deg), np.zeros(3))
        return se3.invert(p.T_world_target_sensor) @ S @ p.T_world_target_sensor @ p.T_target_source

    assert part_symmetry(p, posed([0.0, 0.0, 1.0], 180.0)) >= 0.99
    assert part_symmetry(p, posed([1.0, 0.0, 0.0], 180.0)) < 0.7
    assert part_symmetry(p, posed([0.0, 0.0, 1.0], 30.0)) < 0.5


def test_two_view_consistency_tells_a_turn_the_two_scans_cannot_see_from_one_they_can():
    # `bench so3`'s misses 87 and 293, pump bodies turned about the bore (a quarter and an eighth turn), neither a
    # symmetry of the part (its stubs and bolt holes break it). Pump body 87's scans fit its turn as well as the
    # truth: every source point lands on the part or where the target's sensor could not see. 293's turn puts its
    # stubs' points where the target's sensor saw through, which a two-view method could in principle catch.
    from bench.coarse import INDISTINGUISHABLE, so3_pair
    from registration import se3
    from registration.synthetic.pairs import part_symmetry, two_view_consistency
    from registration.synthetic.parts import make_part

    def about_bore(p, deg):  # the part turned about its bore (the bottom flange's centre line), in the target frame
        v = make_part(p.family, int(p.extra["part_params"]["seed"]), float(p.extra["size_mm"])).vertices
        flange = v[v[:, 2] <= v[:, 2].min() + 1e-6]
        c = np.r_[(flange[:, :2].min(axis=0) + flange[:, :2].max(axis=0)) / 2, 0.0]
        S = se3.make_T(None, c) @ se3.make_T(se3.rotation_about_axis([0, 0, 1], deg), None) @ se3.make_T(None, -c)
        return se3.invert(p.T_world_target_sensor) @ S @ p.T_world_target_sensor @ p.T_target_source

    hidden, seen = so3_pair(87, points=20_000, light=True), so3_pair(293, points=20_000, light=True)
    for p in (hidden, seen):
        assert two_view_consistency(p, p.T_target_source) >= INDISTINGUISHABLE
    assert part_symmetry(hidden, about_bore(hidden, -90.0)) < 0.95  # not a symmetry of the part ...
    assert two_view_consistency(hidden, about_bore(hidden, -90.0)) >= INDISTINGUISHABLE  # ... yet unseen by both
    assert two_view_consistency(seen, about_bore(seen, 45.0)) < 0.995
    tipped = se3.make_T(se3.rotation_about_axis([1.0, 0.0, 0.0], 30.0), None) @ hidden.T_target_source
    assert two_view_consistency(hidden, tipped) < 0.9
