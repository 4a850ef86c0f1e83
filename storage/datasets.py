"""Synthetic datasets on disk: DIR/manifest.json, DIR/pairs.json, the views and meshes, the production inbox.

Layout (paths in the JSON files are relative to DIR):
  DIR/parts/<part_id>/mesh.ply            the part (watertight, mm, part frame)
  DIR/parts/<part_id>/view-<k>.ply        scan k, points in the SENSOR frame (mm, float64)
  DIR/manifest.json                       {"format", "config", "split": {"train": [...], "test": [...]}, "parts": [
                                            {"part_id", "family", "split", "mesh", "params", "T_world_part",
                                             "T_tcp_sensor", "views": [{"file", "T_world_sensor", "n_points"}]}]}
  DIR/pairs.json                          [{"id", "source", "target", "T_target_source", "overlap", "part_id",
                                            "family", "split"}]   (what `medpnet register --pairs` reads)
  DIR/inbox/YYYY-MM-DD/<serial>/view-<k>.ply, view-<k>.pose.json, truth.json   (with --inbox)
Transforms are 4x4 row-major nested lists. Every file is written atomically.
"""

from __future__ import annotations

import json
import os
import shutil
from datetime import UTC, date, datetime
from pathlib import Path

import numpy as np

from registration import se3
from registration.synthetic.dataset import SynthPart
from storage.clouds import InputError, atomic_path, write_mesh, write_points

MANIFEST = "manifest.json"
PAIRS = "pairs.json"
FORMAT = "medpnet-synth/1"


def _write_json(path: Path, data) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=1))
    return path


def _read_json(path: Path):
    if not path.is_file():
        raise InputError(path, "no such file")
    try:
        return json.loads(path.read_text())
    except ValueError as e:
        raise InputError(path, f"not valid JSON ({e})") from None


def _json_params(params: dict) -> dict:
    out = {}
    for k, v in params.items():
        if isinstance(v, np.generic):
            v = v.item()
        out[k] = v
    return out


def write_part(root: str | os.PathLike, sp: SynthPart) -> tuple[dict, list[dict]]:
    """Write one part's mesh and views under root/parts/<part_id>/; return its manifest entry and pair rows."""
    root = Path(root)
    rel = Path("parts") / sp.part_id
    write_mesh(root / rel / "mesh.ply", sp.part.vertices, sp.part.triangles)
    views = []
    for k, v in enumerate(sp.views):
        f = rel / f"view-{k}.ply"
        write_points(root / f, v.view.points)
        views.append(
            {"file": f.as_posix(), "T_world_sensor": se3.as_list(v.view.T_world_sensor), "n_points": len(v.view.points)}
        )
    entry = {
        "part_id": sp.part_id,
        "family": sp.part.family,
        "split": sp.split,
        "mesh": (rel / "mesh.ply").as_posix(),
        "params": _json_params(sp.part.params),
        "T_world_part": se3.as_list(sp.T_world_part),
        "T_tcp_sensor": se3.as_list(sp.T_tcp_sensor),
        "views": views,
    }
    pairs = [
        {
            "id": f"{sp.part_id}/{p.target}-{p.source}",
            "source": views[p.source]["file"],
            "target": views[p.target]["file"],
            "T_target_source": se3.as_list(p.T_target_source),
            "overlap": float(p.overlap),
            "part_id": sp.part_id,
            "family": sp.part.family,
            "split": sp.split,
        }
        for p in sp.pairs
    ]
    return entry, pairs


def write_index(root: str | os.PathLike, config_json: dict, entries: list[dict], pairs: list[dict]) -> None:
    """Write manifest.json and pairs.json (after the parts, so a crash never leaves an index to missing files)."""
    root = Path(root)
    split = {s: [e["part_id"] for e in entries if e["split"] == s] for s in ("train", "test")}
    manifest = {"format": FORMAT, "config": config_json, "split": split, "parts": entries}
    _write_json(root / MANIFEST, manifest)
    _write_json(root / PAIRS, pairs)


def read_manifest(root: str | os.PathLike) -> dict:
    """manifest.json with its transforms as 4x4 arrays and file paths made absolute."""
    root = Path(root)
    m = _read_json(root / MANIFEST)
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise InputError(root / MANIFEST, f"not a {FORMAT} manifest")
    for e in m["parts"]:
        e["mesh"] = str(root / e["mesh"])
        for k in ("T_world_part", "T_tcp_sensor"):
            e[k] = se3.from_list(e[k])
        for v in e["views"]:
            v["file"] = str(root / v["file"])
            v["T_world_sensor"] = se3.from_list(v["T_world_sensor"])
    return m


def read_pairs(path: str | os.PathLike) -> list[dict]:
    """A pairs file (or a dataset folder holding pairs.json): paths made absolute, T_target_source as arrays."""
    path = Path(path)
    if path.is_dir():
        path = path / PAIRS
    rows = _read_json(path)
    if not isinstance(rows, list):
        raise InputError(path, "expected a JSON list of pairs")
    out = []
    for i, r in enumerate(rows):
        if not isinstance(r, dict) or not {"id", "source", "target"} <= set(r):
            raise InputError(path, f"pair {i} needs 'id', 'source' and 'target'")
        r = dict(r)
        for k in ("source", "target"):
            p = Path(r[k])
            r[k] = str(p if p.is_absolute() else path.parent / p)
        if "T_target_source" in r:
            r["T_target_source"] = se3.from_list(r["T_target_source"])
        out.append(r)
    return out


