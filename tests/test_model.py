"""Damper-B-PINN pieces (torch, tools/train) and the ONNX runtime backend (fsae_wheelload.onnx_model)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from fsae_wheelload import features as feat
from fsae_wheelload.features import ModelInputs
from fsae_wheelload.onnx_model import ModelError, OnnxBackend, lut_hash, read_metadata
from fsae_wheelload.physics.lut import load_lut
from fsae_wheelload.physics.vehicle import load_vehicle
from fsae_wheelload.window import DPC_DIM
from tools.train.export import export_onnx, torch_predict
from tools.train.losses import PhysicsWeights, elbo_terms
from tools.train.network import DPC, BayesLinear, DamperBPINN, ModelConfig, Normalisation, ns_multiplier

ROOT = Path(__file__).resolve().parents[1]
VEH = ROOT / "models" / "fs_car" / "vehicle.toml"
F = feat.N_FEATURES


def _net(seed: int = 0, **kw) -> DamperBPINN:
    torch.manual_seed(seed)
    norm = Normalisation([0.0] * F, [1.0] * F, [0.0] * DPC_DIM, [1.0] * DPC_DIM, [1.0] * DPC_DIM, [100.0] * 4)
    net = DamperBPINN(ModelConfig(F, DPC_DIM, hidden=(32, 32), group_features=feat.GROUP_FEATURES, **kw), norm)
    with torch.no_grad():  # an "untrained" net is nearly the identity; perturb so tests see something
        for p in net.parameters():
            p += 0.3 * torch.randn_like(p)
    return net


L = len(ModelConfig(F, DPC_DIM).lags)


def _inputs(b: int, seed: int = 1) -> dict:
    rng = np.random.default_rng(seed)
    return {"history": rng.normal(size=(b, L, F)), "dpc_now": rng.normal(size=(b, DPC_DIM)),
            "dpc_prev": rng.normal(size=(b, DPC_DIM)), "fz_phys": rng.uniform(300, 1200, (b, 4)),
            "mask": (rng.random((b, 2)) < 0.5).astype(float)}


@pytest.fixture(scope="module")
def vehicle_lut():
    v = load_vehicle(VEH)
    return v, load_lut(VEH.parent / "hardpoints_lut.npz", v)


@pytest.fixture(scope="module")
def onnx_file(tmp_path_factory, vehicle_lut):
    v, lut = vehicle_lut
    net = _net()
    p = tmp_path_factory.mktemp("m") / "m.onnx"
    export_onnx(net, p, n_samples=32, vehicle_hash=v.file_hash, lut_hash=lut_hash(lut), training_data_hash="test")
    return net, p


def test_ns_dropout_bounds_and_mean():
    h = torch.randn(100000, dtype=torch.float64) * 3.0  # float64: the open bounds are resolvable
    m = ns_multiplier(h)
    assert float(m.min()) > 0.5 and float(m.max()) < 1.0
    assert float(ns_multiplier(torch.zeros(1))) == pytest.approx(0.75)
    assert float(m.mean()) == pytest.approx(0.75, abs=3e-3)  # E[H] = 0.75 for any sigma


def test_dpc_shapes_and_identity_init():
    d = DPC(DPC_DIM, 16, (32, 24))
    out = d(torch.randn(5, DPC_DIM), torch.randn(5, DPC_DIM))
    assert [tuple(g.shape) for g, _ in out] == [(5, 32), (5, 24)]
    assert [tuple(b.shape) for _, b in out] == [(5, 32), (5, 24)]
    assert torch.allclose(out[0][0], torch.ones(5, 32)) and torch.allclose(out[1][1], torch.zeros(5, 24))


def test_kl_positive_and_zero_at_prior():
    layer = BayesLinear(8, 4, prior_sigma=0.5)
    assert float(layer.kl().detach()) > 0
    with torch.no_grad():
        layer.w_mu.zero_(), layer.b_mu.zero_()
        rho0 = float(np.log(np.expm1(0.5)))  # softplus^-1(prior sigma)
        layer.w_rho.fill_(rho0), layer.b_rho.fill_(rho0)
    assert abs(float(layer.kl().detach())) < 1e-4


def test_elbo_terms_each_follow_their_input():
    """Each term of the negative ELBO responds to its own input and not to the others', and the
    loss moves with each term (behaviour, not the constructor's sum re-added)."""
    net = _net().eval()
    b = 16
    x = {k: torch.tensor(v, dtype=torch.float32) for k, v in _inputs(b).items()}
    x["fz_prior"] = x["fz_phys"].clone()
    x["f_vert"] = x["fz_phys"].sum(-1)
    x["labelled"] = torch.arange(b) % 2 == 0
    noise, wnoise = torch.randn(1, b, net.n_noise), torch.randn(1, b, net.n_out)
    phys = PhysicsWeights([50.0] * 4, 100.0)

    def terms(n_train=1000, phys=phys, kl_weight=1.0, **change):
        batch = {**x, **change}
        with torch.no_grad():
            out = elbo_terms(net, batch, n_train, phys, noise, wnoise, kl_weight)
        return {k: float(out[k]) for k in ("data", "physics", "kl", "loss")}

    with torch.no_grad():
        fz = elbo_terms(net, {**x, "fz_true": x["fz_phys"]}, 1000, phys, noise, wnoise)["fz"]
    # the physics targets at the prediction: any move away from them must cost
    x["fz_prior"], x["f_vert"] = fz.clone(), fz.sum(-1)
    base = terms(fz_true=fz + 5.0)
    assert all(np.isfinite(v) for v in base.values())
    assert base == terms(fz_true=fz + 5.0)  # deterministic given the noise: the differences below are real
    # data: grows with the labelled error, ignores unlabelled rows' truth, zero without labels
    far = terms(fz_true=fz + 300.0)
    assert far["data"] > base["data"] + 1.0 and far["physics"] == base["physics"] and far["kl"] == base["kl"]
    assert far["loss"] > base["loss"] + 1.0
    unlab = fz + 5.0
    unlab[~x["labelled"]] += 300.0
    assert terms(fz_true=unlab)["data"] == pytest.approx(base["data"], rel=1e-6)
    assert terms(fz_true=fz + 5.0, labelled=torch.zeros(b, dtype=torch.bool))["data"] == 0.0
    # physics: grows when the physics prior Fz or the vertical balance moves away, zero without physics
    off_prior = terms(fz_true=fz + 5.0, fz_prior=x["fz_prior"] + 200.0)
    off_vert = terms(fz_true=fz + 5.0, f_vert=x["f_vert"] + 800.0)
    for off in (off_prior, off_vert):
        assert off["physics"] > base["physics"] + 1.0 and off["data"] == base["data"] and off["kl"] == base["kl"]
        assert off["loss"] > base["loss"] + 1.0
    assert terms(fz_true=fz + 5.0, phys=None)["physics"] == 0.0
    # kl: the weights' divergence per training row (halves with twice the rows), scaled by kl_weight
    assert base["kl"] > 0
    assert terms(n_train=2000, fz_true=fz + 5.0)["kl"] == pytest.approx(base["kl"] / 2, rel=1e-5)
    no_kl = terms(kl_weight=0.0, fz_true=fz + 5.0)
    assert no_kl["kl"] == 0.0 and no_kl["loss"] < base["loss"]
    assert no_kl["data"] == base["data"] and no_kl["physics"] == base["physics"]
    with torch.no_grad():  # weights further from the prior: a larger divergence
        net.out.w_mu.add_(2.0)
    assert terms(fz_true=fz + 5.0)["kl"] > base["kl"]


def test_export_parity_torch_vs_ort(onnx_file):
    import onnxruntime as ort

    net, p = onnx_file
    assert p.stat().st_size < 2_000_000
    inp = _inputs(9)
    rng = np.random.default_rng(3)
    nz = rng.normal(size=(6, 9, net.n_noise)).astype(np.float32)
    wn = rng.normal(size=(6, 9, net.n_out)).astype(np.float32)
    ref = torch_predict(net, inp, nz, wn)
    sess = ort.InferenceSession(str(p), providers=["CPUExecutionProvider"])  # default (full) optimisation
    got = sess.run(["fz_mean", "fz_sigma", "fz_samples", "envelope", "blend"],
                   {**{k: v.astype(np.float32) for k, v in inp.items()}, "noise": nz, "wnoise": wn})
    for a, b in zip(ref, got):
        assert a.shape == b.shape
        assert np.abs(a - b).max() <= 0.5
    assert np.std(got[2], axis=0).max() > 1.0  # the noise inputs matter (nothing was optimised away)


@pytest.mark.parametrize("kw", [{}, {"dpc": False}, {"bayes": False}, {"dropout": "standard"}, {"dropout": "none"},
                                {"aleatoric": False}, {"residual": False}, {"feature_mask": tuple(i % 5 != 2 for i in range(F))},
                                {"linear_skip": True}, {"mlp_bound": 1.5},
                                {"linear_skip": True, "mlp_bound": 2.0}, {"linear_target": True},
                                {"linear_target": True, "env": (0.0, 1.0, float("inf"))}, {"sig_map": True},
                                {"linear_target": True, "sig_map": True}, {"aleatoric": False, "sig_map": True},
                                {"linear_skip": True, "linear_target": True, "mlp_bound": 2.0,
                                 "env": (0.0, 1.0, float("inf"))}])
def test_lean_head_equals_predictive_head(kw):
    """The exported head (tools/train/lean_head.py: normalisation, FiLM and biases folded) is the
    reference head's maths: every output, every model variant the bench trains, rows far outside the
    envelope, absent groups whose features hold garbage, non-trivial envelope and calibration."""
    from tools.train.lean_head import LeanHead
    from tools.train.network import PredictiveHead

    kw = dict(kw)
    env = kw.pop("env", None)  # (d0, d1, d2): LINEAR_TARGET_ENVELOPE's infinite d2 leaves the fade out of the graph
    sig_map = kw.pop("sig_map", False)  # a sigma-level map whose knots sit inside the rows' sigma range
    net = _net(**kw)
    rng = np.random.default_rng(5)
    n = net.norm
    if env is not None:
        n.env_d0, n.env_d1, n.env_d2 = env
    n.feat_mean, n.feat_std = list(rng.normal(0, 3, F)), list(rng.uniform(0.5, 4.0, F))
    n.env_lo, n.env_hi = list(rng.uniform(-3.0, -1.0, F)), list(rng.uniform(1.0, 3.0, F))
    n.dpc_mean, n.dpc_std = list(rng.normal(0, 2, DPC_DIM)), list(rng.uniform(0.5, 2.0, DPC_DIM))
    n.ddpc_std, n.res_scale = list(rng.uniform(0.1, 1.0, DPC_DIM)), list(rng.uniform(50, 150, 4))
    n.out_offset, n.cal_model, n.cal_phys = list(rng.uniform(200, 900, 4)), [1.2, 0.9, 1.1, 1.3], [1.1, 1.0, 0.8, 1.4]
    net = _rebuilt(net, n)
    if net.cfg.linear_target:  # a tight training residual range: the blend target's clip is exercised
        net.lin_lo.copy_(torch.tensor([-0.3, -0.1, -0.5, -0.2]))
        net.lin_hi.copy_(torch.tensor([0.2, 0.4, 0.1, 0.3]))
    b, k = 40, 7
    inp = _inputs(b, seed=9)
    z = inp["history"] * 0.3
    z[:12] *= 6.0  # these rows reach past the envelope by various amounts
    hist = np.array(n.feat_mean) + np.array(n.feat_std) * z
    hist[3, 1, 7] += 60.0  # far outside the envelope
    hist[4, 0, 2] += 10.0 * n.feat_std[2]  # past d1, short of d2: toward the linear part
    hist[13] = np.array(n.feat_mean) + np.array(n.feat_std) * 0.1 * z[13]
    hist[13, 0, 5] = n.feat_mean[5] + n.feat_std[5] * (n.env_hi[5] + 0.5 * (n.env_d0 + n.env_d1))  # a partial blend
    inp["history"] = hist
    t = lambda a: torch.as_tensor(np.asarray(a, np.float32))
    noise = t(rng.normal(size=(k, b, net.n_noise)))
    wnoise = t(rng.normal(size=(k, b, net.n_out)))
    args = (t(inp["history"]), t(inp["dpc_now"]), t(inp["dpc_prev"]), t(inp["fz_phys"]), t(inp["mask"]), noise,
            wnoise if net.cfg.bayes else None)
    if sig_map:
        with torch.no_grad():
            plain = PredictiveHead(net).eval()(*args)[1]
            s0 = PredictiveHead(net, envelope=False).eval()(*args)[1]
        xs = np.quantile(np.log(s0.numpy().astype(float) ** 2), [0.25, 0.5, 0.75])
        n.sig_map_x, n.sig_map_y = xs.tolist(), np.maximum.accumulate(xs + 2 * np.log([1.4, 0.8, 1.1])).tolist()
    with torch.no_grad():
        ref = PredictiveHead(net).eval()(*args)
        got = LeanHead(net).eval()(*args)
        mean_pass = [h.eval()(*args[:5], None, None) for h in (PredictiveHead(net), LeanHead(net))]
    if sig_map:  # the map changes sigma (both ends and between the knots)
        ratio = (ref[1] / plain).numpy()
        assert ratio.max() > 1.3 and ratio.min() < 1.0 and np.mean(np.abs(ratio - 1) > 0.01) > 0.5
    tol = 3e-5  # float32: the folded first layer subtracts mu istd W summed over 9 lags (c0 = b0 - keep M)
    for a, g in zip(*mean_pass):  # no noise: the mean pass
        assert float((a - g).abs().max()) <= tol * (float(a.abs().max()) + 1.0)
    w = ref[4]
    assert float(w.max()) == 1.0 and bool(((w > 0) & (w < 1)).any()) and float((w == 0).float().mean()) > 0.1
    if net.blends_to_linear() and np.isfinite(n.env_d2):  # the target's fade is exercised at both ends and between
        w2 = net.linear_weight(ref[3])
        assert float(w2.max()) == 1.0 and bool(((w2 > 0) & (w2 < 1)).any()) and bool(((w2 < 1) & (w == 1)).any())
    if net.cfg.linear_target:  # the clip to the training residual range binds on some blended rows, not all
        with torch.no_grad():
            lin = net.linear_residual(args[0], args[4])
        at = (lin == net.lin_lo) | (lin == net.lin_hi)
        assert bool(at[w > 0].any()) and not bool(at.all())
    for name, a, g in zip(("mean", "sigma", "samples", "envelope", "blend"), ref, got):
        assert a.shape == g.shape, name
        scale = float(a.abs().max()) + 1.0
        assert float((a - g).abs().max()) <= tol * scale, (name, float((a - g).abs().max()))


def _rebuilt(net: DamperBPINN, norm: Normalisation) -> DamperBPINN:
    """The same weights under a new normalisation (the buffers are built from it)."""
    new = DamperBPINN(net.cfg, norm)
    new.load_state_dict({k: v for k, v in net.state_dict().items() if k in dict(new.named_parameters())},
                        strict=False)
    return new.eval()


def test_metadata_present(onnx_file, vehicle_lut):
    _, p = onnx_file
    meta = read_metadata(p)
    for k in ("feature_names", "feature_units", "dpc_names", "normalisation", "n_samples", "noise_sigma",
              "vehicle_hash", "lut_hash", "training_data_hash", "format_version", "history_lags", "envelope",
              "calibration", "sensor_required", "sensor_optional", "mask_groups"):
        assert k in meta
    assert tuple(json.loads(meta["feature_names"])) == feat.FEATURE_NAMES
    assert meta["vehicle_hash"] == vehicle_lut[0].file_hash
    # the channels the model requires and the optional ones it can use (default FS logger)
    req, opt = json.loads(meta["sensor_required"]), json.loads(meta["sensor_optional"])
    assert "damper_fl" in req and "speed" in req and "wheel_speed_fl" in opt
    assert not any(c.startswith("upright_accel") for c in req + opt)


def test_envelope_blends_toward_physics_and_widens_sigma():
    """A row outside the training range: blend > 0, the mean moves to the physics, sigma grows."""
    from tools.train.network import PredictiveHead

    net = _net()
    net.norm.env_lo, net.norm.env_hi = [-3.0] * F, [3.0] * F
    net.env_lo.fill_(-3.0), net.env_hi.fill_(3.0)
    inp = {k: torch.tensor(v, dtype=torch.float32) for k, v in _inputs(2).items()}
    inp["history"] = torch.clamp(inp["history"], -2.5, 2.5)
    inp["mask"][:] = 1.0
    head = PredictiveHead(net).eval()
    args = lambda h: (h, inp["dpc_now"], inp["dpc_prev"], inp["fz_phys"], inp["mask"], None, None)
    with torch.no_grad():
        m0, s0, _, d0, w0 = head(*args(inp["history"]))
        far = inp["history"].clone()
        far[1, 3, 4] = 50.0  # one feature, 25 ms back, far outside: row 1 only
        m1, s1, _, d1, w1 = head(*args(far))
        raw = PredictiveHead(net, envelope=False)(*args(far))
    assert float(w0.max()) == 0.0 and float(d0.max()) == 0.0
    assert float(w1[0]) == 0.0 and float(w1[1]) == 1.0 and float(d1[1]) == pytest.approx(47.0)
    assert torch.allclose(m1[1], inp["fz_phys"][1])  # fully blended: the physics
    assert not torch.allclose(raw[0][1], inp["fz_phys"][1])
    assert (s1[1] > raw[1][1]).all()  # sigma widened (physics band x (1 + widen) here)
    assert torch.allclose(m1[0], m0[0]) and torch.allclose(s1[0], s0[0])


def _model_inputs(n: int) -> ModelInputs:
    d = _inputs(n)
    return ModelInputs(d["history"][:, 0], d["dpc_now"], d["dpc_prev"], d["fz_phys"], np.ones(n, bool),
                       d["mask"].astype(np.float32), d["history"].astype(np.float32))


def test_backend_determinism(onnx_file, vehicle_lut):
    _, p = onnx_file
    v, lut = vehicle_lut
    mi = _model_inputs(5)
    a = OnnxBackend(p, v, lut, seed=0).predict(mi)
    b = OnnxBackend(p, v, lut, seed=0).predict(mi)
    c = OnnxBackend(p, v, lut, seed=1).predict(mi)
    assert np.array_equal(a.mean, b.mean) and np.array_equal(a.sigma, b.sigma)
    assert not np.allclose(a.sigma, c.sigma)
    assert a.mean.shape == (5, 4) and (a.sigma > 0).all()


def test_backend_invalid_rows_fall_back_to_physics(onnx_file, vehicle_lut):
    _, p = onnx_file
    mi = _model_inputs(4)
    mi.features[1, 0] = np.nan
    mi = ModelInputs(mi.features, mi.dpc_now, mi.dpc_prev, mi.fz_phys, np.array([True, False, True, True]),
                     mi.mask, mi.history)
    out = OnnxBackend(p, *vehicle_lut).predict(mi)
    assert np.allclose(out.mean[1], mi.fz_phys[1]) and np.isfinite(out.mean).all()


def test_backend_rejects_mismatch_and_corrupt(tmp_path, vehicle_lut):
    v, lut = vehicle_lut
    net = _net()
    bad = tmp_path / "other_vehicle.onnx"
    export_onnx(net, bad, n_samples=32, vehicle_hash="0123456789abcdef", lut_hash=lut_hash(lut), training_data_hash="x")
    with pytest.raises(ModelError, match="other_vehicle.onnx.*vehicle hash"):
        OnnxBackend(bad, v, lut)
    badl = tmp_path / "other_lut.onnx"
    export_onnx(net, badl, n_samples=32, vehicle_hash=v.file_hash, lut_hash="ffff", training_data_hash="x")
    with pytest.raises(ModelError, match="other_lut.onnx.*lookup-table hash"):
        OnnxBackend(badl, v, lut)
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"\x08\x01garbage" * 50)
    with pytest.raises(ModelError, match="corrupt.onnx"):
        OnnxBackend(corrupt, v, lut)
    with pytest.raises(ModelError, match="missing.onnx.*not found"):
        OnnxBackend(tmp_path / "missing.onnx", v, lut)
    assert issubclass(ModelError, ValueError)
