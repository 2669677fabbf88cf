"""The fused per-trigger graph against the numpy reference (issue 10 item 1).

Tolerances (float32 graph vs float64 numpy), stated once:
  * Fz and damper-axis force [N]: |err| <= 0.5 N + 1e-4 |ref| (Fz: times the statics' condition
    number kappa = |Fz| / |Fz_vertical| where the tyre-share denominator nearly cancels, which
    only the absurd corners of the random set reach; rows with kappa < 2: |err| <= 0.5 N);
  * every other feature: |err| <= 1e-6 (its SI unit) + 1e-4 |ref|;
  * in-range flags and ModelInputs.valid: identical (the node coordinates are float64 in the graph);
  * fused model mean / sigma vs the plain network fed the reference inputs and the same noise
    bank: |err| <= 0.5 N + 1e-4 |ref|.
Over the whole demo log and over random inputs across (and beyond) the table range, with the
exact table edges, clamps, NaN/inf inputs, braking and driving, with and without upright
accelerometers, on three vehicles (pushrod RWD, direct-acting FWD, direct-acting AWD).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")

from fsae_wheelload.features import (
    FEATURE_NAMES,
    FEATURE_UNITS,
    N_FEATURES,
    group_presence,
    model_inputs,
    sensor_state,
)
from fsae_wheelload.fused import FUSED_INPUTS, FUSED_OUTPUTS, N_SENSORS, SENSOR_NAMES, sensor_rows
from fsae_wheelload.history import DEFAULT_LAGS as LAGS
from fsae_wheelload.history import lagged
from fsae_wheelload.physics.equilibrium import LinkageModel
from fsae_wheelload.physics.lut import lut_for
from fsae_wheelload.physics.vehicle import load_vehicle
from fsae_wheelload.sensor_set import MASK_GROUPS
from fsae_wheelload.window import DPC_DIM, SensorWindow
from tools.train.physics_graph import PHYSICS_GRAPH_OUTPUTS, export_fused, export_physics, noise_bank

REPO = Path(__file__).resolve().parent.parent
MODELS = REPO / "models"
DEMO = MODELS / "fs_car" / "demo" / "autocross_demo.blf"
NETWORK = MODELS / "fs_car" / "damper_b_pinn.onnx"


def _session(model) -> ort.InferenceSession:
    o = ort.SessionOptions()
    o.intra_op_num_threads = 1
    o.inter_op_num_threads = 1
    o.log_severity_level = 3
    src = model.SerializeToString() if hasattr(model, "SerializeToString") else str(model)
    return ort.InferenceSession(src, o, providers=["CPUExecutionProvider"])


@pytest.fixture(scope="module")
def fs_linkage() -> LinkageModel:
    v = load_vehicle(MODELS / "fs_car" / "vehicle.toml")
    return LinkageModel(v, lut_for(v))


def _run_physics(sess, w: SensorWindow) -> dict[str, np.ndarray]:
    """Every group allowed (the graph's presence is then `features.group_presence`); the past rows
    one zero ring row (finite), so model_valid is `ModelInputs.valid`."""
    lag_idx = np.zeros((w.n, len(LAGS)), np.int64)
    lag_idx[:, 0] = 1 + np.arange(w.n)  # row 0 of the history: this row ([ring; batch] index 1 + i)
    feed = {"sensors": sensor_rows(w), "dpc_prev": np.asarray(w.dpc_prev, np.float64),
            "mask": np.ones((w.n, len(MASK_GROUPS)), np.float32), "ring": np.zeros((1, N_FEATURES), np.float32),
            "lag_idx": lag_idx}
    out = sess.run(None, feed)
    return dict(zip([o.name for o in sess.get_outputs()], out))


def _check(linkage: LinkageModel, w: SensorWindow, got: dict[str, np.ndarray]) -> dict[str, float]:
    """Assert the graph's outputs equal the numpy reference within the module's tolerances."""
    ref = model_inputs(linkage, w)
    st = sensor_state(w)  # the physics' view: non-finite inputs substituted
    _, in_range = linkage.geometry(st.x_d, st.x_a)
    np.testing.assert_array_equal(got["in_range"], in_range)
    np.testing.assert_array_equal(got["model_valid"], ref.valid)
    err_fz = np.abs(got["fz_phys"] - ref.fz_phys)
    assert np.isfinite(got["fz_phys"]).all()
    # Fz = num / (1 + c_x l_x + c_y l_y): where that denominator nearly cancels (absurd states of the
    # random set: |Fz| >> |num|) float32 round-off is amplified by kappa = |Fz| / |num| like any solver's.
    num = linkage.fz_details(st)["fz_vertical"]
    kappa = np.maximum(1.0, np.abs(ref.fz_phys) / np.maximum(np.abs(num), 1.0))
    assert (err_fz <= 0.5 + 1e-4 * kappa * np.abs(ref.fz_phys)).all(), f"Fz error up to {err_fz.max():.3g} N"
    well = kappa < 2.0
    assert (err_fz[well] <= 0.5).all() and well.mean() > 0.9
    np.testing.assert_array_equal(got["presence"], group_presence(w))
    fr, fg = ref.features, got["features"].astype(np.float64)
    np.testing.assert_array_equal(np.isfinite(fr), np.isfinite(fg))
    fin = np.isfinite(fr)
    atol = np.array([0.5 if u == "N" else 1e-6 for u in FEATURE_UNITS])
    err = np.where(fin, np.abs(np.where(fin, fg, 0) - np.where(fin, fr, 0)), 0.0)
    tol = atol + 1e-4 * np.abs(np.where(fin, fr, 0))
    for i, c in enumerate(("fl", "fr", "rl", "rr")):  # the Fz features carry Fz's condition number
        j = FEATURE_NAMES.index(f"fz_phys_{c}")
        tol[:, j] = 0.5 + 1e-4 * kappa[:, i] * np.abs(ref.fz_phys[:, i])
    bad = err > tol
    assert not bad.any(), {FEATURE_NAMES[j]: float(err[:, j].max()) for j in np.flatnonzero(bad.any(0))}
    # What the network is fed: invalid rows zeroed, NaN -> 0 in the DPC states.
    assert (got["history"][~ref.valid] == 0).all()
    np.testing.assert_allclose(got["history"][ref.valid, 0], fg[ref.valid], rtol=0, atol=0)
    np.testing.assert_allclose(got["dpc_now"], np.nan_to_num(ref.dpc_now, posinf=0, neginf=0), rtol=1e-6, atol=1e-6)
    return {"fz_max_abs_n": float(err_fz.max()),
            "fz_max_rel": float((err_fz / np.maximum(np.abs(ref.fz_phys), 1.0)).max())}


def _demo_window() -> SensorWindow:
    from fsae_wheelload.canio.database import load_database
    from fsae_wheelload.canio.decode import decode_bulk, read_log
    from fsae_wheelload.window import windows_from_streams

    a = read_log(DEMO)
    return windows_from_streams(decode_bulk(a.t, a.ids, a.data, a.dlc, flags=a.flags, db=load_database()))


def _random_window(linkage: LinkageModel, n: int, seed: int, upright: bool) -> SensorWindow:
    """Random rows across and 15 % beyond the table, plus its exact edges and nodes, NaN/inf sprinkled."""
    rng = np.random.default_rng(seed)
    lut = linkage.table
    lo, hi = lut.xd_min, lut.xd_max
    span = hi - lo
    x_d = rng.uniform(lo - 0.15 * span, hi + 0.15 * span, (n, 4))
    alo, ahi = lut.xa_min[0], lut.xa_max[0]
    x_a = rng.uniform(alo - 0.15 * (ahi - alo), ahi + 0.15 * (ahi - alo), n)
    nd, na = lut.shape
    m = n // 8  # exact edges and exact nodes (where a cell index is clamped)
    x_d[:m] = np.where(rng.random((m, 4)) < 0.5, lo, hi)
    x_d[m:2 * m] = lo + span * rng.integers(0, nd, (m, 4)) / (nd - 1)
    x_a[:m // 2] = np.where(rng.random(m // 2) < 0.5, alo, ahi)
    x_a[m:2 * m] = alo + (ahi - alo) * rng.integers(0, na, m) / (na - 1)
    v_d = rng.normal(0, 0.4, (n, 4)) * rng.choice([0.1, 1.0, 8.0], (n, 1))  # beyond the dyno tables too
    accel = np.column_stack([rng.normal(0, 12, n), rng.normal(0, 15, n), 9.80665 + rng.normal(0, 6, n)])
    accel[2 * m:3 * m, :2] = 0.0  # rest and the lateral share's zero branch
    gyro = rng.normal(0, 1, (n, 3))
    speed = rng.uniform(0, 45, n)
    up = 9.80665 + rng.normal(0, 20, (n, 4)) if upright else np.full((n, 4), np.nan)
    if upright:
        up[rng.random((n, 4)) < 0.2] = np.nan
    dpc_prev = rng.normal(0, 1, (n, DPC_DIM))
    # NaN / inf inputs: the physics substitutes them, the model rows become invalid.
    for arr in (x_d, v_d, accel, gyro):
        hit = rng.random(arr.shape) < 0.01
        arr[hit] = rng.choice([np.nan, np.inf, -np.inf], int(hit.sum()))
    x_a[rng.random(n) < 0.01] = np.nan
    speed[rng.random(n) < 0.01] = np.nan
    dpc_prev[rng.random((n, DPC_DIM)) < 0.002] = np.nan
    return SensorWindow(t=np.arange(n) * 0.002, x_d=x_d, v_d=v_d, x_a=x_a, steer_wheel=np.zeros(n), accel=accel,
                        gyro=gyro, speed=speed, wheel_speed=np.zeros((n, 4)), upright_accel=up, dpc_prev=dpc_prev)


def test_sensor_layout_is_the_feature_prefix():
    # The first 16 features are the raw sensors in the graph's input order (one copy in the pool).
    assert SENSOR_NAMES[:16] == FEATURE_NAMES[:16]
    assert N_SENSORS == len(SENSOR_NAMES)


def test_physics_graph_matches_numpy_on_the_demo_log(fs_linkage):
    sess = _session(export_physics(fs_linkage))
    assert [o.name for o in sess.get_outputs()] == list(PHYSICS_GRAPH_OUTPUTS)
    w = _demo_window()
    err = _check(fs_linkage, w, _run_physics(sess, w))
    assert err["fz_max_abs_n"] < 0.5


@pytest.mark.parametrize("vehicle", ["fs_car", "suv", "compact"])
def test_physics_graph_matches_numpy_on_random_inputs(vehicle):
    v = load_vehicle(MODELS / vehicle / "vehicle.toml")
    linkage = LinkageModel(v, lut_for(v))
    sess = _session(export_physics(linkage))
    for seed, upright in ((0, False), (1, True)):
        w = _random_window(linkage, 4000, seed, upright)
        got = _run_physics(sess, w)
        _check(linkage, w, got)
        # the random set really reaches the clamps and both ends of the validity rule
        assert (~got["in_range"]).any() and got["in_range"].any()
        assert got["model_valid"].any() and (~got["model_valid"]).any()


def test_physics_graph_batch_of_one(fs_linkage):
    """The live shape (B = 1) gives the same numbers as the batch."""
    sess = _session(export_physics(fs_linkage))
    w = _random_window(fs_linkage, 64, 5, True)
    full = _run_physics(sess, w)
    for i in (0, 17, 63):
        one = _run_physics(sess, w.rows(slice(i, i + 1)))
        for k in ("fz_phys", "features", "model_valid", "in_range"):
            np.testing.assert_array_equal(one[k][0], full[k][i])


@pytest.fixture(scope="module")
def fused_file(tmp_path_factory, fs_linkage) -> Path:
    if not NETWORK.is_file():
        pytest.skip("no shipped network")
    return export_fused(NETWORK, fs_linkage, tmp_path_factory.mktemp("fused") / "fused.onnx", n_samples=16, seed=3)


def test_fused_graph_matches_reference_network(fused_file, fs_linkage):
    """Fused = physics graph + the shipped network with the constant noise bank, against the
    plain network fed the numpy reference inputs (sensor set applied, presence mask, history of
    one contiguous run) and the same bank; the envelope blend decides the same rows."""
    import json

    from fsae_wheelload import sensor_set as S

    sess = _session(fused_file)
    assert [o.name for o in sess.get_outputs()] == list(FUSED_OUTPUTS)
    assert {i.name for i in sess.get_inputs()} == set(FUSED_INPUTS)
    meta = sess.get_modelmeta().custom_metadata_map
    assert meta["n_samples"] == "16" and meta["noise_bank_seed"] == "3"
    assert json.loads(meta["sensor_names"]) == list(SENSOR_NAMES)
    net = _session(NETWORK)
    nmeta = net.get_modelmeta().custom_metadata_map
    for k in ("vehicle_hash", "lut_hash", "training_data_hash", "feature_names", "history_lags", "mask_groups",
              "envelope", "calibration"):
        assert meta[k] == nmeta[k]
    lags = json.loads(nmeta["history_lags"])
    sset = S.SensorSet.from_meta(nmeta, "shipped network")
    allow = np.array([0.0 if sset.status(g) == "absent" else 1.0 for g in MASK_GROUPS], np.float32)
    noise, wnoise = noise_bank(16, int(nmeta["noise_dim"]), int(nmeta["wnoise_dim"]), float(nmeta["noise_sigma"]), 3)
    w = _demo_window().rows(slice(0, 6000))
    # The demo rows jittered (around the training envelope: the blend toward physics is exercised),
    # NaN damper samples (their rows and the next max(lags) rows are not model rows), wheel speeds
    # missing on some rows (that optional group's trained 'absent' path), upright accelerometers
    # the sensor set lacks (must be ignored).
    rng = np.random.default_rng(7)
    jw = w.rows(slice(0, 3000))
    ws = jw.wheel_speed.copy()
    ws[rng.random(jw.n) < 0.05, 1] = np.nan
    jw = SensorWindow(t=jw.t, x_d=jw.x_d + rng.normal(0, 2e-3, jw.x_d.shape), v_d=jw.v_d * rng.uniform(0.5, 1.5, (jw.n, 4)),
                      x_a=jw.x_a + rng.normal(0, 2e-3, jw.n), steer_wheel=jw.steer_wheel,
                      accel=jw.accel + rng.normal(0, 1.0, jw.accel.shape), gyro=jw.gyro, speed=jw.speed,
                      wheel_speed=ws, upright_accel=9.80665 + rng.normal(0, 20, (jw.n, 4)), dpc_prev=jw.dpc_prev.copy())
    jw.x_d[rng.random((jw.n, 4)) < 0.002] = np.nan
    jw.dpc_prev[rng.random((jw.n, DPC_DIM)) < 0.002] = np.nan
    stats = {}
    for name_w, win in (("demo", w), ("jittered", jw)):
        n = win.n
        wa = S.apply(win, sset)
        mask = S.presence(wa, sset)
        ref = model_inputs(fs_linkage, wa, mask)
        hist = lagged(ref.features, lags)
        ok = ref.valid & np.isfinite(hist).all((1, 2))
        # one run from its first row: the graph gathers the lags from the batch's own rows (empty ring)
        got = dict(zip(FUSED_OUTPUTS, sess.run(None, {
            "sensors": sensor_rows(win), "dpc_prev": win.dpc_prev, "mask": np.tile(allow, (n, 1)),
            "ring": np.zeros((0, N_FEATURES), np.float32),
            "lag_idx": np.maximum(np.arange(n)[:, None] - np.asarray(lags)[None, :], 0)})))
        feed = {"history": np.where(ok[:, None, None], hist, 0.0).astype(np.float32),
                "dpc_now": np.nan_to_num(ref.dpc_now, posinf=0, neginf=0).astype(np.float32),
                "dpc_prev": np.nan_to_num(win.dpc_prev, posinf=0, neginf=0).astype(np.float32),
                "fz_phys": ref.fz_phys.astype(np.float32), "mask": mask,
                "noise": np.broadcast_to(noise, (16, n, noise.shape[2])).copy(),
                "wnoise": np.broadcast_to(wnoise, (16, n, wnoise.shape[2])).copy()}
        mean, sigma, blend = net.run(["fz_mean", "fz_sigma", "blend"], feed)
        np.testing.assert_array_equal(got["model_valid"], ok)
        np.testing.assert_array_equal(got["presence"], mask)
        np.testing.assert_array_equal(np.isfinite(got["features"]), np.isfinite(ref.features))
        assert ok.sum() > 0.8 * n
        if name_w == "jittered":
            assert (~ok[100:]).any() and (mask[:, 0] == 0).any() and (mask[:, 0] == 1).any() and (mask[:, 1] == 0).all()
        for name, a, b in (("mean", got["fz_mean"], np.maximum(mean, 0.0)), ("sigma", got["fz_sigma"], sigma)):
            e = np.abs(a[ok] - b[ok])
            stats[f"{name_w} {name}"] = float(e.max())
            assert (e <= 0.5 + 1e-4 * np.abs(b[ok])).all(), f"{name_w} {name}: error up to {e.max():.3g} N"
        np.testing.assert_allclose(got["blend"][ok], blend[ok], rtol=0, atol=1e-3)
        flips = int(((got["blend"] > 0) != (blend > 0))[ok].sum())
        stats[f"{name_w} envelope rows"] = int((blend[ok] > 0).sum())
        assert flips <= max(1, ok.sum() // 1000), flips  # only rows within round-off of the envelope edge
        assert (got["fz_mean"] >= 0).all()
    print(stats)


def test_fused_export_refuses_a_network_it_cannot_feed(tmp_path, fs_linkage):
    import onnx
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("features", TensorProto.FLOAT, ["B", 32])
    h = helper.make_tensor_value_info("history", TensorProto.FLOAT, ["B", 5])
    y = helper.make_tensor_value_info("fz_mean", TensorProto.FLOAT, ["B", 32])
    g = helper.make_graph([helper.make_node("Identity", ["features"], ["fz_mean"])], "g", [x, h], [y])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    for k, v in {"n_samples": "4", "noise_dim": "8", "noise_sigma": "1.0"}.items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    onnx.save_model(m, str(tmp_path / "odd.onnx"))
    with pytest.raises(ValueError, match="history"):
        export_fused(tmp_path / "odd.onnx", fs_linkage, tmp_path / "odd_fused.onnx")
