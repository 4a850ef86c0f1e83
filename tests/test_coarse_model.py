"""Efficient DCP network: attention, Procrustes head, gradients, overfitting, weights on disk, the training loop,
local-shape input channels."""

import numpy as np
import pytest
import torch

from registration import metrics, se3
from registration.coarse import EfficientDCP, NetConfig, dot_product_attention, efficient_attention, load_coarse_model
from registration.coarse.model import (
    DCP_HEAD,
    NO_CONSENSUS,
    SETTLED_PASSES,
    ConsensusConfig,
    HeadConfig,
    consensus_pose,
    denormalise_T,
    local_shape,
    normalise_pair,
    normalise_T,
    procrustes,
    robust_procrustes,
    save_coarse_model,
    widen_to,
)
from registration.coarse.train import DataConfig, TrainConfig, batch, dcp_loss, evaluate, pose_sample, train


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    # Two OpenMP threads on cores shared with other jobs spin-wait: measured 30x slower than one.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


TINY = dict(k=8, edge_dims=(16, 16, 32, 32), emb_dims=32, heads=2, ff_dims=64, groups=4)


def _shape(rng, n=64):
    p = rng.normal(size=(n, 3)) * [3.0, 2.0, 1.0]
    return p + 0.5 * np.sin(3 * p[:, [1]])  # asymmetric, so the rotation is unique


def test_efficient_attention_is_the_factorised_formula():
    g = torch.Generator().manual_seed(0)
    q, k, v = (
        torch.randn(1, 2, 5, 4, generator=g),
        torch.randn(1, 2, 7, 4, generator=g),
        torch.randn(1, 2, 7, 4, generator=g),
    )
    out = efficient_attention(q, k, v)
    assert out.shape == (1, 2, 5, 4)
    rq, rk = torch.softmax(q, dim=-1), torch.softmax(k, dim=-2)
    by_hand = torch.einsum("bhnd,bhmd,bhmf->bhnf", rq, rk, v)  # sum_m sum_d rq[n, d] rk[m, d] v[m, f]
    assert torch.allclose(out, by_hand, atol=1e-6)
    # Both kernels are averages of the values: constant values come back unchanged.
    ones = torch.ones(1, 2, 7, 4)
    assert torch.allclose(efficient_attention(q, k, ones), torch.ones(1, 2, 5, 4), atol=1e-6)
    assert torch.allclose(dot_product_attention(q, k, ones), torch.ones(1, 2, 5, 4), atol=1e-6)


def test_procrustes_recovers_an_exact_transform_and_never_reflects():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 50, 3))
    Rs = [se3.random_rotation_uniform(rng) for _ in range(3)]
    ts = rng.normal(size=(3, 3))
    y = np.stack([x[i] @ Rs[i].T + ts[i] for i in range(3)])
    R, t = procrustes(torch.tensor(x), torch.tensor(y))
    assert np.abs(R.numpy() - np.stack(Rs)).max() < 1e-9
    assert np.abs(t.numpy() - ts).max() < 1e-9
    R_ref, _ = procrustes(torch.tensor(x), torch.tensor(x * [1.0, 1.0, -1.0]))  # a mirror image
    assert np.allclose(torch.det(R_ref).numpy(), 1.0)


def test_the_robust_head_ignores_unconfident_and_outlying_matches():
    # A partial view's points without a partner get a soft match somewhere inside the other cloud: here 30 % of the
    # matches are such junk, most flagged by low pointer confidence and 5 % confidently wrong.
    rng = np.random.default_rng(1)
    x = rng.normal(size=(1, 200, 3))
    R_gt, t_gt = se3.random_rotation_uniform(rng), rng.normal(size=3)
    y = x @ R_gt.T + t_gt
    junk = rng.choice(200, 60, replace=False)
    y[0, junk] = rng.normal(size=(60, 3))
    confidence = np.full((1, 200), 0.9)
    confidence[0, junk[10:]] = 0.1  # 50 of the junk matches are unconfident, 10 are not
    args = torch.tensor(x), torch.tensor(y), torch.tensor(confidence)
    R_plain, _ = procrustes(*args[:2])
    R_keep, _ = robust_procrustes(*args, HeadConfig(keep=0.5, irls=0))
    R_rob, t_rob = robust_procrustes(*args, HeadConfig(keep=0.5, irls=5))
    err = [metrics.rotation_error_deg(se3.make_T(R[0].numpy(), np.zeros(3)), se3.make_T(R_gt, np.zeros(3)))
           for R in (R_plain, R_keep, R_rob)]  # fmt: skip
    assert err[0] > 5.0 and err[2] < 0.5 * err[1] and err[2] < 0.5, err
    assert np.abs(t_rob[0].numpy() - t_gt).max() < 0.05
    # DCP's head is the plain fit: keep all, no re-weighting.
    R_dcp, _ = robust_procrustes(*args, DCP_HEAD)
    assert torch.allclose(R_dcp, R_plain, atol=1e-9)