def stamp_base_ns(day: date) -> int:
    """06:00 UTC on the scan date: the first scan of the shift."""
    return int(datetime(day.year, day.month, day.day, 6, tzinfo=UTC).timestamp() * 1e9)


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(dst) as tmp:
        tmp.unlink()
        try:
            os.link(src, tmp)  # same bytes as the dataset's view: no second copy on disk
        except OSError:
            shutil.copyfile(src, tmp)


def write_inbox_part(inbox: str | os.PathLike, day: date | str, sp: SynthPart, station: str, views_root=None) -> Path:
    """inbox/YYYY-MM-DD/<serial>/: view-<k>.ply (sensor frame), view-<k>.pose.json (robot pose), truth.json."""
    day = date.fromisoformat(day) if isinstance(day, str) else day
    d = Path(inbox) / day.isoformat() / sp.part_id
    for k, v in enumerate(sp.views):
        ply = d / f"view-{k}.ply"
        existing = Path(views_root) / "parts" / sp.part_id / f"view-{k}.ply" if views_root else None
        if existing is not None and existing.is_file():
            _link_or_copy(existing, ply)
        else:
            write_points(ply, v.view.points)
        pose = {
            "part_serial": sp.part_id,
            "station": station,
            "family": sp.part.family,
            "view": k,
            "stamp_ns": int(v.stamp_ns),
            "T_world_tcp": se3.as_list(v.T_world_tcp),
            "T_tcp_sensor": se3.as_list(sp.T_tcp_sensor),
        }
        _write_json(d / f"view-{k}.pose.json", pose)
    _write_json(d / "truth.json", {"T_world_sensor": [se3.as_list(v.view.T_world_sensor) for v in sp.views]})
    return d


# --- the contact sheet: every family rendered offscreen ------------------------------------------------------


def write_inbox_day(
    inbox: str | os.PathLike,
    day: date,
    n_parts: int,
    n_views: int,
    seed: int,
    n_points: int,
    noise_mm: float = 0.05,
    station: str | None = None,
) -> list[str]:
    """Generate one production day of scans into the inbox layout; returns the part serials."""
    from registration.synthetic.config import ScannerConfig, SynthConfig
    from registration.synthetic.dataset import synth_part

    # Seeded by the day too, so each day holds new scans (the same bytes would be skipped as done).
    cfg = SynthConfig(
        parts=n_parts,
        views=n_views,
        seed=seed * 100_000 + day.toordinal() % 100_000,
        scanner=ScannerConfig(n_points=n_points, noise_mm=noise_mm),
    )
    serials = []
    for i in range(n_parts):
        sp = synth_part(cfg, i, base_stamp_ns=stamp_base_ns(day))
        write_inbox_part(inbox, day, sp, station=station or cfg.station)
        serials.append(sp.part_id)
    return serials


def _render_tiles(items, width: int, height: int) -> list[np.ndarray]:
    """Render (kind, geometry arrays) items with one Open3D offscreen renderer; RGB uint8 images."""
    import open3d as o3d
    from open3d.visualization import rendering

    r = rendering.OffscreenRenderer(width, height)
    r.scene.set_background([1.0, 1.0, 1.0, 1.0])
    r.scene.view.set_post_processing(False)  # no tone mapping: true colours
    images = []
    light = np.array([0.45, -0.35, 0.82]) / np.linalg.norm([0.45, -0.35, 0.82])
    for kind, data in items:
        r.scene.clear_geometry()
        mat = rendering.MaterialRecord()
        # Unlit with baked flat Lambert shading: software Vulkan (llvmpipe) renders lit scenes many times slower.
        mat.shader = "defaultUnlit"
        if kind == "mesh":
            vertices, triangles = data
            corners = vertices[triangles].reshape(-1, 3)  # unshared corners, so each facet is shaded flat
            fn = np.cross(
                vertices[triangles[:, 1]] - vertices[triangles[:, 0]],
                vertices[triangles[:, 2]] - vertices[triangles[:, 0]],
            )
            fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
            shade = 0.35 + 0.65 * np.clip(fn @ light, 0.0, 1.0)
            colors = np.repeat(shade[:, None] * np.array([[0.70, 0.72, 0.76]]), 3, axis=0)  # cast aluminium
            geom = o3d.geometry.TriangleMesh(
                o3d.utility.Vector3dVector(corners),
                o3d.utility.Vector3iVector(np.arange(len(corners), dtype=np.int32).reshape(-1, 3)),
            )
            geom.vertex_colors = o3d.utility.Vector3dVector(colors)
            pts = vertices
        else:
            pts, colors = data
            geom = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
            geom.colors = o3d.utility.Vector3dVector(colors)
            mat.point_size = 1.5
        r.scene.add_geometry("g", geom, mat)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        centre, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo)) / 2
        eye = centre + radius * 2.6 * np.array([1.0, -1.25, 0.95]) / np.linalg.norm([1.0, -1.25, 0.95])
        r.setup_camera(40.0, centre.astype(np.float32), eye.astype(np.float32), np.array([0, 0, 1], np.float32))
        images.append(np.asarray(r.render_to_image()).copy())
    del r
    return images


