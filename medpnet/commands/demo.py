"""`medpnet demo`: the README's main job on embedded defaults."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def demo(
    workdir: Path = typer.Option(Path("medpnet-demo"), "--workdir", help="Folder for the demo's data and results."),
    seed: int = typer.Option(0, help="Seed for the generated part and views."),
):
    """Generate two views of a part, register them, and print the result against ground truth."""
    import numpy as np
    import open3d as o3d

    from registration import metrics, se3
    from storage import clouds

    rng = np.random.default_rng(seed)
    # A part-like shape from Open3D primitives (the die-cast generator replaces this once it lands).
    body = o3d.geometry.TriangleMesh.create_box(200.0, 120.0, 60.0)
    boss = o3d.geometry.TriangleMesh.create_cylinder(25.0, 50.0).translate((60.0, 60.0, 80.0))
    rib = o3d.geometry.TriangleMesh.create_box(10.0, 120.0, 40.0).translate((150.0, 0.0, 60.0))
    mesh = body + boss + rib
    o3d.utility.random.seed(seed)
    points = np.asarray(mesh.sample_points_uniformly(60000).points)
    view_a = points[points[:, 0] < 170.0]
    view_b = points[points[:, 0] > 30.0]
    T_gt = se3.make_T(se3.random_rotation_per_axis(rng, 10.0), rng.uniform(-20, 20, 3))
    source = se3.apply(se3.invert(T_gt), view_b)  # source lives in its own frame; T_gt maps it onto view_a

    workdir.mkdir(parents=True, exist_ok=True)
    clouds.write_points(workdir / "source.ply", source)
    clouds.write_points(workdir / "target.ply", view_a)

    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(clouds.read_points(workdir / "source.ply")))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(clouds.read_points(workdir / "target.ply")))
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=6.0, max_nn=30))
    T = np.eye(4)
    for dist in (40.0, 10.0, 2.0):
        T = o3d.pipelines.registration.registration_icp(
            src, tgt, dist, T, o3d.pipelines.registration.TransformationEstimationPointToPlane()
        ).transformation
    result = {
        "T_target_source": se3.as_list(T),
        "rotation_error_deg": metrics.rotation_error_deg(T, T_gt),
        "translation_error_mm": metrics.translation_error_mm(T, T_gt),
        "gt_point_rmse_mm": metrics.gt_point_rmse_mm(source, T, T_gt),
    }
    (workdir / "result.json").write_text(json.dumps(result, indent=2))
    typer.echo(json.dumps({k: v for k, v in result.items() if k != "T_target_source"}, indent=2))
    typer.echo(f"wrote {workdir / 'result.json'}")


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)
