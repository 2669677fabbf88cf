"""Simulator output: CAN log decodes back to the sensor channels; same seed -> identical files;
the scenario catalog runs without NaN or negative Fz; ISO 8608 road PSD."""

import numpy as np
import pytest

from fsae_wheelload.canio.decode import decode_bulk, read_log
from fsae_wheelload.engine import EngineConfig
from tools.sim import generate as gen
from tools.sim.scenarios import SCENARIOS, STYLES
from tools.sim.sensors import MESSAGES, SensorConfig, sensor_signals

FS = "models/fs_car/vehicle.toml"
LSB = {"Dampers": 1e-5, "Steering": 1e-5, "ImuAccel": 1e-3, "ImuGyro": np.deg2rad(0.01), "WheelSpeeds": 0.01,
       "VehicleSpeed": 0.01, "UprightAccel": 0.01, "WheelForceTransducer": 0.5}


@pytest.fixture(scope="module")
def segment(tmp_path_factory):
    seg = gen.Segment(FS, "slalom", "aggressive", 5, 3.0)
    sim, tr = gen.simulate([seg])
    return seg, sim, tr[0], tmp_path_factory.mktemp("sim")


@pytest.mark.parametrize("fmt", ["blf", "asc", "log"])
def test_can_log_decodes_to_sensor_channels(segment, fmt):
    seg, sim, truth, tmp = segment
    out = tmp / fmt
    gen.write_segment(out, seg, sim, truth, fmt)
    la = read_log(out / f"can.{fmt}")
    dec = decode_bulk(la.t, la.ids, la.data, la.dlc, flags=la.flags)
    ref = sensor_signals(truth, sim.cfg.rate_hz, sim.rack_per_steer_signed, seg.seed, SensorConfig())
    for msg in MESSAGES:
        t_ref, vals = ref[msg]
        t_dec, ch = dec[msg]
        assert len(t_dec) == len(t_ref)
        np.testing.assert_allclose(t_dec - t_dec[0], t_ref - t_ref[0], atol=2e-6)
        for name, v in vals.items():
            lsb = LSB[msg] if name != "steer_wheel" else np.deg2rad(0.1)
            assert np.max(np.abs(ch[name] - v)) <= 0.5 * lsb + 1e-9, (msg, name)


