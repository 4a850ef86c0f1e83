"""Per-pair preview PNGs: before and after alignment, and the aligned source coloured by residual (mm).

Open3D's offscreen renderer (Filament on Mesa's Vulkan llvmpipe here: `libvulkan1 mesa-vulkan-drivers`)
draws the clouds; matplotlib lays the three panels out and adds the colour bar. The result is PNG bytes,
which storage.mcap_archive stores as an attachment and the caller writes next to the result archive.
"""

from __future__ import annotations

import io
import os
import threading
from pathlib import Path

import numpy as np
from pydantic import Field

from registration import se3
from registration.config import Config
from registration.preprocess import as_points, knn_index, nearest

SOURCE_RGB = (0.93, 0.45, 0.10)  # orange
TARGET_RGB = (0.15, 0.40, 0.80)  # blue
OUTSIDE_RGB = (0.78, 0.78, 0.78)  # light grey: aligned source points outside the overlap
BACKGROUND_RGB = (1.0, 1.0, 1.0)


class PreviewConfig(Config):
    """How a pair preview looks."""

    width_px: int = Field(480, ge=64, le=4096, description="width of each of the three panels")
    height_px: int = Field(360, ge=64, le=4096, description="height of each panel")
    point_size_px: float = Field(2.0, gt=0, description="rendered point size")
    max_points: int = Field(60_000, ge=100, description="each cloud is subsampled to at most this many points")
    residual_max_mm: float | None = Field(
        None, gt=0, description="top of the colour scale; None = the 95th percentile of the overlap's residuals"
    )
    outside_mm: float | None = Field(
        None,
        gt=0,
        description="source points farther than this from any target point are drawn grey (outside the overlap); "
        "None = 5 x the median distance",
    )
    max_residual_points: int = Field(1_000_000, ge=100, description="target points the residuals are measured against")
    normal_k: int = Field(16, ge=3, description="neighbours for the target normals of the point-to-plane residual")
    colormap: str = Field("viridis", description="matplotlib colour map for the residuals")
    view_direction: tuple[float, float, float] | None = Field(
        None, description="camera sits along this direction from the scene; None = face-on to the target, tilted"
    )
    seed: int = Field(0, description="seed for the subsampling, so previews are reproducible")


# Filament engines are costly to create (about 1 s) and Open3D is fragile when many are created and
# destroyed in one process, so one renderer per panel size is kept for the life of the process.
_RENDERERS: dict[tuple[int, int], object] = {}
_LOCK = threading.Lock()


def _renderer(width: int, height: int):
    from open3d.visualization import rendering

    key = (width, height)
    if key not in _RENDERERS:
        r = rendering.OffscreenRenderer(width, height)
        # Post-processing (tone mapping) tints the background and the flat colours: off for true colours.
        r.scene.view.set_post_processing(False)
        r.scene.set_background([*BACKGROUND_RGB, 1.0])
        _RENDERERS[key] = r
    return _RENDERERS[key]


