"""Table 4: every stage and the whole MEDPNet vs Open3D's FPFH + RANSAC + ICP, clean and noisy; the fusion ablation.

Pairs follow the Table 1 protocol (each Euler angle U[0, 60 deg], translation U[-150, 150] mm per axis) on generated
die-cast parts. Rows:
  dcp_v2, efficient_dcp   the coarse network alone (dot-product vs efficient attention), no classical hypothesis
  icp, ndt, mdr           the fine channels alone from the identity (no coarse stage), mdr = ICP || NDT + fusion
  medpnet                 the whole pipeline (coarse -> ICP || NDT -> fusion), models loaded once
  open3d_fpfh_ransac_icp  the peer: FPFH + RANSAC on a voxel grid, then point-to-plane ICP at full resolution
Errors: rotation RMSE (deg, geodesic), ground-truth point RMSE (mm, on the noise-free source rows), recall
(rotation <= 1 deg and GT point RMSE <= 1 mm), seconds per pair. The ablation compares, per pair of the medpnet
run, the fused stage with each channel (GT point RMSE), and the end-to-end time is measured on 200k-point pairs.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import open3d as o3d

from bench.common import RECALL_RMSE_MM, RECALL_ROT_DEG, machine, now_utc, write_results
from registration import metrics, se3
from registration.fusion import ACCURACY_SETTING, PICKING_REFEREE

ABLATION_TOL_MM = 0.001  # "at least as good": within a micrometre of the better channel
# The fusion's accuracy setting (registration.fusion.ACCURACY_SETTING, `medpnet register --accuracy`: the symmetric
# polish on every dense pair) is measured beside the default on the same channels. The default polishes one way, only
# where the channels disagree by more than 0.05 mm: that keeps the 2 s budget, the symmetric polish costs ~2 s more.
# The referee's speed end (registration.fusion.PICKING_REFEREE: a 50k sample that only picks among the candidates) is
# measured the same way, so what the default's adopting referee buys and costs is read off one run.
METHODS = ("dcp_v2", "efficient_dcp", "icp", "ndt", "mdr", "medpnet", "open3d_fpfh_ransac_icp")


def _pairs(n: int, noise_mm: float, n_points: int, seed0: int):
    from registration.synthetic import make_pair

    return [
        make_pair(
            seed0 + i,
            n_points=n_points,
            noise_mm=noise_mm,
            rotation="per_axis",
            max_rotation_deg=60.0,
            translation="uniform",
            max_translation_mm=150.0,
        )
        for i in range(n)
    ]


def open3d_fpfh_ransac_icp(source: np.ndarray, target: np.ndarray, seed: int = 0) -> np.ndarray:
    """The peer: Open3D's global pipeline as its tutorial builds it, voxel from the part size, then ICP."""
    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target))
    diag = float(np.linalg.norm(tgt.get_max_bound() - tgt.get_min_bound()))
    voxel = diag / 60.0
    feats = []
    downs = []
    for pc in (src, tgt):
        d = pc.voxel_down_sample(voxel)
        d.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        feats.append(reg.compute_fpfh_feature(d, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)))
        downs.append(d)
    o3d.utility.random.seed(seed)
    ransac = reg.registration_ransac_based_on_feature_matching(
        downs[0],
        downs[1],
        feats[0],
        feats[1],
        True,
        1.5 * voxel,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        reg.RANSACConvergenceCriteria(100000, 0.999),
    )
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel / 4, max_nn=30))
    T = ransac.transformation
    for dist in (2 * voxel, voxel / 2, voxel / 8):
        T = reg.registration_icp(
            src, tgt, dist, T, reg.TransformationEstimationPointToPlane(), reg.ICPConvergenceCriteria(max_iteration=30)
        ).transformation
    return np.asarray(T)


def _errors(pair, T: np.ndarray) -> dict:
    T_gt = pair.T_target_source
    pts = pair.clean_source if pair.clean_source is not None else pair.source
    ok = se3.is_rigid(T, 1e-4)
    return {
        "rot_deg": metrics.rotation_error_deg(T, T_gt) if ok else 180.0,
        "trans_mm": metrics.translation_error_mm(T, T_gt) if ok else float("inf"),
        "gt_rmse_mm": metrics.gt_point_rmse_mm(pts, T, T_gt) if ok else float("inf"),
    }


