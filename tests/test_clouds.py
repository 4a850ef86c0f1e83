import numpy as np
import pytest

from storage import clouds
from storage.clouds import InputError


@pytest.fixture
def points():
    return np.random.default_rng(0).uniform(-400, 400, size=(2000, 3))


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".xyz", ".txt", ".npy"])
def test_point_round_trip(tmp_path, points, ext):
    path = clouds.write_points(tmp_path / f"cloud{ext}", points)
    back = clouds.read_points(path)
    assert back.shape == points.shape and back.dtype == np.float64
    # binary PLY/PCD from a float64 cloud keep doubles; text keeps 9 significant digits
    assert np.allclose(back, points, atol=1e-5)


@pytest.fixture
def box_mesh():
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_box(100.0, 50.0, 20.0)
    return np.asarray(m.vertices), np.asarray(m.triangles)


@pytest.mark.parametrize("ext", [".stl", ".obj", ".ply", ".off"])
def test_mesh_round_trip(tmp_path, box_mesh, ext):
    v, f = box_mesh
    path = clouds.write_mesh(tmp_path / f"part{ext}", v, f)
    mesh = clouds.read_mesh(path)
    assert len(mesh.triangles) == len(f)
    # STL repeats vertices per facet; the set of corner positions is what must match
    assert np.allclose(np.unique(mesh.vertices.round(6), axis=0), np.unique(v.round(6), axis=0))
    assert clouds.is_mesh_file(path)


def test_point_ply_is_not_a_mesh(tmp_path, points):
    path = clouds.write_points(tmp_path / "c.ply", points)
    assert not clouds.is_mesh_file(path)
    with pytest.raises(InputError, match="no triangles"):
        clouds.read_mesh(path)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="nope.ply: no such file"):
        clouds.read_points(tmp_path / "nope.ply")


def test_empty_file(tmp_path):
    (tmp_path / "e.ply").write_bytes(b"")
    with pytest.raises(InputError, match="e.ply: the file is empty"):
        clouds.read_points(tmp_path / "e.ply")


def test_corrupt_ply(tmp_path, points):
    path = clouds.write_points(tmp_path / "c.ply", points)
    path.write_bytes(b"garbage, not a ply header\n" + path.read_bytes()[200:])
    with pytest.raises(InputError, match="c.ply: no points could be read"):
        clouds.read_points(path)


def test_truncated_ply(tmp_path, points):
    path = clouds.write_points(tmp_path / "t.ply", points)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    with pytest.raises(InputError, match="t.ply"):
        clouds.read_points(path)


def test_corrupt_text(tmp_path):
    (tmp_path / "c.xyz").write_text("1 2 3\nfoo bar baz\n")
    with pytest.raises(InputError, match="c.xyz: not a whitespace-separated"):
        clouds.read_points(tmp_path / "c.xyz")


def test_corrupt_npy(tmp_path):
    (tmp_path / "c.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(InputError, match="c.npy: not a readable .npy"):
        clouds.read_points(tmp_path / "c.npy")


def test_zero_points(tmp_path):
    np.save(tmp_path / "z.npy", np.zeros((0, 3)))
    with pytest.raises(InputError, match="z.npy: the file holds zero points"):
        clouds.read_points(tmp_path / "z.npy")


def test_nan_points(tmp_path, points):
    points[5] = np.nan
    points[7, 2] = np.inf
    np.save(tmp_path / "n.npy", points)
    with pytest.raises(InputError, match="n.npy: 2 of 2000 points have NaN or infinite"):
        clouds.read_points(tmp_path / "n.npy")
    (tmp_path / "n.xyz").write_text("1 2 3\nnan 2 3\n")
    with pytest.raises(InputError, match="n.xyz: 1 of 2 points"):
        clouds.read_points(tmp_path / "n.xyz")


def test_nan_in_ply_is_caught(tmp_path):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array([[0, 0, 0], [np.nan, 1, 1.0]])))
    o3d.io.write_point_cloud(str(tmp_path / "n.ply"), pcd)
    with pytest.raises(InputError, match="NaN or infinite"):
        clouds.read_points(tmp_path / "n.ply")


def test_wrong_shape(tmp_path):
    np.save(tmp_path / "w.npy", np.zeros((10, 2)))
    with pytest.raises(InputError, match=r"w.npy: expected an \(N, 3\) array"):
        clouds.read_points(tmp_path / "w.npy")
    (tmp_path / "w.txt").write_text("1 2\n3 4\n")
    with pytest.raises(InputError, match="w.txt: expected at least 3 columns"):
        clouds.read_points(tmp_path / "w.txt")


def test_unknown_format(tmp_path):
    (tmp_path / "x.las").write_bytes(b"LASF")
    with pytest.raises(InputError, match="unknown point-cloud format '.las'"):
        clouds.read_points(tmp_path / "x.las")


def test_directory_is_not_a_file(tmp_path):
    with pytest.raises(InputError, match="not a regular file"):
        clouds.read_points(tmp_path)


def test_atomic_write_leaves_old_file_on_failure(tmp_path, points):
    path = clouds.write_points(tmp_path / "a.ply", points)
    before = path.read_bytes()
    with pytest.raises(RuntimeError):
        with clouds.atomic_path(path) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("killed mid-write")
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["a.ply"]


def test_content_hash_changes_with_content(tmp_path, points):
    a = clouds.write_points(tmp_path / "a.npy", points)
    b = clouds.write_points(tmp_path / "b.npy", points)
    assert clouds.content_hash(a) == clouds.content_hash(b)
    points[0, 0] += 1e-3
    clouds.write_points(b, points)
    assert clouds.content_hash(a) != clouds.content_hash(b)


def test_truncated_pcd(tmp_path, points):
    path = clouds.write_points(tmp_path / "t.pcd", points)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="t.pcd: (truncated|no points could be read)"):
        clouds.read_points(path)


def test_written_files_follow_the_umask(tmp_path, points):
    import os

    old = os.umask(0o022)
    try:
        path = clouds.write_points(tmp_path / "m.ply", points)
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o644


def test_input_error_pickles():
    import pickle

    e = pickle.loads(pickle.dumps(InputError("/x/a.ply", "the file is empty (0 bytes)")))
    assert isinstance(e, InputError) and str(e) == "/x/a.ply: the file is empty (0 bytes)" and e.path == "/x/a.ply"