def test_the_consensus_finds_the_turn_most_matches_agree_on_where_the_heads_fit_lands_between():
    # A near-symmetric part: every source point's pointer splits 0.6 / 0.4 between its true partner and where a turn
    # of 25 deg about the axis would take it. The head's fit of the soft means lands between the two.
    rng = np.random.default_rng(3)
    x = rng.uniform(-0.6, 0.6, size=(300, 3))
    R_gt = se3.rotation_about_axis(np.array([0.2, 1.0, 0.1]), 35.0)
    R_turn = se3.rotation_about_axis(R_gt @ np.array([0.0, 0.0, 1.0]), 25.0) @ R_gt
    t_gt = np.array([0.05, -0.1, 0.02])
    y = np.concatenate([x @ R_gt.T + t_gt, x @ R_turn.T + t_gt])
    scores = np.zeros((300, 600))
    scores[np.arange(300), np.arange(300)] = 0.6
    scores[np.arange(300), 300 + np.arange(300)] = 0.4
    src, tgt, P = torch.tensor(x), torch.tensor(y), torch.tensor(scores)
    R_head, t_head = robust_procrustes(src[None], (P @ tgt)[None], P.max(dim=-1).values[None], HeadConfig())
    R, t = consensus_pose(src, tgt, P, R_head[0], t_head[0], ConsensusConfig(), np.random.default_rng(0))

    def err(R_):
        return metrics.rotation_error_deg(se3.make_T(R_.numpy(), np.zeros(3)), se3.make_T(R_gt, np.zeros(3)))

    assert err(R_head[0]) > 5.0 and err(R) < 1e-6, (err(R_head[0]), err(R))
    assert np.abs(t.numpy() - t_gt).max() < 1e-9
    # Off, it is the head's pose untouched.
    R_off, _ = consensus_pose(src, tgt, P, R_head[0], t_head[0], NO_CONSENSUS, np.random.default_rng(0))
    assert torch.equal(R_off, R_head[0])


def test_procrustes_backward_is_finite_on_degenerate_correspondences():
    line = torch.linspace(0, 1, 20, dtype=torch.float64)[:, None] * torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
    for src in (line[None].clone(), torch.zeros(1, 20, 3, dtype=torch.float64)):  # collinear; all one point
        src.requires_grad_(True)
        dst = (src.detach() + 0.1).requires_grad_(True)
        R, t = procrustes(src, dst)
        (R.sum() + t.sum()).backward()
        assert torch.isfinite(src.grad).all() and torch.isfinite(dst.grad).all()
        assert torch.isfinite(R).all()