def _summarise(rows: list[dict]) -> dict:
    rot = np.array([r["rot_deg"] for r in rows])
    gt = np.array([r["gt_rmse_mm"] for r in rows])
    secs = np.array([r["seconds"] for r in rows])
    gt_f = np.where(np.isfinite(gt), gt, 1e6)
    ok = (rot <= RECALL_ROT_DEG) & (gt_f <= RECALL_RMSE_MM)
    return {
        "n": len(rows),
        "rotation_rmse_deg": float(np.sqrt(np.mean(rot**2))),
        "rotation_median_deg": float(np.median(rot)),
        "gt_point_rmse_mm": float(np.sqrt(np.mean(gt_f**2))),
        "gt_point_median_mm": float(np.median(gt_f)),
        "recall": float(np.mean(ok)),
        # Over the recalled pairs only (as registration benchmarks report RE/TE): one 180 deg flip otherwise sets
        # the whole RMSE, and says nothing of how accurate the pairs that did register are.
        "rotation_rmse_recalled_deg": float(np.sqrt(np.mean(rot[ok] ** 2))) if ok.any() else None,
        "gt_point_rmse_recalled_mm": float(np.sqrt(np.mean(gt_f[ok] ** 2))) if ok.any() else None,
        "failed_pairs": [int(i) for i in np.flatnonzero(~ok)],
        "seconds_mean": float(np.mean(secs)),
        "seconds_median": float(np.median(secs)),
        "seconds_max": float(np.max(secs)),
        **_flag_stats(rows, rot, gt_f, ok),
    }


def _flag_stats(rows: list[dict], rot: np.ndarray, gt: np.ndarray, ok: np.ndarray) -> dict:
    """For a method that flags ambiguous poses (MEDPNet's coarse stage): which pairs it flagged, how many of its
    failures it flagged, and the RMSE over the pairs it did not flag (what reaches a user unreviewed)."""
    if not rows or "flagged" not in rows[0]:
        return {}
    flagged = np.array([bool(r["flagged"]) for r in rows])
    clear = ~flagged
    return {
        "flagged_pairs": [int(i) for i in np.flatnonzero(flagged)],
        "failed_flagged": int((~ok & flagged).sum()),
        "rotation_rmse_unflagged_deg": float(np.sqrt(np.mean(rot[clear] ** 2))) if clear.any() else None,
        "gt_point_rmse_unflagged_mm": float(np.sqrt(np.mean(gt[clear] ** 2))) if clear.any() else None,
    }


def _common_recalled(rows: dict) -> dict:
    """MEDPNet vs the peer on the pairs both registered (recall): accuracy that a shared failure does not swamp."""
    med, peer = rows["medpnet"], rows["open3d_fpfh_ransac_icp"]

    def recalled(r):
        return r["rot_deg"] <= RECALL_ROT_DEG and r["gt_rmse_mm"] <= RECALL_RMSE_MM

    both = [i for i, (a, b) in enumerate(zip(med, peer, strict=True)) if recalled(a) and recalled(b)]
    if not both:
        return {"pairs": []}

    def rms(rs, key):
        return float(np.sqrt(np.mean([rs[i][key] ** 2 for i in both])))

    return {
        "pairs": both,
        "medpnet_rotation_rmse_deg": rms(med, "rot_deg"),
        "peer_rotation_rmse_deg": rms(peer, "rot_deg"),
        "medpnet_gt_point_rmse_mm": rms(med, "gt_rmse_mm"),
        "peer_gt_point_rmse_mm": rms(peer, "gt_rmse_mm"),
    }


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def _coarse_only(pair, config, models, attention: str):
    """The network alone, as Table 1 runs it: no verification ICP, no FPFH hypothesis, no prior."""
    model = models.coarse if attention == "efficient" else models.extra.get("dcp_v2")
    if model is None:
        return None
    c = config.coarse
    return model.predict(
        pair.source, pair.target, n_points=c.n_points, iterations=c.network_iterations, sampling=c.sampling
    )


def _dcp_v2_model():
    """A shipped dot-product (DCP-v2) coarse model, if the weights folder has one."""
    from registration.coarse import load_coarse_model
    from registration.fusion import WEIGHTS_DIR

    for path in sorted(WEIGHTS_DIR.glob("*.pt")):
        if path.name.startswith("fusion-"):
            continue
        try:
            model = load_coarse_model(path)
        except (ValueError, FileNotFoundError):
            continue
        if model.attention == "dot":
            return model
    return None


