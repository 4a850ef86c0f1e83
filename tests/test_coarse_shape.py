"""Local-shape input channels of the coarse network: invariance, the widened start, training and inference."""

import numpy as np
import pytest
import torch

from registration import se3
from registration.coarse import EfficientDCP, NetConfig, load_coarse_model
from registration.coarse.model import local_shape, widen_to
from registration.coarse.train import TrainConfig, train

TINY = dict(k=8, edge_dims=(16, 16, 32, 32), emb_dims=32, heads=2, ff_dims=64, groups=4)


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_local_shape_is_rigid_invariant_and_tells_a_plane_from_an_edge_and_a_line():
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(-10, 10, (2000, 2)), np.zeros(2000)]
    fold = plane.copy()
    fold[:, 2] = np.abs(fold[:, 0])  # a 90 deg edge along y
    line = np.c_[rng.uniform(-10, 10, 500), np.zeros((500, 2))]
    f_plane, f_fold, f_line = (local_shape(c, (2.0,)) for c in (plane, fold, line))
    centre = np.abs(plane[:, :2]).max(axis=1) < 8  # away from the borders
    assert f_plane[centre, 0].max() < 1e-3  # flat
    assert f_plane[centre, 1].mean() > max(0.6, 2 * f_plane[centre, 2].mean())  # planar rather than linear
    on_edge = centre & (np.abs(fold[:, 0]) < 0.5)
    assert f_fold[on_edge, 0].mean() > 10 * f_fold[centre & (np.abs(fold[:, 0]) > 3), 0].mean()
    assert f_line[np.abs(line[:, 0]) < 8, 2].min() > 0.99  # linear
    R = se3.random_rotation_per_axis(rng, 180.0)
    moved = fold @ R.T + [100.0, -40.0, 7.0]
    np.testing.assert_allclose(local_shape(moved, (2.0, 5.0)), local_shape(fold, (2.0, 5.0)), atol=1e-4)


def test_a_widened_network_predicts_what_the_xyz_network_did_and_refuses_other_changes():
    torch.manual_seed(0)
    xyz = EfficientDCP(NetConfig(**TINY)).eval()
    wide = widen_to(EfficientDCP(NetConfig(**TINY, shape_radii=(0.05, 0.1))), xyz.state_dict(), xyz.cfg).eval()
    src, tgt = torch.randn(2, 3, 40), torch.randn(2, 3, 40)
    with torch.no_grad():
        R0, t0, s0 = xyz(src, tgt)
        R1, t1, s1 = wide(torch.cat([src, torch.rand(2, 6, 40)], 1), torch.cat([tgt, torch.rand(2, 6, 40)], 1))
    assert torch.allclose(R0, R1, atol=1e-6) and torch.allclose(t0, t1, atol=1e-6) and torch.allclose(s0, s1)
    with pytest.raises(ValueError, match="only shape channels"):
        widen_to(EfficientDCP(NetConfig(**{**TINY, "emb_dims": 64}, shape_radii=(0.05,))), xyz.state_dict(), xyz.cfg)


def test_a_fine_tune_adds_shape_channels_to_an_xyz_network_and_predict_reads_them(tmp_path):
    rng = np.random.default_rng(5)

    def part():
        p = rng.normal(size=(600, 3)) * [30.0, 20.0, 10.0]
        return p + 5 * np.sin(0.1 * p[:, [1]])

    pool = [(p, p.copy()) for p in (part() for _ in range(3))]
    base = TrainConfig(net=NetConfig(**TINY), name="edcp-xyz", n_points=32, batch_size=2, steps=2, val_every=2)
    train(base, tmp_path / "w", tmp_path / "work", pools=(pool, pool[:2]))
    tune = base.model_copy(
        update={
            "name": "edcp-shape",
            "net": NetConfig(**TINY, shape_radii=(0.1, 0.3)),
            "init_weights": str(tmp_path / "w" / "edcp-xyz.pt"),
            "steps": 3,
        }
    )
    meta = train(tune, tmp_path / "w", tmp_path / "work", pools=(pool, pool[:2]))
    assert meta["steps"] == 3 and meta["shape_reference_points"] == 4000
    model = load_coarse_model(tmp_path / "w" / "edcp-shape.pt")
    assert model.net.cfg.shape_radii == (0.1, 0.3)
    assert model.net.embed.edge[0][0].weight.shape[1] == 2 * (3 + 6)
    # The new input columns trained away from their zero start.
    assert model.net.embed.edge[0][0].weight[:, 3:9].abs().max() > 0
    source, target = pool[0][0], se3.apply(se3.make_T(se3.random_rotation_per_axis(rng, 30.0), [5, 0, 0]), pool[0][1])
    T = model.predict(source, target)
    assert se3.is_rigid(T) and np.allclose(T, model.predict(source, target))  # seeded: the same draw each call
    bad = tune.model_copy(update={"name": "edcp-bad", "net": NetConfig(**{**TINY, "emb_dims": 64}, shape_radii=(0.1,))})
    with pytest.raises(ValueError, match="edcp-xyz.pt: its network"):
        train(bad, tmp_path / "w", tmp_path / "work", pools=(pool, pool[:2]))