@pytest.mark.parametrize("attention", ["efficient", "dot"])
def test_forward_shapes_and_every_parameter_gets_a_gradient(attention):
    torch.manual_seed(0)
    net = EfficientDCP(NetConfig(attention=attention, **TINY))
    src, tgt = torch.randn(2, 3, 32), torch.randn(2, 3, 40)
    R, t, scores = net(src, tgt)
    assert R.shape == (2, 3, 3) and t.shape == (2, 3) and scores.shape == (2, 32, 40)
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(2, 3, 3), atol=1e-5)
    assert torch.allclose(scores.sum(-1), torch.ones(2, 32), atol=1e-5)
    loss, _ = dcp_loss(R, t, scores, src, tgt, torch.eye(3).expand(2, 3, 3), torch.zeros(2, 3), 0.5, 10.0)
    loss.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_normalisation_maps_the_transform_back_to_mm_exactly():
    rng = np.random.default_rng(1)
    target = _shape(rng) * 50.0 + [300.0, -20.0, 5.0]
    T = se3.make_T(se3.random_rotation_per_axis(rng, 60.0), rng.uniform(-150, 150, 3))
    source = se3.apply(se3.invert(T), target)
    for centre in ("per_cloud", "common"):
        s_n, t_n, frame = normalise_pair(source, target, centre)
        assert max(np.linalg.norm(s_n, axis=1).max(), np.linalg.norm(t_n, axis=1).max()) <= 1.0 + 1e-12
        T_n = normalise_T(T, frame)
        assert np.allclose(se3.apply(T_n, s_n), t_n, atol=1e-9)
        assert np.allclose(denormalise_T(T_n, frame), T, atol=1e-9)


@pytest.mark.parametrize("head", [None, HeadConfig()], ids=["dcp_head", "robust_head"])
def test_a_tiny_model_overfits_a_few_pairs(head):
    # Through the robust head too (`TrainConfig.train_head`): its top-k mask and IRLS weights are constants to
    # the gradient, and what is left must still train the matches.
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    data = DataConfig(scale_range=(1.0, 1.0), max_rotation_deg=45.0)
    samples = [pose_sample(p, p.copy(), data, 48, rng) for p in (_shape(rng, 48), _shape(rng, 48))]
    src, tgt, R_gt, t_gt = batch(samples)
    net = EfficientDCP(NetConfig(**TINY))
    before = evaluate(net, samples, head=head)["mean_rot_err_deg"]
    opt = torch.optim.Adam(net.parameters(), 3e-3)
    for _ in range(80):
        R, t, scores = net(src, tgt, head)
        loss, _ = dcp_loss(R, t, scores, src, tgt, R_gt, t_gt, 0.5, 0.05)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = evaluate(net, samples, head=head)["mean_rot_err_deg"]
    assert before > 10.0 and after < 2.0, (before, after)


def test_weights_round_trip_and_bad_files_name_themselves(tmp_path):
    torch.manual_seed(0)
    net = EfficientDCP(NetConfig(**TINY))
    version = save_coarse_model(tmp_path / "edcp-test.pt", net, {"n_points": 64, "centre": "per_cloud"}, half=False)
    model = load_coarse_model(tmp_path / "edcp-test.pt")
    assert model.version == version and version.startswith("edcp-test-")
    assert model.metadata["net"]["emb_dims"] == 32 and (tmp_path / "edcp-test.json").is_file()
    rng = np.random.default_rng(2)
    a, b = _shape(rng) * 40, _shape(rng) * 40
    T = model.predict(a, b)
    assert se3.is_rigid(T) and np.allclose(T, load_coarse_model(tmp_path / "edcp-test.pt").predict(a, b))
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pt"):
        load_coarse_model(tmp_path / "bad.pt")
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_coarse_model(tmp_path / "missing.pt")


def test_training_loop_checkpoints_resumes_and_writes_weights(tmp_path):
    rng = np.random.default_rng(3)
    pool = [(p * 30.0, p * 30.0) for p in (_shape(rng, 80) for _ in range(3))]
    cfg = TrainConfig(net=NetConfig(**TINY), name="edcp-tiny", n_points=32, batch_size=2, steps=3, val_every=2)
    meta = train(cfg, tmp_path / "w", tmp_path / "work", pools=(pool, pool[:2]))
    assert meta["steps"] == 3 and (tmp_path / "work" / "edcp-tiny" / "last.pt").is_file()
    meta = train(cfg.model_copy(update={"steps": 5}), tmp_path / "w", tmp_path / "work", pools=(pool, pool[:2]))
    assert meta["steps"] == 5 and [h["step"] for h in meta["history"]] == [2, 3, 4, 5]
    model = load_coarse_model(tmp_path / "w" / "edcp-tiny.pt")
    assert model.metadata["n_points"] == 32 and model.metadata["val_best"]["step"] in (2, 3, 4, 5)


