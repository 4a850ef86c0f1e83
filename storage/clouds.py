"""Scan and mesh files on disk: PLY, PCD, XYZ/TXT, NPY point clouds; STL, OBJ, PLY, OFF meshes.

Everything comes back as numpy float64 arrays in millimetres. Any problem with a file raises
`InputError` naming the file and the problem, so one bad scan fails its own pair with a clear message.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

POINT_FORMATS = {".ply", ".pcd", ".xyz", ".txt", ".npy", ".pts", ".xyzn"}
MESH_FORMATS = {".stl", ".obj", ".ply", ".off"}

# Open3D reports unreadable files on stderr and returns an empty geometry; we raise instead.
o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)


class InputError(ValueError):
    """A scan or mesh file that cannot be used, with the file and the reason in the message."""

    def __init__(self, path: str | os.PathLike, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self):
        # Picklable, so a bad scan's error crosses Ray's process boundary unchanged.
        return (InputError, (self.path, self.problem))


@dataclass
class Mesh:
    vertices: np.ndarray  # (V, 3) float64, mm
    triangles: np.ndarray  # (F, 3) int64


def _check_points(path: Path, points: np.ndarray) -> np.ndarray:
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(path, f"expected an (N, 3) array of points, got shape {points.shape}")
    if points.shape[0] == 0:
        raise InputError(path, "the file holds zero points")
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise InputError(path, f"{int(bad.sum())} of {len(points)} points have NaN or infinite coordinates")
    return points


def _check_readable(path: Path) -> None:
    if not path.exists():
        raise InputError(path, "no such file")
    if not path.is_file():
        raise InputError(path, "not a regular file")
    if not os.access(path, os.R_OK):
        raise InputError(path, "permission denied")
    if path.stat().st_size == 0:
        raise InputError(path, "the file is empty (0 bytes)")


def read_points(path: str | os.PathLike) -> np.ndarray:
    """Read a point cloud (or the vertices of a mesh file) as an (N, 3) float64 array in mm."""
    path = Path(path)
    _check_readable(path)
    ext = path.suffix.lower()
    if ext == ".npy":
        try:
            points = np.load(path, allow_pickle=False)
        except Exception as e:  # numpy raises several types for a corrupt header
            raise InputError(path, f"not a readable .npy array ({e})") from None
        return _check_points(path, np.asarray(points, dtype=np.float64))
    if ext in {".xyz", ".txt", ".pts"}:
        # Our own parser: Open3D's silently returns an empty cloud for a garbled text file.
        try:
            data = np.loadtxt(path, dtype=np.float64, ndmin=2, comments="#")
        except ValueError as e:
            raise InputError(path, f"not a whitespace-separated x y z text file ({e})") from None
        if data.shape[0] and data.shape[1] < 3:
            raise InputError(path, f"expected at least 3 columns (x y z), got {data.shape[1]}")
        return _check_points(path, data[:, :3] if data.size else data.reshape(0, 3))
    if ext not in POINT_FORMATS and ext not in MESH_FORMATS:
        raise InputError(path, f"unknown point-cloud format '{ext}' (use one of {sorted(POINT_FORMATS)})")
    if ext in MESH_FORMATS - {".ply"}:
        return read_mesh(path).vertices
    pcd = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
    points = np.asarray(pcd.points, dtype=np.float64)
    if points.shape[0] == 0:
        raise InputError(path, f"no points could be read: the file is corrupt, truncated or not a {ext} file")
    _check_complete(path, len(points))
    return _check_points(path, points)


_PLY_SIZES = {
    "char": 1,
    "uchar": 1,
    "int8": 1,
    "uint8": 1,
    "short": 2,
    "ushort": 2,
    "int16": 2,
    "uint16": 2,
    "int": 4,
    "uint": 4,
    "int32": 4,
    "uint32": 4,
    "float": 4,
    "float32": 4,
    "double": 8,
    "float64": 8,
}


def _check_complete(path: Path, n_read: int) -> None:
    """Raise if a PLY/PCD file is shorter than its header says: Open3D pads a truncated file with zeros."""
    with open(path, "rb") as f:
        data = f.read()
    ext = path.suffix.lower()
    if ext == ".ply":
        head, sep, body = data.partition(b"end_header\n")
        lines = [ln.split() for ln in head.decode("ascii", "replace").splitlines()]
        fmt = next((ln[1] for ln in lines if ln[:1] == ["format"]), "")
        elements, vertex_count = [], None
        for ln in lines:
            if ln[:1] == ["element"] and len(ln) == 3:
                elements.append([ln[1], int(ln[2]), 0, False])
                if ln[1] == "vertex":
                    vertex_count = int(ln[2])
            elif ln[:1] == ["property"] and elements:
                if ln[1] == "list":
                    elements[-1][3] = True
                else:
                    elements[-1][2] += _PLY_SIZES.get(ln[1], 0)
        if vertex_count is None:
            return
        if fmt.startswith("binary"):
            # Elements up to the first one with list properties have a fixed size.
            need = 0
            for _, count, row, has_list in elements:
                if has_list:
                    break
                need += count * row
            short = len(body) < need
        else:
            short = len(body.splitlines()) < vertex_count
        if short or not sep:
            raise InputError(path, f"truncated: the header declares {vertex_count} points but the data ends early")
    elif ext == ".pcd":
        head, sep, body = data.partition(b"\nDATA ")
        fields = {ln.split()[0]: ln.split()[1:] for ln in head.decode("ascii", "replace").splitlines() if ln.split()}
        kind, _, payload = body.partition(b"\n")
        n = int(fields.get("POINTS", [n_read])[0])
        if kind.strip() == b"binary":
            row = sum(int(s) * int(c) for s, c in zip(fields.get("SIZE", []), fields.get("COUNT", []), strict=False))
            short = len(payload) < n * row
        elif kind.strip() == b"ascii":
            short = len(payload.splitlines()) < n
        else:
            short = False
        if short:
            raise InputError(path, f"truncated: the header declares {n} points but the data ends early")


def read_mesh(path: str | os.PathLike) -> Mesh:
    """Read a triangle mesh (STL, OBJ, PLY, OFF) in mm."""
    path = Path(path)
    _check_readable(path)
    ext = path.suffix.lower()
    if ext not in MESH_FORMATS:
        raise InputError(path, f"unknown mesh format '{ext}' (use one of {sorted(MESH_FORMATS)})")
    mesh = o3d.io.read_triangle_mesh(str(path))
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    triangles = np.asarray(mesh.triangles, dtype=np.int64)
    if vertices.shape[0] == 0:
        raise InputError(path, f"no vertices could be read: the file is corrupt, truncated or not a {ext} mesh")
    if triangles.shape[0] == 0:
        raise InputError(path, "the file has vertices but no triangles: it is a point cloud, not a mesh")
    _check_points(path, vertices)
    return Mesh(vertices=vertices, triangles=triangles)


def is_mesh_file(path: str | os.PathLike) -> bool:
    """True if the file is a mesh (has faces): STL/OBJ/OFF always, PLY when it declares faces."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext in {".stl", ".obj", ".off"}:
        return True
    if ext != ".ply":
        return False
    with open(path, "rb") as f:
        header = f.read(4096).split(b"end_header")[0]
    for line in header.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == b"element" and parts[1] == b"face":
            return int(parts[2]) > 0
    return False


@contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path next to `path` (same suffix) and rename it over `path` on success.

    A crash leaves the old file or the new one, never half of either.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    # mkstemp creates 0600; a scan or archive must be readable like any file the user writes (umask applies).
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_points(path: str | os.PathLike, points: np.ndarray, normals: np.ndarray | None = None) -> Path:
    """Write an (N, 3) cloud; the format follows the suffix. Binary PLY/PCD, float64 text for XYZ/TXT."""
    path = Path(path)
    points = _check_points(path, np.asarray(points, dtype=np.float64))
    ext = path.suffix.lower()
    with atomic_path(path) as tmp:
        if ext == ".npy":
            with open(tmp, "wb") as f:
                np.save(f, points)
        elif ext in {".xyz", ".txt"}:
            np.savetxt(tmp, points, fmt="%.9g")
        elif ext in {".ply", ".pcd"}:
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
            if normals is not None:
                pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
            if not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False):
                raise InputError(path, "Open3D could not write the point cloud")
        else:
            raise InputError(path, f"cannot write point-cloud format '{ext}'")
    return path


def write_mesh(path: str | os.PathLike, vertices: np.ndarray, triangles: np.ndarray) -> Path:
    """Write a triangle mesh (STL, OBJ, PLY, OFF); the format follows the suffix."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in MESH_FORMATS:
        raise InputError(path, f"cannot write mesh format '{ext}'")
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(vertices, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.asarray(triangles, dtype=np.int32)),
    )
    if ext == ".stl":
        mesh.compute_triangle_normals()  # STL stores a normal per facet
    with atomic_path(path) as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False):
            raise InputError(path, "Open3D could not write the mesh")
    return path


def content_hash(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """sha256 of the file's bytes (hex): the identity of a scan in the results catalog."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()
