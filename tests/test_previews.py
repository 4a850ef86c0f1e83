import io

import matplotlib.image
import numpy as np
import open3d as o3d
import pytest

from registration import se3
from storage import previews


@pytest.fixture(scope="module")
def pair():
    # A box with a boss, two overlapping views; the source lives in its own frame.
    mesh = o3d.geometry.TriangleMesh.create_box(200.0, 120.0, 60.0) + o3d.geometry.TriangleMesh.create_cylinder(
        25.0, 50.0
    ).translate((60.0, 60.0, 80.0))
    o3d.utility.random.seed(0)
    points = np.asarray(mesh.sample_points_uniformly(8000).points)
    T_gt = se3.make_T(se3.rot_z(20.0), np.array([30.0, -20.0, 10.0]))
    source = se3.apply(se3.invert(T_gt), points[points[:, 0] > 30.0])
    return source, points[points[:, 0] < 170.0], T_gt


def _panels(png: bytes) -> list[np.ndarray]:
    img = matplotlib.image.imread(io.BytesIO(png), format="png")[..., :3]
    h, w = img.shape[:2]
    # Three panels side by side (the colour bar sits right of the third); skip the title rows.
    return [img[h // 8 : h - h // 10, i * w // 3 : (i + 1) * w // 3] for i in range(3)]


CONFIG = previews.PreviewConfig(width_px=240, height_px=180, residual_max_mm=2.0, outside_mm=8.0)


@pytest.fixture(scope="module")
def rendered(pair, tmp_path_factory):
    # Rendered once for the module: a frame costs seconds on a software Vulkan device.
    source, target, T_gt = pair
    out = tmp_path_factory.mktemp("previews") / "pair.png"
    good = previews.render_preview(source, target, T_gt, out_png=out, config=CONFIG)
    bad = previews.render_preview(source, target, T_gt @ se3.make_T(se3.rot_x(1.5)), config=CONFIG)
    return out, good, bad


def test_preview_png_is_written_and_not_blank(rendered):
    out, png, _ = rendered
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and out.read_bytes() == png
    panels = _panels(png)
    for panel in panels:
        drawn = (np.abs(panel - 1.0) > 0.05).any(axis=2)  # pixels that are not the white background
        assert drawn.mean() > 0.05
    # Before and after alignment must show different pictures.
    assert np.abs(panels[0] - panels[1]).mean() > 0.01


def test_residual_colours_follow_the_alignment_error(rendered):
    _, good, bad = rendered

    # viridis: small residuals are dark purple (low green), large ones yellow (high green).
    def green(png):
        panel = _panels(png)[2]
        coloured = (np.abs(panel - 1.0) > 0.05).any(axis=2) & (np.ptp(panel, axis=2) > 0.1)  # not white, not grey
        return float(panel[..., 1][coloured].mean())

    assert green(bad) > green(good) + 0.1


def test_bad_input_names_the_argument(pair):
    source, target, T_gt = pair
    with pytest.raises(ValueError, match="source"):
        previews.render_preview(np.zeros((0, 3)), target, T_gt)
    with pytest.raises(ValueError, match="residuals"):
        previews.render_preview(source, target, T_gt, residuals=np.zeros(3))
    with pytest.raises(ValueError, match="T_target_source"):
        previews.render_preview(source, target, np.eye(3))


def test_preview_path_sits_next_to_the_archive(tmp_path):
    assert previews.preview_path(tmp_path / "pairs" / "p0001.mcap") == tmp_path / "pairs" / "p0001.png"


def test_preview_travels_in_the_result_archive_and_renders_from_it(pair, rendered, tmp_path):
    from typer.testing import CliRunner

    from medpnet.cli import app
    from registration.results import RegistrationResult, StageResult
    from storage import mcap_archive

    source, target, T_gt = pair
    _, png, _ = rendered
    fused = StageResult("fused", T_gt, fitness=1.0, rmse_mm=0.0, converged=True)
    result = RegistrationResult(T_gt, fitness=1.0, rmse_mm=0.0, seconds=1.0, stages={"fused": fused})
    archive = mcap_archive.write_result_archive(
        tmp_path / "p0001.mcap", result, source, target, {}, attachments={"preview.png": png}
    )
    assert mcap_archive.read_result_archive(archive).attachments["preview.png"] == png

    cli = CliRunner().invoke(app, ["preview", str(archive), "--width", "240", "--height", "180"])
    assert cli.exit_code == 0, cli.output
    again = previews.preview_path(archive).read_bytes()
    for panel in _panels(again):
        assert (np.abs(panel - 1.0) > 0.05).any(axis=2).mean() > 0.05
    bad = CliRunner().invoke(app, ["preview", str(tmp_path / "missing.mcap")])
    assert bad.exit_code == 2 and "missing.mcap" in bad.output


def test_point_to_plane_residual_ignores_the_sampling_spacing():
    # A flat target sampled every 1 mm; query points 0.01 mm above it, between the samples.
    g = np.arange(0.0, 50.0, 1.0)
    target = np.stack([*np.meshgrid(g, g, indexing="ij"), np.zeros((50, 50))], axis=-1).reshape(-1, 3)
    rng = np.random.default_rng(0)
    query = np.column_stack([rng.uniform(5, 45, (200, 2)), np.full(200, 0.01)])
    plane, dist = previews.point_to_plane_residuals_mm(query, target)
    assert np.allclose(np.abs(plane), 0.01, atol=1e-9)
    assert np.median(dist) > 0.2  # what a nearest-point residual would have shown
