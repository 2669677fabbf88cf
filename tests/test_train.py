"""A tiny training run on synthetic rows: the negative ELBO goes down and the net beats physics."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from fsae_wheelload import features as feat
from fsae_wheelload.history import DEFAULT_LAGS
from fsae_wheelload.window import DPC_DIM
from tools.train.train import TrainConfig, default_config, fit, predict


def synthetic(n: int, seed: int, labelled: float = 1.0) -> dict:
    rng = np.random.default_rng(seed)
    f = rng.normal(size=(n, feat.N_FEATURES))
    now = rng.normal(size=(n, DPC_DIM))
    prev = now - 0.1 * rng.normal(size=(n, DPC_DIM))
    phys = 700 + 100 * f[:, :4]
    truth = phys + 60 * np.tanh(f[:, 4:8]) + 40 * (now[:, 1:5] - prev[:, 1:5]) * 10 + rng.normal(0, 5, (n, 4))
    lab = rng.random(n) < labelled
    mask = np.zeros((n, 2), np.float32)
    return {"features": f, "history": f[:, None, :].repeat(len(DEFAULT_LAGS), 1).astype(np.float32), "mask": mask,
            "dpc_now": now, "dpc_prev": prev, "fz_phys": phys, "fz_basic": phys, "f_vert": truth.sum(1) + rng.normal(0, 30, n),
                "fz_true": np.where(lab[:, None], truth, np.nan), "labelled": lab, "seg": np.arange(n) // 200}


def test_ridge_skip_is_the_closed_form_fit_and_stays_frozen():
    """A residual linear in the features: the skip alone (fitted by ridge before the MLP) reaches the
    noise floor on val, and with skip_fit='ridge' training leaves it exactly as fitted."""
    from tools.train.network import DamperBPINN
    from tools.train.ridge_skip import fit_skip_ridge
    from tools.train.train import fit_normalisation, to_tensors

    def linear(n, seed):
        d = synthetic(n, seed)
        f = d["features"]
        d["fz_true"] = d["fz_phys"] + 50.0 * f[:, 4:8] - 30.0 * f[:, 8:9] + np.random.default_rng(seed).normal(0, 5, (n, 4))
        return d
    tr, va = linear(4000, 0), linear(1000, 1)
    cfg = default_config(hidden=(16,), dpc_hidden=8, linear_skip=True, mlp_bound=2.0)
    net = DamperBPINN(cfg, fit_normalisation(tr, "linkage", 5.0))
    info = fit_skip_ridge(net, to_tensors(tr, "linkage"), to_tensors(va, "linkage"))
    assert info["val_rmse_skip"] < 6.0 and info["val_rmse_linkage"] > 40.0
    assert not net.skip.weight.requires_grad
    net2, hist = fit(cfg, tr, va, TrainConfig(max_steps=200, eval_every=100, batch=256), progress=False)
    assert hist["skip"]["frozen"] and abs(hist["skip"]["val_rmse_skip"] - info["val_rmse_skip"]) < 1e-6
    assert torch.equal(net2.skip.weight, net.skip.weight) and torch.equal(net2.skip.bias, net.skip.bias)


def test_sigma_level_map_calibrates_each_sigma_level_and_never_lowers_a_larger_sigma():
    """Errors whose spread grows faster than the model's sigma (small sigmas too narrow, large ones too wide,
    as the pooled passenger model's were on val): after the per-sigma-level map each level of held-out rows
    covers ~95 %, the mapped sigma rises with sigma; too few rows, or every level already in the band, leave
    the map out."""
    from tools.train.network import Normalisation, apply_sigma_map
    from tools.train.train import SIGMA_MAP_BINS, SIGMA_MAP_MIN_PER_BIN, sigma_map_knots

    rng = np.random.default_rng(3)

    def rows(n):
        sigma = np.exp(rng.uniform(np.log(10.0), np.log(400.0), (n, 4)))
        true = 0.51 * sigma * (sigma / 60.0) ** -0.7  # 1.96 sigma: ~73 % at the smallest, ~100 % at the largest
        return rng.normal(size=(n, 4)) * true, sigma, true

    err, sigma, _ = rows(20000)
    x, y = sigma_map_knots(err, sigma)
    assert len(x) == SIGMA_MAP_BINS and np.all(np.diff(x) > 0) and np.all(np.diff(y) >= 0)
    norm = Normalisation([], [], [], [], [], [], sig_map_x=x, sig_map_y=y)
    mapped = lambda s: np.sqrt(apply_sigma_map(torch.as_tensor(s ** 2), norm).numpy())
    err2, sigma2, _ = rows(20000)  # fresh rows: the map is not judged on the rows it was fitted on
    before, after = np.abs(err2) <= 1.96 * sigma2, np.abs(err2) <= 1.96 * mapped(sigma2)
    lo, hi = sigma2 < 18.0, sigma2 > 150.0
    assert before[lo].mean() < 0.92 and before[hi].mean() > 0.98  # the problem is there
    for k in (lo, hi, ~lo & ~hi):
        assert 0.93 <= after[k].mean() <= 0.97
    grid = np.exp(np.linspace(np.log(1.0), np.log(5000.0), 400))[:, None].repeat(4, 1)
    assert np.all(np.diff(mapped(grid)[:, 0]) > 0)  # monotone, tails included
    few = SIGMA_MAP_BINS * SIGMA_MAP_MIN_PER_BIN // 4 - 1  # fewer (row, corner) values than the bins need
    assert sigma_map_knots(err[:few], sigma[:few]) == ([], [])
    assert torch.equal(apply_sigma_map(torch.ones(2, 4), Normalisation([], [], [], [], [], [])), torch.ones(2, 4))
    gauss = rng.normal(size=(20000, 4))  # errors as sigma says at every level: every bin in the band, no map
    assert sigma_map_knots(gauss * sigma, sigma) == ([], [])


def test_ridge_penalty_is_chosen_by_leave_one_segment_out_plus_val():
    """fit_skip_ridge's lambda is the argmin of the squared error summed over val (fit on all train)
    and over each train segment held out in turn (fit on the rest), as a plain numpy re-derivation
    over the same grid gives it; without segment ids it falls back to val alone."""
    from tools.train.network import DamperBPINN
    from tools.train.ridge_skip import LAMBDAS, fit_skip_ridge
    from tools.train.train import fit_normalisation, to_tensors

    def noisy(n, seed):  # 4 train segments, a residual linear in 4 of ~360 columns: the penalty matters
        d = synthetic(n, seed)
        d["fz_true"] = d["fz_phys"] + 50.0 * d["features"][:, 4:8] + np.random.default_rng(seed).normal(0, 40, (n, 4))
        return d
    tr, va = noisy(800, 3), noisy(200, 4)
    net = DamperBPINN(default_config(hidden=(16,), dpc_hidden=8, linear_skip=True), fit_normalisation(tr, "linkage", 5.0))
    tt, tv = to_tensors(tr, "linkage"), to_tensors(va, "linkage")
    info = fit_skip_ridge(net, tt, tv)
    with torch.no_grad():
        xs = [torch.cat([net.normalised(t["history"], t["mask"])[0].reshape(len(t["history"]), -1), t["mask"]],
                        -1).double().numpy() for t in (tt, tv)]
    s = net.res_scale.double().numpy()
    xa = [np.c_[x, np.ones(len(x))] for x in xs]
    ra = [((t["fz_true"] - t["fz_phys"]).double().numpy() / s) for t in (tt, tv)]
    pen = np.r_[np.maximum(xs[0].var(0), 1e-12), 0.0]  # the intercept is not penalised
    seg = tr["seg"]

    def solve(x, r, lam):
        return np.linalg.solve(x.T @ x + lam * len(x) * np.diag(pen) + 1e-9 * np.eye(x.shape[1]), x.T @ r)

    def err(lam):
        e = (((xa[1] @ solve(xa[0], ra[0], lam) - ra[1]) * s) ** 2).sum()
        for j in np.unique(seg):
            k = seg == j
            e += (((xa[0][k] @ solve(xa[0][~k], ra[0][~k], lam) - ra[0][k]) * s) ** 2).sum()
        return e
    errs = [err(lam) for lam in LAMBDAS]
    assert info["lambda"] == LAMBDAS[int(np.argmin(errs))] and info["lambda_folds"] == len(np.unique(seg)) + 1
    val_only = [(((xa[1] @ solve(xa[0], ra[0], lam) - ra[1]) * s) ** 2).sum() for lam in LAMBDAS]
    assert np.argmin(val_only) != np.argmin(errs)  # the data tell the two rules apart
    info2 = fit_skip_ridge(net, {k: v for k, v in tt.items() if k != "seg"}, tv)
    assert info2["lambda"] == LAMBDAS[int(np.argmin(val_only))] and info2["lambda_folds"] == 1


def test_linear_target_keeps_the_mlp_and_takes_over_outside_the_envelope():
    """ModelConfig.linear_target: the same training gives bit-identical MLP weights to the default
    model's (the ridge is not in the loss), the ridge is the closed-form fit, the envelope is the
    linear target's (LINEAR_TARGET_ENVELOPE), and far outside it the estimate is physics + the linear
    part where the default model returns physics-only."""
    from tools.train.train import LINEAR_TARGET_ENVELOPE

    def linear(n, seed):
        d = synthetic(n, seed)
        f = d["features"]
        d["fz_true"] = d["fz_phys"] + 50.0 * f[:, 4:8] + np.random.default_rng(seed).normal(0, 5, (n, 4))
        return d
    tr, va = linear(3000, 0), linear(800, 1)
    tc = TrainConfig(max_steps=200, eval_every=100, batch=256)
    base = default_config(hidden=(16,), dpc_hidden=8)
    net0, h0 = fit(base, tr, va, tc, progress=False)
    net1, h1 = fit(default_config(hidden=(16,), dpc_hidden=8, linear_target=True), tr, va, tc, progress=False)
    sd0, sd1 = net0.state_dict(), net1.state_dict()
    for k, v in sd0.items():
        if k not in ("cal_model", "cal_phys"):  # the calibration is on each model's own blended output
            assert torch.equal(v, sd1[k]), k
    assert set(sd1) - set(sd0) == {"skip.weight", "skip.bias", "lin_lo", "lin_hi"} and h1["skip"]["frozen"]
    res = (tr["fz_true"] - tr["fz_phys"])[tr["labelled"]]  # the bound: the training residual range per corner
    np.testing.assert_allclose(np.array(h1["skip"]["bound_N"]), np.c_[res.min(0), res.max(0)], rtol=1e-5)
    assert h1["skip"]["val_rmse_skip"] < 8.0 and h0["best_val_rmse"] == h1["best_val_rmse"]
    n = net1.norm
    assert (n.env_d0, n.env_d1, n.env_d2) == LINEAR_TARGET_ENVELOPE
    far = {k: (v[:50].copy() if isinstance(v, np.ndarray) else v) for k, v in va.items()}
    far["history"][:, :, 20] += 1e3  # a feature far outside its training range: full blend
    m0, _ = predict(net0, far, "linkage", mc=False)
    m1, _ = predict(net1, far, "linkage", mc=False)
    np.testing.assert_allclose(m0, far["fz_phys"], atol=1e-3)  # the default: physics-only
    with torch.no_grad():
        lin = net1.res_scale * net1.linear_residual(torch.as_tensor(far["history"]), torch.as_tensor(far["mask"]))
    np.testing.assert_allclose(m1, far["fz_phys"] + lin.numpy(), rtol=1e-5, atol=1e-2)
    # the channels the linear part rides on, far out: it stops at the training residual range
    far["history"][:, :, 4:8] += 1e3
    m1, _ = predict(net1, far, "linkage", mc=False)
    np.testing.assert_allclose(m1 - far["fz_phys"], np.broadcast_to(res.max(0), m1.shape), rtol=1e-4, atol=1e-2)


def test_one_vehicle_model_has_the_linear_part_in_its_residual_and_as_its_target():
    """train.ONE_VEHICLE: the frozen ridge in the MLP's residual *and* as the clipped blend target. Inside
    the envelope the mean pass is physics + s (B tanh(o / B) + the clipped linear part); far outside, physics
    + the linear part alone; explicit options win over the defaults."""
    from dataclasses import replace

    from tools.train.network import DamperBPINN
    from tools.train.train import LINEAR_TARGET_ENVELOPE, ONE_VEHICLE

    cfg = default_config(one_vehicle=True, hidden=(16,), dpc_hidden=8)
    assert all(getattr(cfg, k) == v for k, v in ONE_VEHICLE.items())
    assert not default_config(one_vehicle=True, linear_skip=False).linear_skip
    assert not any((default_config().linear_skip, default_config().linear_target, default_config().mlp_bound))

    def linear(n, seed):
        d = synthetic(n, seed)
        d["fz_true"] = d["fz_phys"] + 50.0 * d["features"][:, 4:8] + np.random.default_rng(seed).normal(0, 5, (n, 4))
        return d
    tr, va = linear(3000, 0), linear(800, 1)
    net, h = fit(cfg, tr, va, TrainConfig(max_steps=200, eval_every=100, batch=256), progress=False)
    assert h["skip"]["frozen"] and not net.skip.weight.requires_grad and h["skip"]["val_rmse_skip"] < 8.0
    assert (net.norm.env_d0, net.norm.env_d1, net.norm.env_d2) == LINEAR_TARGET_ENVELOPE
    f32 = lambda k: torch.as_tensor(np.asarray(va[k], np.float32))
    with torch.no_grad():
        r, _ = net(f32("history"), f32("dpc_now"), f32("dpc_prev"), f32("mask"))
        lin = net.linear_residual(f32("history"), f32("mask"))
        target_only = DamperBPINN(replace(cfg, linear_skip=False), net.norm)  # the same weights, no skip in r
        target_only.load_state_dict(net.state_dict())
        r_mlp, _ = target_only(f32("history"), f32("dpc_now"), f32("dpc_prev"), f32("mask"))
    np.testing.assert_allclose((r - r_mlp)[0].numpy(), lin.numpy(), atol=1e-5)  # the residual carries the part
    assert np.abs(r_mlp.numpy()).max() < ONE_VEHICLE["mlp_bound"] and np.abs(lin.numpy()).max() > 0.1
    raw, _ = predict(net, va, "linkage", mc=False, envelope=False)  # the mean pass carries both parts
    np.testing.assert_allclose(raw, va["fz_phys"] + (net.res_scale * r[0]).numpy(), rtol=1e-5, atol=1e-2)
    far = {k: (v[:50].copy() if isinstance(v, np.ndarray) else v) for k, v in va.items()}
    far["history"][:, :, 4:8] += 1e3  # the channels the linear part rides on, far out: full blend, clipped
    m, _ = predict(net, far, "linkage", mc=False)
    res = (tr["fz_true"] - tr["fz_phys"])[tr["labelled"]]
    np.testing.assert_allclose(m - far["fz_phys"], np.broadcast_to(res.max(0), m.shape), rtol=1e-4, atol=1e-2)


def test_tiny_training_reduces_loss():
    tr, va = synthetic(4000, 0), synthetic(1000, 1)
    cfg = default_config(hidden=(32, 32), dpc_hidden=16)
    net, hist = fit(cfg, tr, va, TrainConfig(max_steps=1000, eval_every=100, batch=256, patience=10), progress=False)
    assert hist["loss"][-1] < hist["loss"][0]
    m, s = predict(net, va, "linkage", k=8)
    rmse_net = np.sqrt(np.mean((m - va["fz_true"]) ** 2))
    rmse_phys = np.sqrt(np.mean((va["fz_phys"] - va["fz_true"]) ** 2))
    assert rmse_net < 0.8 * rmse_phys
    assert np.isfinite(s).all() and (s > 0).all()


@pytest.mark.slow
def test_cli_on_a_small_simulated_dataset(tmp_path):
    from fsae_wheelload.onnx_model import read_metadata
    from tools.sim.generate import small_dataset
    from tools.train.__main__ import main

    data = tmp_path / "sim"
    small_dataset(data, n_segments=6, duration=3.0)
    out = tmp_path / "m.onnx"
    assert main(["--data", str(data), "--out", str(out), "--cache", str(tmp_path / "cache"), "--max-steps", "200",
                 "--no-progress", "--checkpoint", str(tmp_path / "ck.pt")]) == 0
    assert out.stat().st_size < 2_000_000
    assert "Held-out test metrics" in (tmp_path / "model_card.md").read_text()
    assert read_metadata(out)["training_data_hash"]
    # training writes the fused per-trigger graph (model v2: history + presence mask) beside the network
    from fsae_wheelload.fused import file_sha256, fused_path

    fused_meta = read_metadata(fused_path(out))
    assert fused_meta["network_sha256"] == file_sha256(out) and fused_meta["history_lags"]
    assert f"`{fused_path(out).name}`" in (tmp_path / "model_card.md").read_text()


def test_same_data_and_seed_give_identical_onnx_bytes(tmp_path):
    """Determinism: two trainings on the same rows with the same seed -> byte-identical ONNX files."""
    from tools.train.export import export_onnx

    tr, va = synthetic(1500, 0), synthetic(400, 1)
    cfg = default_config(hidden=(16, 16), dpc_hidden=8)
    outs = []
    for i in range(2):
        net, hist = fit(cfg, tr, va, TrainConfig(max_steps=120, eval_every=40, batch=128), progress=False)
        assert hist["stopped"] in ("max_steps", "early_stop") and "calibration" in hist
        p = tmp_path / f"m{i}.onnx"
        export_onnx(net, p, n_samples=8, vehicle_hash="v", lut_hash="l", training_data_hash="d")
        outs.append(p.read_bytes())
    assert outs[0] == outs[1]
    net, _ = fit(cfg, tr, va, TrainConfig(max_steps=120, eval_every=40, batch=128, seed=1), progress=False)
    export_onnx(net, tmp_path / "s1.onnx", n_samples=8, vehicle_hash="v", lut_hash="l", training_data_hash="d")
    assert (tmp_path / "s1.onnx").read_bytes() != outs[0]


def test_physics_sigma_options():
    from tools.train.train import physics_weights

    tr = synthetic(500, 0)
    emp = physics_weights(tr, "linkage", 1.0, "empirical")
    assert not emp.learned and min(emp.sigma_link) > 5
    assert physics_weights(tr, "linkage", 1.0, "learned").learned
    fixed = physics_weights(tr, "linkage", 0.5, "30")
    assert fixed.sigma_link == [30.0] * 4 and fixed.weight == 0.5
    with pytest.raises(ValueError, match="physics sigma"):
        physics_weights(tr, "linkage", 1.0, "wrong")