def _camera(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo)) / 2
    direction = np.array([1.0, -1.25, 0.95]) / np.linalg.norm([1.0, -1.25, 0.95])
    return centre, centre + radius * 2.9 * direction, radius


def _raycast_tiles(items, width: int, height: int) -> list[np.ndarray]:
    """Render items with Open3D's ray caster: flat Lambert shading for meshes, z-buffered splats for scans."""
    import open3d as o3d

    images = []
    light = np.array([0.45, -0.35, 0.82]) / np.linalg.norm([0.45, -0.35, 0.82])
    for kind, data in items:
        img = np.ones((height, width, 3))
        if kind == "mesh":
            vertices, triangles = data
            centre, eye, _ = _camera(vertices)
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32))
            )
            rays = scene.create_rays_pinhole(40.0, centre.tolist(), eye.tolist(), [0.0, 0.0, 1.0], width, height)
            hit = scene.cast_rays(rays)
            t = hit["t_hit"].numpy()
            n = hit["primitive_normals"].numpy()
            d = rays.numpy()[..., 3:]
            ok = np.isfinite(t)
            n = n * -np.sign(np.sum(n * d, axis=-1, keepdims=True))  # the side facing the camera
            shade = 0.3 + 0.55 * np.clip(n @ light, 0, 1) + 0.15 * np.abs(np.sum(n * d, axis=-1))
            img[ok] = shade[ok, None] * np.array([0.72, 0.74, 0.78])  # cast aluminium
            img = img[::-1]  # the pinhole rays run bottom-up; images run top-down
        else:
            pts, colors = data
            centre, eye, _ = _camera(pts)
            z = (centre - eye) / np.linalg.norm(centre - eye)
            x = np.cross(z, [0.0, 0.0, 1.0])
            x /= np.linalg.norm(x)
            y = np.cross(z, x)
            rel = pts - eye
            depth = rel @ z
            f = 0.5 * height / np.tan(np.radians(20.0))
            u = np.round(width / 2 + f * (rel @ x) / depth).astype(int)
            v = np.round(height / 2 + f * (rel @ y) / depth).astype(int)
            inside = (u >= 0) & (u < width - 1) & (v >= 0) & (v < height - 1) & (depth > 0)
            order = np.argsort(-depth[inside])  # far first, so near points overwrite
            uu, vv, cc = u[inside][order], v[inside][order], colors[inside][order]
            for du in (0, 1):  # 2x2 splats
                for dv in (0, 1):
                    img[vv + dv, uu + du] = cc
        images.append((np.clip(img, 0, 1) * 255).astype(np.uint8))
    return images


def render_contact_sheet(
    path: str | os.PathLike, seeds: int = 2, first_seed: int = 0, tile_px=(420, 320), renderer: str = "raycast"
) -> Path:
    """PNG of every family: `seeds` rows of meshes, then one row of a simulated scan of the first part.

    renderer "raycast" (Open3D RaycastingScene, about 0.1 s a tile) or "filament" (OffscreenRenderer on
    Vulkan; on llvmpipe on a loaded 2-core machine it measured about a minute a tile).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from registration.synthetic import FAMILIES, ScannerConfig, make_part, scan_views

    items, titles = [], []
    for row in range(seeds):
        for fam in FAMILIES:
            part = make_part(fam, first_seed + row)
            items.append(("mesh", (part.vertices, part.triangles)))
            p = part.params
            titles.append(f"{fam}  seed {first_seed + row}\n{p['size_mm']:.0f} mm, genus {p['genus']}")
    for fam in FAMILIES:
        part = make_part(fam, first_seed)
        view = scan_views(part, 1, ScannerConfig(n_points=40_000, noise_mm=0.05), np.random.default_rng(0))[0]
        world = se3.apply(view.T_world_sensor, view.points)
        rng_mm = np.linalg.norm(view.points, axis=1)
        shade = (rng_mm - rng_mm.min()) / max(np.ptp(rng_mm), 1e-9)
        colors = plt.get_cmap("viridis")(shade)[:, :3]
        items.append(("cloud", (world, colors)))
        titles.append(f"{fam}: one scan\n{len(view.points)} points, coloured by range")
    images = (_raycast_tiles if renderer == "raycast" else _render_tiles)(items, *tile_px)
    cols = len(FAMILIES)
    rows = len(images) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(cols * tile_px[0] / 100, rows * tile_px[1] / 100 + 0.6), dpi=100)
    for ax, img, title in zip(np.atleast_1d(axes).ravel(), images, titles, strict=True):
        ax.imshow(img)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.suptitle("medpnet synthetic die-cast families (manifold3d CSG) and simulated laser scans", fontsize=12)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path