def test_same_seed_bit_identical(tmp_path):
    seg = gen.Segment(FS, "autocross", "smooth", 11, 2.0)
    for d in ("a", "b"):
        sim, tr = gen.simulate([seg])
        gen.write_segment(tmp_path / d, seg, sim, tr[0], "blf")
        gen.write_segment(tmp_path / d, seg, sim, tr[0], "asc", log_name="can.asc")
    for f in ("can.blf", "can.asc", "truth.npz", "manifest.json"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f


def test_fs_catalog_runs_clean():
    segs = [gen.Segment(FS, sc, st, i, 3.0) for i, sc in enumerate(SCENARIOS) for st in STYLES]
    _, trs = gen.simulate(segs)
    for s, tr in zip(segs, trs):
        assert all(np.isfinite(v).all() for v in tr.values() if v.dtype.kind == "f"), s.key()
        assert tr["fz"].min() >= 0.0 and tr["fz"].max() < 20 * 700, s.key()
        assert tr["in_range"].mean() > 0.99, s.key()


@pytest.mark.slow
def test_whole_catalog_runs_clean():
    for vp in gen.vehicle_files():
        segs = [gen.Segment(vp, sc, st, i, 6.0) for i, sc in enumerate(SCENARIOS) for st in STYLES]
        _, trs = gen.simulate(segs)
        for s, tr in zip(segs, trs):
            assert all(np.isfinite(v).all() for v in tr.values() if v.dtype.kind == "f"), s.key()
            assert tr["fz"].min() >= 0.0, s.key()
            assert tr["speed"].min() > 0.5, s.key()  # nobody spun to a stop


def test_fast_blf_writer_matches_python_can_message_path(segment, tmp_path):
    from tools.sim.sensors import frames, write_log
    seg, sim, truth, _ = segment
    sig = sensor_signals(truth, sim.cfg.rate_hz, sim.rack_per_steer_signed, seg.seed, SensorConfig())
    t, ids, data = frames(sig)
    write_log(tmp_path / "slow.blf", t, ids, data, fast=False)
    write_log(tmp_path / "fast.blf", t, ids, data)
    assert (tmp_path / "slow.blf").read_bytes() == (tmp_path / "fast.blf").read_bytes()


def test_sub_batch_with_group_padding_is_bit_identical():
    """The dataset splits a padding group into sub-batches for load balance: same results."""
    from tools.sim.scenarios import pad_spec
    segs = [gen.Segment(FS, sc, st, 40 + i, 1.0) for i, (sc, st) in
            enumerate([("skidpad", "smooth"), ("acceleration", "aggressive"), ("rough_road", "smooth"),
                       ("autocross", "aggressive")])]
    sim = gen.simulator(FS)
    pad = pad_spec([gen.programme(sim, s.scenario, s.style, s.seed, s.duration, gen.PRE_ROLL) for s in segs])
    _, whole = gen.simulate(segs)
    _, part = gen.simulate(segs[1:3], pad=pad)
    for a, b in zip(whole[1:3], part):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_steering_wheel_angle_is_iso8855_left_positive(tmp_path):
    """A left turn (yaw rate > 0) logs a positive SteerWheelAngle on every car."""
    for vp in gen.vehicle_files():
        seg = gen.Segment(vp, "skidpad", "smooth", 1, 2.0)
        sim, tr = gen.simulate([seg])
        sig = sensor_signals(tr[0], sim.cfg.rate_hz, sim.rack_per_steer_signed, 1, SensorConfig(clean=True))
        sw = sig["Steering"][1]["steer_wheel"]
        r = tr[0]["gyro"][::5, 2][: sw.size]
        turning = np.abs(r) > 0.1
        assert turning.mean() > 0.5, vp
        assert np.mean(np.sign(sw[: r.size][turning]) == np.sign(r[turning])) > 0.95, vp
        # and the road wheels agree: + steer (toe left) for a left turn
        st, rr = tr[0]["steer"][:, 0], tr[0]["gyro"][:, 2]
        ok = (np.abs(st) > 0.01) & (np.abs(rr) > 0.1)
        assert np.mean(np.sign(st[ok]) == np.sign(rr[ok])) > 0.95, vp


def test_default_plan_splits_70_15_15_by_segment():
    from collections import Counter

    segs = gen.plan("default", gen.vehicle_files(None))
    assert len({s.name for s in segs}) == len(segs)  # a segment is in exactly one split
    n = Counter(s.split for s in segs)
    assert n["train"] / len(segs) == pytest.approx(0.70, abs=0.01)
    assert n["val"] / len(segs) == pytest.approx(0.15, abs=0.01)
    assert n["test"] / len(segs) == pytest.approx(0.15, abs=0.01)
    for veh in {s.vehicle for s in segs}:
        own = [s for s in segs if s.vehicle == veh]
        for sp in ("val", "test"):
            held = [s for s in own if s.split == sp]
            assert len(held) == round(0.15 * len(own))
            styles = Counter(s.style for s in held)
            assert abs(styles["smooth"] - styles["aggressive"]) <= 1, (veh, sp, styles)
            assert len({s.scenario for s in held}) == min(len(held), 10)  # spread over the scenarios
    fs = [s for s in segs if "fs_car" in s.vehicle]
    for sp in ("val", "test"):  # the FS car holds out every scenario
        assert {s.scenario for s in fs if s.split == sp} == {s.scenario for s in fs}
    assert [s.split for s in gen.plan("default", gen.vehicle_files(None))] == [s.split for s in segs]


def test_static_asymmetry_is_seeded_bounded_and_in_the_manifest(tmp_path):
    from tools.sim.scenarios import ASYMMETRY, static_asymmetry

    fs = gen.simulator("models/fs_car/vehicle.toml")
    car = gen.simulator("models/sedan/vehicle.toml")
    seeds = list(range(200))
    a, b = static_asymmetry(fs, seeds), static_asymmetry(fs, seeds)
    np.testing.assert_array_equal(a.perch_offset, b.perch_offset)
    assert np.abs(a.cg_offset_y).max() <= ASYMMETRY["fs"]["cg_y_max"]
    assert np.abs(a.perch_offset).max() <= ASYMMETRY["fs"]["perch_max"]
    assert a.perch_offset.std() > 0.5 * ASYMMETRY["fs"]["perch_sd"]
    c = static_asymmetry(car, seeds)
    assert c.cg_offset_y.mean() > 0.01  # left-hand drive: the driver sits left of the centreline
    seg = gen.Segment("models/fs_car/vehicle.toml", "skidpad", "smooth", 3, 1.0)
    sim, tr = gen.simulate([seg])
    man = gen.write_segment(tmp_path / "s", seg, sim, tr[0])
    one = static_asymmetry(fs, [3])
    assert man["static_asymmetry"]["cg_offset_y_mm"] == pytest.approx(one.cg_offset_y[0] * 1e3, abs=1e-3)
    assert man["static_asymmetry"]["perch_offset_mm"] == pytest.approx(one.perch_offset[0] * 1e3, abs=1e-3)


def test_dataset_report_flags_a_broken_segment(tmp_path):
    from tools.sim.report import dataset_report, format_report

    idx = gen.build_dataset("small", tmp_path / "ds", EngineConfig(workers=0), vehicles=["fs_car"],
                            progress=False)
    rep = dataset_report(tmp_path / "ds")
    assert rep["segments"] == len(idx["segments"]) and not rep["problems"]
    for o in rep["outside_train_envelope"]:  # flagged only if really outside the train split's envelope
        assert (o["v_d_p999_mps"] > o["train_v_d_p999_max_mps"] or o["x_d_mm"][0] < o["train_x_d_mm"][0]
                or o["x_d_mm"][1] > o["train_x_d_mm"][1])
    assert "fs_car" in format_report(rep)
    # a held-out segment whose damper speeds are far beyond anything in training must be flagged, by name
    held = next(s["path"] for s in idx["segments"] if s["split"] != "train")
    path = tmp_path / "ds" / held / "truth.npz"
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    fast = dict(arrays, v_d=arrays["v_d"] * 100.0)
    np.savez(path, **fast)
    flagged = {o["segment"] for o in dataset_report(tmp_path / "ds")["outside_train_envelope"]}
    assert held in flagged
    np.savez(path, **arrays)
    # corrupt one segment's truth: the report must name it
    seg = idx["segments"][0]["path"]
    path = tmp_path / "ds" / seg / "truth.npz"
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["fz"] = arrays["fz"].copy()
    arrays["fz"][10, 0] = np.nan
    np.savez(path, **arrays)
    assert dataset_report(tmp_path / "ds")["problems"] == [f"{seg}: non-finite state"]


def test_lost_control_flags_a_rollover_or_nan_and_redraw_keeps_cell_and_split():
    T, B = 50, 3
    out = {"roll": np.zeros((T, B), np.float32), "pitch": np.zeros((T, B), np.float32),
           "fz": np.full((T, B, 4), 1000.0, np.float32)}
    out["roll"][:, 0] = 0.18  # hard cornering: kept
    out["roll"][40:, 1] = -0.6  # rolled over
    out["fz"][45, 2, 3] = np.nan  # integrator blew up
    assert gen.lost_control(out).tolist() == [False, True, True]
    seg = gen.Segment(FS, "rough_road", "smooth", 50944, 20.0, name="van/rough_road/smooth_50944", split="test")
    gen.redraw(seg)
    assert seg.seed == 50944 + gen.REDRAW_SEED_STEP
    assert seg.name == f"van/rough_road/smooth_{seg.seed}"
    assert (seg.scenario, seg.style, seg.split) == ("rough_road", "smooth", "test")
