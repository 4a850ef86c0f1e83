"""The fine-registration peers, each as `fn(source, target, init, scale) -> T_target_source`.

Every peer gets the same start (`init`) and the same scale estimate (`scale.spacing_mm`,
`scale.extent_mm`), from which its resolution and correspondence distance follow, so no peer is tuned
per pair. PCL runs as the Debian `pcl-tools` binaries in a scratch folder (they overwrite their inputs);
PCL takes no initial guess, so the source is written already moved by `init` and the answer composed.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from registration import se3
from registration.preprocess import point_spacing_mm, robust_extent_mm, to_cloud

reg = o3d.pipelines.registration

PCL_BINARIES = {"pcl_ndt": "pcl_ndt3d", "pcl_icp": "pcl_icp"}


@dataclass
class Scale:
    """The sizes every peer derives its parameters from."""

    spacing_mm: float
    extent_mm: float

    @classmethod
    def of(cls, target: np.ndarray) -> Scale:
        extent = robust_extent_mm(target)
        return cls(point_spacing_mm(target, extent), extent)


def open3d_icp(source, target, init, scale: Scale) -> np.ndarray:
    """Open3D single-scale point-to-plane ICP at full resolution (normals from 20 neighbours)."""
    src, tgt = to_cloud(source), to_cloud(target)
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * scale.spacing_mm, max_nn=20))
    r = reg.registration_icp(
        src, tgt, 0.05 * scale.extent_mm, init, reg.TransformationEstimationPointToPlane(),
        reg.ICPConvergenceCriteria(1e-6, 1e-6, 50),
    )  # fmt: skip
    return np.asarray(r.transformation)


def open3d_gicp(source, target, init, scale: Scale) -> np.ndarray:
    """Open3D single-scale generalized ICP at full resolution (Open3D estimates the covariances)."""
    r = reg.registration_generalized_icp(
        to_cloud(source), to_cloud(target), 0.05 * scale.extent_mm, init,
        reg.TransformationEstimationForGeneralizedICP(), reg.ICPConvergenceCriteria(1e-6, 1e-6, 50),
    )  # fmt: skip
    return np.asarray(r.transformation)


def open3d_ndt(source, target, init, scale: Scale) -> np.ndarray:
    """Open3D 0.20 `registration_ndt`, coarse to fine over cells of 16, 8, 4, 2 x a base of 2 x spacing.

    A single resolution fails from all but tiny offsets, so it gets the same coarse-to-fine help as ours.
    """
    src, tgt = to_cloud(source), to_cloud(target)
    T = np.asarray(init, dtype=np.float64)
    base = 2.0 * scale.spacing_mm
    for k in (16, 8, 4, 2):
        option = reg.NormalDistributionsTransformOption(voxel_size=k * base, max_iteration=30)
        T = np.asarray(reg.registration_ndt(src, tgt, option, T).transformation)
    return T


def _small_gicp(kind: str, source, target, init, scale: Scale) -> np.ndarray:
    import small_gicp

    r = small_gicp.align(
        np.asarray(target, dtype=np.float64), np.asarray(source, dtype=np.float64), init_T_target_source=init,
        registration_type=kind, downsampling_resolution=2.0 * scale.spacing_mm,
        voxel_resolution=4.0 * scale.spacing_mm, max_correspondence_distance=0.05 * scale.extent_mm,
        num_threads=2, max_iterations=50,
    )  # fmt: skip
    return np.asarray(r.T_target_source)


def small_gicp_peer(source, target, init, scale: Scale) -> np.ndarray:
    """small_gicp GICP (its own voxel downsampling at 2 x spacing, 2 threads)."""
    return _small_gicp("GICP", source, target, init, scale)


def small_vgicp_peer(source, target, init, scale: Scale) -> np.ndarray:
    """small_gicp VGICP (voxel distributions at 4 x spacing)."""
    return _small_gicp("VGICP", source, target, init, scale)


def pcl_available() -> dict[str, str | None]:
    """Path of each PCL binary, or None when pcl-tools is not installed (`make bench-deps`)."""
    return {name: shutil.which(binary) for name, binary in PCL_BINARIES.items()}


_MATRIX = re.compile(r"^\s*([-+0-9.eE]+)\s+([-+0-9.eE]+)\s+([-+0-9.eE]+)\s+([-+0-9.eE]+)\s*$")


def _last_matrix(text: str) -> np.ndarray:
    rows = [[float(v) for v in m.groups()] for m in map(_MATRIX.match, text.splitlines()) if m]
    if len(rows) < 4:
        raise RuntimeError(f"no 4x4 transform in the PCL output: {text[-300:]!r}")
    T = np.array(rows[-4:])
    T[:3, :3] = se3.project_to_so3(T[:3, :3])  # printed with 6 digits: re-orthonormalise
    return T


class PCLPeer:
    """A PCL binary on files in a scratch folder; `run` returns the argv to time, `finish` parses its output."""

    def __init__(self, name: str):
        self.name = name
        self.binary = pcl_available()[name]
        if self.binary is None:
            raise FileNotFoundError(f"{PCL_BINARIES[name]} not found: install pcl-tools (make bench-deps)")

    def prepare(self, source, target, init, scale: Scale) -> tuple[list[str], Path]:
        """Write the PCD files (not timed) and return (argv, scratch folder)."""
        scratch = Path(tempfile.mkdtemp(prefix=f"medpnet-{self.name}-"))
        moved = se3.apply(init, source)
        # Centre both on the target's centroid: PCD stores float32, which would cost precision far from 0.
        self.centre = np.asarray(target, dtype=np.float64).mean(axis=0)
        o3d.io.write_point_cloud(str(scratch / "target.pcd"), to_cloud(np.asarray(target) - self.centre))
        o3d.io.write_point_cloud(str(scratch / "source.pcd"), to_cloud(moved - self.centre))
        if self.name == "pcl_ndt":
            argv = [
                self.binary, "-r", f"{0.04 * scale.extent_mm:g}", "-s", f"{0.05 * scale.extent_mm:g}",
                "-t", "1e-6", "-i", "50", "-f", f"{2.0 * scale.spacing_mm:g}", "target.pcd", "source.pcd",
            ]  # fmt: skip
        else:
            argv = [self.binary, "-d", f"{0.05 * scale.extent_mm:g}", "-i", "50", "target.pcd", "source.pcd"]
        return argv, scratch

    def finish(self, stdout: str, init: np.ndarray) -> np.ndarray:
        """T_target_source from the printed transform (which maps the moved, centred source)."""
        T_c = _last_matrix(stdout)
        C = se3.make_T(None, self.centre)
        return C @ T_c @ se3.invert(C) @ init


def run_pcl(name: str, source, target, init, scale: Scale, timeout_s: float) -> tuple[np.ndarray, float, float]:
    """(T_target_source, seconds, peak_mb) of a PCL binary; seconds include its PCD read and write."""
    import time

    import psutil

    peer = PCLPeer(name)
    argv, scratch = peer.prepare(source, target, init, scale)
    try:
        t0 = time.perf_counter()
        proc = psutil.Popen(argv, cwd=scratch, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        peak = 0
        while proc.poll() is None:
            try:
                peak = max(peak, proc.memory_info().rss)
            except psutil.Error:
                break
            if time.perf_counter() - t0 > timeout_s:
                proc.kill()
                proc.wait()
                raise TimeoutError(f"{PCL_BINARIES[name]} ran past {timeout_s:g} s")
            time.sleep(0.005)
        out = proc.stdout.read()
        seconds = time.perf_counter() - t0
        return peer.finish(out, init), seconds, peak / 2**20
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


PEERS = {
    "open3d_icp": open3d_icp,
    "open3d_gicp": open3d_gicp,
    "open3d_ndt": open3d_ndt,
    "small_gicp": small_gicp_peer,
    "small_vgicp": small_vgicp_peer,
}