def run(quick: bool, out: Path, n_pairs: int | None = None, n_points: int | None = None) -> dict:
    """Run the table and write it to `out` (JSON); quick mode finishes in about two minutes."""
    from registration.channels import run_channels
    from registration.fusion import fuse_transforms
    from registration.pipeline import PipelineConfig, load_models, register

    n_pairs = n_pairs or (3 if quick else 32)
    # The full run uses scanner-like density: at 20k points a 500 mm part has ~5 mm spacing, and near-symmetric
    # pump bodies and flat covers become ambiguous (a 41 mm-off pose out-fitted the truth on one pair).
    n_points = n_points or (8000 if quick else 200_000)
    config = PipelineConfig()
    accuracy_fusion = config.accuracy().fusion
    settings = {"accuracy_setting": accuracy_fusion, "referee_pick": config.fusion.model_copy(update=PICKING_REFEREE)}
    models, load_s = _timed(lambda: load_models(config))
    dcp_v2 = _dcp_v2_model()
    if dcp_v2 is not None:
        models.extra["dcp_v2"] = dcp_v2

    conditions = {"clean": 0.0, "noisy": 0.1}
    table: dict[str, dict] = {}
    ablation: dict[str, list] = {}
    per_pair: dict[str, list] = {}
    for ci, (cond, noise) in enumerate(conditions.items()):
        pairs = _pairs(n_pairs, noise, n_points, seed0=10_000 * (ci + 1))
        rows: dict[str, list] = {m: [] for m in METHODS}
        abl = []
        for i, pair in enumerate(pairs):
            src, tgt = pair.source, pair.target
            res, s = _timed(lambda: register(src, tgt, config, models))  # noqa: B023
            # What a user sees as "to review": the coarse pose was not unique (a symmetric part, no prior), or the
            # target's sensor rules the final pose out.
            flagged = bool(res.review)
            rows["medpnet"].append(
                {**_errors(pair, res.T_target_source), "seconds": s, "error": res.error, "flagged": flagged}
            )
            e = {k: _errors(pair, res.stages[k].T_target_source)["gt_rmse_mm"] for k in ("icp", "ndt", "fused")}
            better = min(e["icp"], e["ndt"])
            # Other fusion settings on the same channels: what each changes, pair by pair, without rerunning them.
            other = {}
            for key, fusion in settings.items():
                alt, alt_s = _timed(
                    lambda: fuse_transforms(src, tgt, res.stages["icp"], res.stages["ndt"], fusion, models.fusion)  # noqa: B023
                )
                alt_err = _errors(pair, alt.T_target_source)
                other[key] = {
                    "fused_mm": alt_err["gt_rmse_mm"],
                    "rot_deg": alt_err["rot_deg"],
                    "fused_ge_better": bool(alt_err["gt_rmse_mm"] <= better + ABLATION_TOL_MM),
                    "polished": bool(alt.extra.get("polish", {}).get("kept", False)),
                    "fusion_seconds": alt_s,
                    "default_fusion_seconds": res.stages["fused"].seconds,
                }
            abl.append(
                {
                    "pair": i,
                    "family": pair.family,
                    "icp_mm": e["icp"],
                    "ndt_mm": e["ndt"],
                    "fused_mm": e["fused"],
                    "fused_minus_better_mm": e["fused"] - better,
                    "fused_ge_better": bool(e["fused"] <= better + ABLATION_TOL_MM),
                    **other,
                    "alpha": res.fusion_weights.get("ndt"),
                    "picked": res.stages["fused"].extra.get("filter", {}).get("picked"),
                }
            )
            for name, attention in (("efficient_dcp", "efficient"), ("dcp_v2", "dot")):
                T, s = _timed(lambda: _coarse_only(pair, config, models, attention))  # noqa: B023
                if T is not None:
                    rows[name].append({**_errors(pair, T), "seconds": s})
            (icp, ndt), s = _timed(lambda: run_channels(src, tgt, np.eye(4), config.icp, config.ndt))  # noqa: B023
            rows["icp"].append({**_errors(pair, icp.T_target_source), "seconds": icp.seconds})
            rows["ndt"].append({**_errors(pair, ndt.T_target_source), "seconds": ndt.seconds})
            fused, sf = _timed(lambda: fuse_transforms(src, tgt, icp, ndt, config.fusion, models.fusion))  # noqa: B023
            rows["mdr"].append({**_errors(pair, fused.T_target_source), "seconds": s + sf})
            T, s = _timed(lambda: open3d_fpfh_ransac_icp(src, tgt))  # noqa: B023
            rows["open3d_fpfh_ransac_icp"].append({**_errors(pair, T), "seconds": s})
        table[cond] = {m: _summarise(r) for m, r in rows.items() if r}
        ablation[cond] = abl
        per_pair[cond] = {m: r for m, r in rows.items() if r}

    timing = _end_to_end(config, models, n=1 if quick else 2, repeats=1 if quick else E2E_REPEATS)
    timing_accuracy = _end_to_end(
        config.model_copy(update={"fusion": accuracy_fusion}), models, n=1 if quick else 2, repeats=1, peer=False
    )
    all_abl = [a for rows in ablation.values() for a in rows]
    fused_ge = float(np.mean([a["fused_ge_better"] for a in all_abl]))
    fused_ge_strict = float(np.mean([a["fused_minus_better_mm"] <= 0 for a in all_abl]))
    accuracy_setting = _setting(ablation, "accuracy_setting", ACCURACY_SETTING)
    referee_pick = _setting(ablation, "referee_pick", PICKING_REFEREE)
    med, peer = table["noisy"]["medpnet"], table["noisy"]["open3d_fpfh_ransac_icp"]
    medc, peerc = table["clean"]["medpnet"], table["clean"]["open3d_fpfh_ransac_icp"]
    table4_secs = [r["seconds"] for rows in per_pair.values() for r in rows["medpnet"]]
    ratios = {
        "medpnet_rotation_rmse_clean_deg": medc["rotation_rmse_deg"],
        "medpnet_rotation_rmse_noisy_deg": med["rotation_rmse_deg"],
        "medpnet_gt_point_rmse_noisy_mm": med["gt_point_rmse_mm"],
        "fused_ge_better_channel_fraction": fused_ge,
        "fused_ge_better_channel_fraction_accuracy_setting": accuracy_setting["fused_ge_better_fraction"],
        "fused_ge_better_channel_fraction_referee_pick": referee_pick["fused_ge_better_fraction"],
        "end_to_end_200k_seconds_accuracy_setting": timing_accuracy["seconds_mean"],
        "fused_le_better_channel_strict_fraction": fused_ge_strict,
        "end_to_end_200k_seconds": timing["seconds_mean"],
        # Every table 4 pair, clean and noisy, at the protocol's density (200k unless --quick): the e2e pairs above
        # are two, these are all, with the polish where it runs.
        "medpnet_table4_seconds_median": float(np.median(table4_secs)),
        "medpnet_table4_seconds_mean": float(np.mean(table4_secs)),
        "peer_time_over_medpnet_clean": peerc["seconds_mean"] / medc["seconds_mean"],
        "peer_time_over_medpnet_noisy": peer["seconds_mean"] / med["seconds_mean"],
        "peer_rotation_rmse_over_medpnet_clean": peerc["rotation_rmse_deg"] / max(medc["rotation_rmse_deg"], 1e-9),
        "peer_rotation_rmse_over_medpnet_noisy": peer["rotation_rmse_deg"] / max(med["rotation_rmse_deg"], 1e-9),
        "medpnet_recall_minus_peer_clean": medc["recall"] - peerc["recall"],
        "medpnet_recall_minus_peer_noisy": med["recall"] - peer["recall"],
        "common_recalled": {c: _common_recalled(per_pair[c]) for c in per_pair},
    }
    targets = {
        "rotation_rmse_clean_le_0.1deg": medc["rotation_rmse_deg"] <= 0.1,
        "rotation_rmse_noisy_le_0.2deg": med["rotation_rmse_deg"] <= 0.2,
        "gt_point_rmse_noisy_le_0.05mm": med["gt_point_rmse_mm"] <= 0.05,
        "fused_ge_better_ge_95pct": fused_ge >= 0.95,
        "end_to_end_200k_le_2s": timing["seconds_mean"] <= 2.0,
        "recall_and_accuracy_ge_peer_in_less_time": all(
            t["medpnet"]["recall"] >= t["open3d_fpfh_ransac_icp"]["recall"]
            and t["medpnet"]["rotation_rmse_deg"] <= t["open3d_fpfh_ransac_icp"]["rotation_rmse_deg"]
            and t["medpnet"]["seconds_mean"] < t["open3d_fpfh_ransac_icp"]["seconds_mean"]
            for t in table.values()
        ),
    }
    result = {
        "bench": "medpnet",
        "quick": quick,
        "created": now_utc(),
        "machine": machine(),
        "protocol": {
            "pairs_per_condition": n_pairs,
            "points_per_view": n_points,
            "rotation": "per_axis U[0, 60] deg",
            "translation": "U[-150, 150] mm per axis",
            "noise_mm": conditions,
            "recall": f"rotation <= {RECALL_ROT_DEG} deg and GT point RMSE <= {RECALL_RMSE_MM} mm",
            "ablation_tolerance_mm": ABLATION_TOL_MM,
            "channels_alone_init": "identity",
        },
        "model_versions": models.versions,
        "model_load_seconds": load_s,
        "config_fingerprint": config.fingerprint(),
        "table4": table,
        "ablation": {
            "fused_ge_better_fraction": fused_ge,
            "strict_fraction": fused_ge_strict,
            "accuracy_setting": accuracy_setting,
            "referee_pick": referee_pick,
            "pairs": ablation,
        },
        "end_to_end_200k": timing,
        "end_to_end_200k_accuracy_setting": timing_accuracy,
        "ratios": ratios,
        "targets": targets,
        "per_pair": per_pair,
    }
    return write_results(out, result)