def test_hard_example_mining_draws_pairs_by_their_last_error_and_resumes_with_it(tmp_path):
    import json

    from registration.coarse.train import hard_weights

    # A pair 20 deg off is drawn 20x as often as one 1 deg off; one not drawn yet reads as the mean of the drawn
    # (7), and 0 deg as the 0.1 floor, so every pair stays in the stream.
    np.testing.assert_allclose(hard_weights([20.0, 1.0, None, 0.0]), np.array([20, 1, 7, 0.1]) / 28.1)
    np.testing.assert_allclose(hard_weights([None, None]), [0.5, 0.5])
    rng = np.random.default_rng(4)
    pool = [(p * 30.0, p * 30.0) for p in (_shape(rng, 80) for _ in range(3))]
    cfg = TrainConfig(net=NetConfig(**TINY), name="edcp-hard", n_points=32, batch_size=2, steps=3, val_every=2,
                      hard_fraction=1.0)  # fmt: skip
    train(cfg, tmp_path / "w", tmp_path / "work", pools=(pool, pool[:2]))
    ck = torch.load(tmp_path / "work" / "edcp-hard" / "last.pt", weights_only=True)
    errs = json.loads(ck["state"])["pair_err_deg"]
    assert len(errs) == 3 and any(e is not None for e in errs)
    assert all(0.0 <= e <= 180.0 for e in errs if e is not None)
    meta = train(cfg.model_copy(update={"steps": 5}), tmp_path / "w", tmp_path / "work", pools=(pool, pool[:2]))
    assert [h["step"] for h in meta["history"]] == [2, 3, 4, 5]
    assert load_coarse_model(tmp_path / "w" / "edcp-hard.pt").metadata["train_config"]["hard_fraction"] == 1.0


def test_a_fine_tune_starts_from_the_given_weights_and_refuses_another_network(tmp_path):
    rng = np.random.default_rng(4)
    pool = [(p * 30.0, p * 30.0) for p in (_shape(rng, 80) for _ in range(3))]
    cfg = TrainConfig(net=NetConfig(**TINY), name="edcp-tiny", n_points=32, batch_size=2, steps=2, val_every=2)
    train(cfg, tmp_path / "w", tmp_path / "work", pools=(pool, pool[:2]))
    start = load_coarse_model(tmp_path / "w" / "edcp-tiny.pt").net.state_dict()
    # lr ~0: the fine-tuned net is its starting point (fp16 on disk), not a fresh init.
    tune = cfg.model_copy(update={"name": "edcp-tune", "init_weights": str(tmp_path / "w" / "edcp-tiny.pt"),
                                  "lr": 1e-12, "lr_min": 0.0, "warmup_steps": 0})  # fmt: skip
    train(tune, tmp_path / "w", tmp_path / "work", pools=(pool, pool[:2]))
    tuned_model = load_coarse_model(tmp_path / "w" / "edcp-tune.pt")
    assert tuned_model.metadata["init_version"] == load_coarse_model(tmp_path / "w" / "edcp-tiny.pt").version
    tuned = tuned_model.net.state_dict()
    assert all(torch.allclose(tuned[k], start[k], atol=1e-3) for k in start)
    fresh = EfficientDCP(NetConfig(**TINY)).state_dict()
    assert not all(torch.allclose(fresh[k], start[k], atol=1e-3) for k in start)
    wider = tune.model_copy(update={"name": "edcp-wider", "net": NetConfig(**{**TINY, "emb_dims": 64})})
    with pytest.raises(ValueError, match="edcp-tiny.pt: its network"):
        train(wider, tmp_path / "w", tmp_path / "work", pools=(pool, pool[:2]))


def test_shipped_weights_load_and_beat_identity_on_generated_pairs():
    from registration.synthetic import make_pair

    model = load_coarse_model()
    assert model.attention == "efficient" and model.version.startswith("edcp-")
    err_net, err_id = [], []
    for seed in range(4):
        pair = make_pair(3_000_000 + seed, n_points=3000, noise_mm=0.1)  # the table 1 protocol, test split
        T = model.predict(pair.source, pair.target, iterations=2)
        err_net.append(metrics.rotation_error_deg(T, pair.T_target_source))
        err_id.append(metrics.rotation_error_deg(np.eye(4), pair.T_target_source))
    assert np.mean(err_net) < 0.5 * np.mean(err_id), (err_net, err_id)