def _subsample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Row indices of at most n points (all of them, in order, when there are fewer)."""
    if len(points) <= n:
        return np.arange(len(points))
    return np.sort(rng.choice(len(points), n, replace=False))


def point_to_plane_residuals_mm(points: np.ndarray, target: np.ndarray, k: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """(signed distance to the target's local tangent plane, distance to the nearest target point), both mm.

    The plane distance is what a quality engineer means by "how far off the surface": the point-to-point
    distance also counts the scanner's sampling spacing (about 1 mm on a large part), which hides a 0.01 mm fit.
    Normals are the PCA of the k nearest target points around each nearest target point.
    """
    index = knn_index(target)
    idx, d2 = nearest(index, points)
    idx, dist = idx[:, 0], np.sqrt(d2[:, 0])
    used, inverse = np.unique(idx, return_inverse=True)
    nb, _ = nearest(index, target[used], k)
    P = target[nb]
    P = P - P.mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("mki,mkj->mij", P, P))
    normals = vecs[:, :, 0][inverse]
    plane = np.einsum("ij,ij->i", points - target[idx], normals)
    return plane, dist


def _view(target: np.ndarray, config: PreviewConfig) -> tuple[np.ndarray, np.ndarray]:
    """(direction toward the camera, up) shared by all panels so they compare."""
    if config.view_direction is not None:
        direction = np.asarray(config.view_direction, dtype=np.float64)
    else:
        # A scan is mostly a surface seen from one side: look along its least-spread axis (face-on), tilted
        # a little along the other two so depth still shows.
        centred = target - target.mean(axis=0)
        _, vecs = np.linalg.eigh(centred.T @ centred)
        e0, e1, e2 = vecs[:, 0], vecs[:, 1], vecs[:, 2]
        e0 = e0 if e0[2] >= 0 else -e0  # from above when it is ambiguous
        direction = e0 + 0.35 * e1 + 0.25 * e2
    direction = direction / np.linalg.norm(direction)
    up = np.array([0.0, 0.0, 1.0])
    if abs(direction @ up) > 0.95:
        up = np.array([0.0, 1.0, 0.0])
    return direction, up


def _render(
    clouds: list[tuple[np.ndarray, np.ndarray]], direction: np.ndarray, up: np.ndarray, config: PreviewConfig
) -> np.ndarray:
    """Render (points, per-point RGB) clouds with a camera that frames all of them; (H, W, 3) uint8."""
    import open3d as o3d
    from open3d.visualization import rendering

    r = _renderer(config.width_px, config.height_px)
    r.scene.clear_geometry()
    material = rendering.MaterialRecord()
    material.shader = "defaultUnlit"
    material.point_size = float(config.point_size_px)
    for i, (points, colors) in enumerate(clouds):
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        pcd.colors = o3d.utility.Vector3dVector(np.clip(colors, 0.0, 1.0))
        r.scene.add_geometry(f"cloud{i}", pcd, material)
    everything = np.vstack([p for p, _ in clouds])
    # Camera basis, then the closest distance at which every point is inside both fields of view.
    right = np.cross(-direction, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, -direction)
    rel = everything - everything.mean(axis=0)
    u, v = rel @ right, rel @ true_up
    center = everything.mean(axis=0) + right * (u.max() + u.min()) / 2 + true_up * (v.max() + v.min()) / 2
    rel = everything - center
    u, v, w = rel @ right, rel @ true_up, rel @ direction
    fov_deg = 35.0
    tan_y = np.tan(np.radians(fov_deg) / 2.0)
    tan_x = tan_y * config.width_px / config.height_px
    margin = 1.08
    distance = float(np.max(w + margin * np.maximum(np.abs(u) / tan_x, np.abs(v) / tan_y)))
    distance = max(distance, float(np.max(w)) + 1e-3, 1e-3)
    eye = center + direction * distance
    r.setup_camera(fov_deg, center.astype(np.float32), eye.astype(np.float32), true_up.astype(np.float32))
    return np.asarray(r.render_to_image()).copy()


def render_preview(
    source: np.ndarray,
    target: np.ndarray,
    T_target_source: np.ndarray,
    residuals: np.ndarray | None = None,
    out_png: str | os.PathLike | None = None,
    config: PreviewConfig | None = None,
    title: str | None = None,
) -> bytes:
    """PNG bytes of three panels: before (source as given), after (source mapped by T), residual (mm) with a colour bar.

    `residuals` are per source point (same rows as `source`), e.g. from the result archive; without them the
    distance of each aligned source point to its nearest target point is used. With `out_png` the PNG is
    also written there atomically.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import colors as mcolors

    config = config or PreviewConfig()
    source = as_points(source, "source", min_points=1)
    target = as_points(target, "target", min_points=1)
    T = np.asarray(T_target_source, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"T_target_source: expected a finite 4x4 matrix, got shape {T.shape}")
    if residuals is not None:
        residuals = np.asarray(residuals, dtype=np.float64).reshape(-1)
        if len(residuals) != len(source):
            raise ValueError(f"residuals: {len(residuals)} values for {len(source)} source points")

    rng = np.random.default_rng(config.seed)
    i_src = _subsample(source, config.max_points, rng)
    i_tgt = _subsample(target, config.max_points, rng)
    src, tgt = source[i_src], target[i_tgt]
    aligned = se3.apply(T, src)
    # Against the full target (up to a cap): the subsample's wider spacing would read as residual.
    tgt_full = (
        target
        if len(target) <= config.max_residual_points
        else target[_subsample(target, config.max_residual_points, rng)]
    )
    plane, dist = point_to_plane_residuals_mm(aligned, tgt_full, config.normal_k)
    res = np.abs(residuals[i_src]) if residuals is not None else np.abs(plane)
    res = np.where(np.isfinite(res), res, np.nanmax(np.where(np.isfinite(res), res, 0.0)))
    # Source points with no counterpart in the target (partial overlap) would swamp the colour scale: grey.
    outside_mm = config.outside_mm or max(5.0 * float(np.median(dist)), 1e-6)
    inside = dist <= outside_mm
    if not inside.any():
        inside = np.ones(len(res), dtype=bool)
    vmax = config.residual_max_mm or max(float(np.percentile(res[inside], 95)), 1e-6)
    cmap = matplotlib.colormaps[config.colormap]
    norm = mcolors.Normalize(vmin=0.0, vmax=vmax)
    res_rgb = cmap(norm(res))[:, :3]
    res_rgb[~inside] = OUTSIDE_RGB

    def solid(points, rgb):
        return points, np.tile(np.asarray(rgb, dtype=np.float64), (len(points), 1))

    direction, up = _view(tgt, config)
    with _LOCK:
        before = _render([solid(tgt, TARGET_RGB), solid(src, SOURCE_RGB)], direction, up, config)
        after = _render([solid(tgt, TARGET_RGB), solid(aligned, SOURCE_RGB)], direction, up, config)
        coloured = _render([(aligned, res_rgb)], direction, up, config)

    dpi = 100
    w_in, h_in = 3 * config.width_px / dpi, config.height_px / dpi + 0.9
    fig, axes = plt.subplots(1, 3, figsize=(w_in + 0.9, h_in), dpi=dpi, layout="constrained")
    panels = [
        (before, "before: source as given"),
        (after, "after: source mapped by T_target_source"),
        (coloured, "aligned source, residual to target"),
    ]
    for ax, (img, label) in zip(axes, panels, strict=True):
        ax.imshow(img)
        ax.set_title(label, fontsize=10)
        ax.set_axis_off()
    handles = [
        plt.Line2D([], [], ls="", marker="o", color=TARGET_RGB, label=f"target ({len(target):,} pts)"),
        plt.Line2D([], [], ls="", marker="o", color=SOURCE_RGB, label=f"source ({len(source):,} pts)"),
    ]
    axes[0].legend(handles=handles, loc="upper left", bbox_to_anchor=(0, 0), ncols=2, fontsize=8, frameon=False)
    outside_handle = plt.Line2D(
        [], [], ls="", marker="o", color=OUTSIDE_RGB, label=f"outside overlap (> {outside_mm:.3g} mm)"
    )
    axes[2].legend(handles=[outside_handle], loc="upper left", bbox_to_anchor=(0, 0), fontsize=8, frameon=False)
    bar = fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), ax=axes[2], extend="max", shrink=0.85)
    kind = "residual" if residuals is not None else "point-to-plane residual"
    bar.set_label(f"{kind} (mm)")
    rms = float(np.sqrt(np.mean(res[inside] ** 2)))
    default_title = (
        f"{kind} RMSE {rms:.4f} mm over the overlap ({inside.mean():.0%} of {len(res):,} source points), "
        f"median {float(np.median(res[inside])):.4f} mm"
    )
    fig.suptitle(title or default_title, fontsize=11)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, facecolor="white")
    plt.close(fig)
    png = buf.getvalue()
    if out_png is not None:
        from storage.clouds import atomic_path

        with atomic_path(out_png) as tmp:
            Path(tmp).write_bytes(png)
            Path(tmp).chmod(0o644)  # mkstemp makes it private; a preview is for everyone to look at
    return png


def preview_path(archive_path: str | os.PathLike) -> Path:
    """Where a pair's preview lives: next to its result archive, same stem, `.png`."""
    return Path(archive_path).with_suffix(".png")


def render_archive_preview(
    archive_path: str | os.PathLike, out_png: str | os.PathLike | None = None, config: PreviewConfig | None = None
) -> bytes:
    """The preview of a result archive from what it stores: the aligned source, the target, the transform."""
    from storage import mcap_archive

    archive = mcap_archive.read_result_archive(archive_path)
    if archive.result is None or archive.aligned_source is None or archive.target is None:
        raise mcap_archive.ArchiveError(archive_path, "needs the result, the residual cloud and the target to preview")
    T = archive.result.T_target_source
    # The archive keeps the source aligned; map it back to its own frame for the "before" panel.
    source = se3.apply(se3.invert(T), np.asarray(archive.aligned_source, dtype=np.float64))
    # The archive's residual field is the nearest-point distance; the preview shows point-to-plane (see above).
    return render_preview(source, archive.target, T, out_png=out_png, config=config)