def _setting(ablation: dict, key: str, fusion: dict) -> dict:
    """The fusion with `fusion` (a FusionConfig update) on the default's channels: ablation, accuracy, cost."""
    rows = [a[key] for r in ablation.values() for a in r]
    # Fusion seconds over the default's on the same pair: what the setting adds to each pair end to end.
    added = [a["fusion_seconds"] - a["default_fusion_seconds"] for a in rows]
    out = {
        "fusion": fusion,
        "fused_ge_better_fraction": float(np.mean([a["fused_ge_better"] for a in rows])),
        "polished_fraction": float(np.mean([a["polished"] for a in rows])),
        "added_seconds_mean": float(np.mean(added)),
        "added_seconds_median": float(np.median(added)),
    }
    if "polish_trigger_mm" in fusion:
        out["polish_trigger_mm"] = fusion["polish_trigger_mm"]
    for cond, r in ablation.items():
        mm = np.array([a[key]["fused_mm"] for a in r])
        deg = np.array([a[key]["rot_deg"] for a in r])
        out[cond] = {
            "gt_point_rmse_mm": float(np.sqrt(np.mean(mm**2))),
            "rotation_rmse_deg": float(np.sqrt(np.mean(deg**2))),
        }
    return out


E2E_REPEATS = 3


def _end_to_end(config, models, n: int, repeats: int = E2E_REPEATS, peer: bool = True) -> dict:
    """Whole-pipeline seconds on 200k-point pairs with the models loaded (the issue's 2 s target).

    This VM's speed drifts by a third within minutes (one pair: 1.5 to 2.1 s on the same code in one minute), so
    each pair runs `repeats` times after a warm-up and counts by its median, and the peer runs on the same pair
    between the repeats: `peer_over_medpnet` is the ratio the drift does not move.
    """
    from registration.pipeline import register

    rows = []
    for i in range(n):
        pair = _pairs(1, 0.1, 200_000, seed0=90_000 + i)[0]
        if i == 0:
            register(pair.source, pair.target, config, models)  # warm-up: first-call allocations, thread pools
        runs, peer_runs = [], []
        for _ in range(repeats):
            res, s = _timed(lambda: register(pair.source, pair.target, config, models))  # noqa: B023
            runs.append(s)
            if peer:
                peer_runs.append(_timed(lambda: open3d_fpfh_ransac_icp(pair.source, pair.target))[1])  # noqa: B023
        row = {
            **_errors(pair, res.T_target_source),
            "seconds": float(np.median(runs)),
            "seconds_runs": runs,
            "stage_seconds": {k: v.seconds for k, v in res.stages.items()},
            "points": [len(pair.source), len(pair.target)],
        }
        if peer:
            row["peer_seconds"] = float(np.median(peer_runs))
        rows.append(row)
    out = {
        "repeats": repeats,
        "pairs": rows,
        "seconds_mean": float(np.mean([r["seconds"] for r in rows])),
        "seconds_all_runs_max": float(max(max(r["seconds_runs"]) for r in rows)),
    }
    if peer:
        out["peer_seconds_mean"] = float(np.mean([r["peer_seconds"] for r in rows]))
        out["peer_over_medpnet"] = out["peer_seconds_mean"] / out["seconds_mean"]
    return out