def test_the_robust_head_beats_dcps_head_and_the_consensus_beats_both_with_the_shipped_weights():
    from registration.synthetic import make_pair

    model = load_coarse_model()
    err = {"dcp": [], "robust": [], "consensus": []}
    for seed in range(8):  # validation split pairs, like the ones the head's parameters were chosen on
        pair = make_pair(2_000_600 + seed, n_points=3000, noise_mm=0.1, rotation="per_axis")
        for name, head in (("dcp", DCP_HEAD), ("robust", HeadConfig())):
            T = model.predict(pair.source, pair.target, head=head, consensus=NO_CONSENSUS)
            err[name].append(metrics.rotation_error_deg(T, pair.T_target_source))
        T = model.predict(pair.source, pair.target)
        err["consensus"].append(metrics.rotation_error_deg(T, pair.T_target_source))
    assert np.mean(err["robust"]) < 0.85 * np.mean(err["dcp"]), err
    assert np.median(err["consensus"]) < 0.85 * np.median(err["robust"]), err


def test_passes_that_do_not_settle_fall_back_to_the_first():
    # Two of the validation pairs the threshold was chosen on (drawn as bench coarse's table 1 pairs): on a pump body
    # the passes walk about its bore (v4 weights: 3.8, 13.9, 21.7 deg off; v3: 4.9, 27, 60; v6 with the consensus:
    # 2.6 -> 12.2 after three); on a bracket they settle (6.2 -> 0.3 deg off after three; with the consensus 1.4 ->
    # 1.0).
    from registration.synthetic import make_pair

    model = load_coarse_model()
    for seed, family in ((2_000_515, "pump_body"), (2_000_510, "bracket")):
        p = make_pair(seed, n_points=6000, noise_mm=0.1, rotation="per_axis", scale_range=(0.95, 1.05))
        assert p.family == family
        one, three = (model.predict(p.source, p.target, iterations=k) for k in (1, 3))
        settled = model.predict(p.source, p.target, **SETTLED_PASSES)
        err = {k: metrics.rotation_error_deg(T, p.T_target_source) for k, T in (("1", one), ("3", three))}
        if family == "pump_body":
            assert err["3"] > 10.0 and err["1"] < 5.0, err
            np.testing.assert_allclose(settled, one)
        else:
            assert err["3"] < min(2.0, err["1"]), err
            np.testing.assert_allclose(settled, three)


def test_predict_from_a_start_pose_is_the_network_on_the_posed_source():
    # The coarse stage's rescue runs the network from the source's quarter turns (T_init): the same subsample, posed
    # first, then the network the rest of the way.
    from registration.synthetic import make_pair

    p = make_pair(3_600_001, family="bracket", n_points=3000, noise_mm=0.05, rotation="uniform")
    model = load_coarse_model()
    T0 = se3.make_T(se3.rotation_about_axis(np.array([1.0, 2.0, 0.5]), 90.0), np.array([5.0, -3.0, 2.0]))
    a = model.predict(p.source, p.target, T_init=T0)
    b = model.predict(se3.apply(T0, p.source), p.target) @ T0
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_the_retraining_task_registers_a_challenger_and_keeps_the_better_champion(tmp_path):
    # The monthly train-coarse flow's task, without Ray: a 2-step challenger against the shipped champion, both
    # scored through the inference head on the same held-out poses; the worse one is registered, not promoted.
    from storage.models import SHIPPED_VERSION, ModelRegistry
    from tasks.training import fit_coarse_task

    cfg = TrainConfig(net=NetConfig(**TINY), name="edcp-tiny", n_points=32, batch_size=2, steps=2, val_every=2,
                      train_pairs=2, val_pairs=3, data=DataConfig(points_per_view=600))  # fmt: skip
    report = fit_coarse_task.fn(cfg.model_dump(mode="json"), str(tmp_path / "work"), str(tmp_path / "models"))
    ch, cp = report["scores"]["challenger"], report["scores"]["champion"]
    assert report["champion_before"] == SHIPPED_VERSION and report["version"] == "v1"
    assert cp["mean_rot_err_deg"] < ch["mean_rot_err_deg"] and report["promoted"] is False
    registry = ModelRegistry(tmp_path / "models")
    assert registry.champion("coarse")[0] == SHIPPED_VERSION
    assert registry.get("coarse", "v1").metadata["held_out"]["champion"] == cp


def test_the_retraining_task_can_fine_tune_the_champion(tmp_path):
    # The schedule's default: the champion's own network and point count, continued through the inference head.
    from storage.models import SHIPPED_VERSION, ModelRegistry
    from tasks.training import fit_coarse_task

    cfg = TrainConfig(name="edcp-ft", batch_size=1, steps=1, val_every=1, train_pairs=1, val_pairs=2, seed=3,
                      lr=1e-9, lr_min=0.0, warmup_steps=0, data=DataConfig(points_per_view=800))  # fmt: skip
    report = fit_coarse_task.fn(cfg.model_dump(mode="json"), str(tmp_path / "work"), str(tmp_path / "models"), True)
    shipped = load_coarse_model()
    assert report["fine_tuned_from"] == SHIPPED_VERSION and report["seed"] == 3
    tuned = ModelRegistry(tmp_path / "models").get("coarse", report["version"]).metadata
    assert tuned["init_version"] == shipped.version and tuned["n_points"] == shipped.metadata["n_points"]
    assert tuned["sampling"] == shipped.metadata.get("sampling", "random")  # v6: fps
    assert tuned["train_config"]["net"] == shipped.net.cfg.model_dump(mode="json")
    assert tuned["train_config"]["train_head"] == HeadConfig().model_dump(mode="json")
    # lr ~0: the challenger is the champion, so both score alike on the same held-out poses.
    ch, cp = report["scores"]["challenger"], report["scores"]["champion"]
    assert abs(ch["mean_rot_err_deg"] - cp["mean_rot_err_deg"]) < 0.05 * cp["mean_rot_err_deg"] + 0.05
    with pytest.raises(ValueError, match="seed 20"):
        fit_coarse_task.fn({**cfg.model_dump(mode="json"), "seed": 20}, str(tmp_path / "w2"), str(tmp_path / "m2"))


def test_train_coarse_cli_trains_through_the_chosen_head_and_refuses_an_unknown_one(tmp_path):
    import json

    from typer.testing import CliRunner

    from medpnet.cli import app

    args = ["train", "coarse", "--steps", "2", "--train-pairs", "2", "--n-points", "32", "--threads", "1", "--quiet"]
    args += ["--out", str(tmp_path / "w"), "--work-dir", str(tmp_path / "work"), "--name", "edcp-cli"]
    res = CliRunner().invoke(app, [*args, "--train-head", "robust"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout[res.stdout.index("{") :])
    model = load_coarse_model(out["weights"])
    assert out["steps"] == 2 and model.version == out["version"]
    assert model.metadata["train_config"]["train_head"] == HeadConfig().model_dump(mode="json")
    bad = CliRunner().invoke(app, [*args, "--train-head", "soft"])
    assert bad.exit_code != 0 and "--train-head must be dcp or robust" in bad.output
    weighted = CliRunner().invoke(
        app,
        [*args, "--name", "edcp-pumps", "--family-weight", "pump_body=2.5", "--val-pairs", "3", "--sampling", "fps"],
    )
    assert weighted.exit_code == 0, weighted.output
    model = load_coarse_model(tmp_path / "w" / "edcp-pumps.pt")
    assert model.metadata["train_config"]["data"]["family_weights"] == {"pump_body": 2.5}
    assert model.metadata["sampling"] == "fps"  # and predict draws its points so by default
    bad = CliRunner().invoke(app, [*args, "--sampling", "grid"])
    assert bad.exit_code != 0 and "--sampling must be random or fps" in bad.output
    assert model.metadata["train_config"]["val_pairs"] == 3 and list((tmp_path / "work").glob("**/pool-val-3-*"))
    bad = CliRunner().invoke(app, [*args, "--val-pairs", "0"])
    assert bad.exit_code != 0 and "--val-pairs" in bad.output and "Traceback" not in bad.output
    bad = CliRunner().invoke(app, [*args, "--family-weight", "pump=2"])
    assert bad.exit_code != 0 and "families are" in bad.output and "Traceback" not in bad.output
    for radii in ("0.05,big", "0.05,1.5"):
        bad = CliRunner().invoke(app, [*args, "--shape-radii", radii])
        assert bad.exit_code != 0 and "--shape-radii" in bad.output and "Traceback" not in bad.output


def test_a_weighted_pool_draws_its_families_in_proportion_and_the_default_pool_is_unchanged():
    from registration.coarse.train import pool_families
    from registration.synthetic.parts import FAMILIES

    assert pool_families("train", 5, DataConfig()) == [None] * 5  # make_pair's own draw: the pools as before
    drawn = pool_families("train", 4000, DataConfig(family_weights={"pump_body": 3.0, "cover": 0.0}))
    share = {f: drawn.count(f) / len(drawn) for f in FAMILIES}
    assert share["cover"] == 0 and abs(share["pump_body"] - 3 / 6) < 0.03
    assert all(abs(share[f] - 1 / 6) < 0.03 for f in ("gearbox_housing", "bracket", "manifold"))
    assert drawn == pool_families("train", 4000, DataConfig(family_weights={"pump_body": 3.0, "cover": 0.0}))
    with pytest.raises(ValueError, match="families are"):
        DataConfig(family_weights={"pump_body": 0.0, **{f: 0.0 for f in FAMILIES}})


def test_a_pose_can_be_sampled_at_two_point_counts_and_either_sampling():
    rng = np.random.default_rng(5)
    p = _shape(rng, 200) * 30.0

    def draw(n, sampling="random"):
        return pose_sample(p, p.copy(), DataConfig(), n, np.random.default_rng(1), np.random.default_rng(2), sampling)

    (_, _, T_a), (s_b, t_b, T_b), (s_f, t_f, T_f) = draw(32), draw(64), draw(64, "fps")
    # One rotation; the normalised translation follows each subsample's own centroids.
    assert np.allclose(T_a[:3, :3], T_b[:3, :3]) and len(s_b) == len(t_b) == 64
    assert np.allclose(T_f[:3, :3], T_b[:3, :3]) and len(s_f) == len(t_f) == 64
    assert len(np.unique(s_f, axis=0)) == 64  # no point drawn twice


def test_farthest_point_sampling_is_the_greedy_spread_and_predict_follows_the_trained_sampling(tmp_path):
    from registration.coarse.model import farthest_point_sample, subsample

    rng = np.random.default_rng(6)
    p = _shape(rng, 300) * 30.0
    # The reference: each pick the point farthest from all picks so far.
    ref = [7]
    for _ in range(39):
        ref.append(int(np.argmax(np.min(np.linalg.norm(p[:, None] - p[ref][None], axis=2), axis=1))))
    assert np.array_equal(farthest_point_sample(p, 40, 7), p[ref])

    def cover(q):  # the farthest any point of the cloud lies from the subsample
        return np.linalg.norm(p[:, None] - q[None], axis=2).min(axis=1).max()

    assert cover(subsample(p, 40, np.random.default_rng(0), "fps")) < 0.7 * cover(p[rng.choice(300, 40)])

    torch.manual_seed(0)
    net = EfficientDCP(NetConfig(**TINY))
    save_coarse_model(tmp_path / "edcp-fps.pt", net, {"n_points": 64, "sampling": "fps"}, half=False)
    save_coarse_model(tmp_path / "edcp-rnd.pt", net, {"n_points": 64}, half=False)
    fps, rnd = load_coarse_model(tmp_path / "edcp-fps.pt"), load_coarse_model(tmp_path / "edcp-rnd.pt")
    a, b = p, se3.apply(se3.make_T(se3.random_rotation_per_axis(rng, 30.0), [5.0, 0, 0]), p)
    assert np.allclose(fps.predict(a, b), rnd.predict(a, b, sampling="fps"))
    assert np.allclose(rnd.predict(a, b), fps.predict(a, b, sampling="random"))
    assert not np.allclose(fps.predict(a, b), rnd.predict(a, b))


# ---- local-shape input channels (`NetConfig.shape_radii`) ----------------------------------------------------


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
