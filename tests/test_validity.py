"""Stale / NaN / out-of-range / stuck flags and their recovery."""
from __future__ import annotations

import math
from pathlib import Path

import can
import numpy as np
import pytest

from fsae_wheelload.canio import (
    ChannelMap,
    DecodedFrame,
    FrameDecoder,
    StatusBits,
    ValidityConfig,
    ValidityTracker,
    bits_to_names,
    encode_sensor_frame,
    load_database,
)
from fsae_wheelload.canio.decode import DecodedMessage, decode_bulk
from fsae_wheelload.canio.logs import FLAG_ERROR, LogArrays, arrays_to_messages, read_log, write_messages
from fsae_wheelload.replay import row_validity
from fsae_wheelload.window import trigger_timebase, windows_from_streams
from fsae_wheelload.window_assembler import WindowAssembler

CMAP = ChannelMap.default()
INPUTS = {  # message -> a plausible SI sample
    "Dampers": {"damper_fl": 0.001, "damper_fr": 0.002, "damper_rl": 0.003, "damper_rr": 0.004},
    "Steering": {"rack": 0.0, "steer_wheel": 0.0},
    "ImuAccel": {"accel_x": 0.1, "accel_y": 0.2, "accel_z": 9.81},
    "ImuGyro": {"roll_rate": 0.0, "pitch_rate": 0.0, "yaw_rate": 0.0},
    "WheelSpeeds": {f"wheel_speed_{c}": 30.0 for c in ("fl", "fr", "rl", "rr")},
}


@pytest.fixture(scope="module")
def db():
    return load_database()


@pytest.fixture()
def rig(db):
    dec = FrameDecoder(db, CMAP)
    vt = ValidityTracker(db, CMAP)

    def feed(message, t, **over):
        si = dict(INPUTS.get(message, {}))
        si.update(over)
        fr = dec.decode(encode_sensor_frame(db, message, si, CMAP, timestamp=t))
        assert fr is not None
        vt.update(fr)
        return fr

    def feed_all(t, **over):
        for m, sample in INPUTS.items():
            feed(m, t, **{k: v for k, v in over.items() if k in sample})

    return vt, feed, feed_all


def test_bit_layout_matches_dbc_comment(db):
    comment = db.get_message_by_name("EstimatorStatus").get_signal_by_name("StaleInputs").comment
    expect = {
        StatusBits.DAMPERS: "bit0 Dampers", StatusBits.STEERING: "bit1 Steering", StatusBits.IMU_ACCEL: "bit2 ImuAccel",
        StatusBits.IMU_GYRO: "bit3 ImuGyro", StatusBits.WHEEL_SPEEDS: "bit4 WheelSpeeds",
        StatusBits.VEHICLE_SPEED: "bit5 VehicleSpeed", StatusBits.UPRIGHT_ACCEL: "bit6 UprightAccel",
        StatusBits.NAN_INPUT: "bit7 NaN", StatusBits.OUT_OF_RANGE: "bit8 out-of-range", StatusBits.STUCK: "bit9 stuck",
        StatusBits.MODEL: "bit10 model", StatusBits.BUS_ERROR: "bit11",
    }
    for bit, text in expect.items():
        assert text in comment
        n = int(text.split()[0][3:])
        assert int(bit) == 1 << n
    assert bits_to_names(0b101) == ["DAMPERS", "IMU_ACCEL"]


def test_timeouts_from_cycle_time(db):
    vt = ValidityTracker(db, CMAP)
    assert vt.timeout_of("Dampers") == pytest.approx(0.010)  # max(5 x 2 ms, 10 ms)
    assert vt.timeout_of("Steering") == pytest.approx(0.025)
    assert vt.timeout_of("VehicleSpeed") == pytest.approx(0.050)
    assert "WheelForceTransducer" not in vt.monitored_messages  # ground truth is not an input
    vt2 = ValidityTracker(db, CMAP, ValidityConfig(timeout_factor=10, min_timeout_s=0.0, timeouts_s={"Steering": 1}))
    assert vt2.timeout_of("Dampers") == pytest.approx(0.020) and vt2.timeout_of("Steering") == 1.0


def test_initially_required_stale_optional_absent(db):
    st = ValidityTracker(db, CMAP).status(0.0)
    req_bits = (StatusBits.DAMPERS | StatusBits.STEERING | StatusBits.IMU_ACCEL | StatusBits.IMU_GYRO
                | StatusBits.WHEEL_SPEEDS)
    assert st.bitmask == req_bits
    assert st.absent_messages == {"VehicleSpeed", "UprightAccel"}
    assert "damper_fl" in st.invalid_channels and not st.ok


def test_stale_after_timeout_and_recovery(rig):
    vt, feed, feed_all = rig
    for i in range(10):
        feed_all(1.0 + i * 0.002)
    t_last = 1.018
    st = vt.status(t_last + 0.005)
    assert st.ok and st.bitmask == 0 and not st.invalid_channels
    # Dampers timeout is 10 ms: fresh just before, stale just after
    assert not vt.status(t_last + 0.0099).bitmask & StatusBits.DAMPERS
    assert vt.status(t_last + 0.0101).bitmask & StatusBits.DAMPERS
    # dampers stop; everything else keeps coming
    for i in range(1, 20):
        for m in ("Steering", "ImuAccel", "ImuGyro", "WheelSpeeds"):
            feed(m, t_last + i * 0.002)
    now = t_last + 19 * 0.002
    st = vt.status(now)
    assert st.stale_messages == {"Dampers"}
    assert st.bitmask == StatusBits.DAMPERS
    assert {"damper_fl", "damper_rr"} <= st.invalid_channels and "rack" not in st.invalid_channels
    feed("Dampers", now)
    assert vt.status(now + 0.001).bitmask == 0


def test_optional_message_stale_once_seen(rig):
    vt, feed, feed_all = rig
    feed_all(0.0)
    feed("UprightAccel", 0.0, **{f"upright_accel_{c}": 1.0 for c in ("fl", "fr", "rl", "rr")})
    assert vt.status(0.001).bitmask == 0
    feed_all(0.05)
    st = vt.status(0.05)
    assert st.stale_messages == {"UprightAccel"} and st.bitmask == StatusBits.UPRIGHT_ACCEL


def test_nan_sna_flagged_and_cleared(rig):
    vt, feed, feed_all = rig
    feed_all(0.0)
    feed("Dampers", 0.001, damper_fr=float("nan"))  # encoded as SNA on the bus
    st = vt.status(0.002)
    assert st.nan_channels == {"damper_fr"} and st.bitmask == StatusBits.NAN_INPUT
    assert st.invalid_channels == {"damper_fr"}
    feed("Dampers", 0.003)
    assert vt.status(0.004).bitmask == 0


def test_out_of_range_flagged(db):
    cfg = ValidityConfig(physical_limits={"damper_fl": (-0.05, 0.05), "accel_z": (-30.0, 30.0)})
    vt = ValidityTracker(db, CMAP, cfg)
    t = 0.0
    for m, si in INPUTS.items():
        vt.update(DecodedFrame(m, 0, t, dict(si)))
    assert vt.status(t).bitmask == 0
    vt.update(DecodedFrame("Dampers", 0x100, 0.001, {**INPUTS["Dampers"], "damper_fl": 0.08}))
    st = vt.status(0.002)
    assert st.out_of_range_channels == {"damper_fl"} and st.bitmask == StatusBits.OUT_OF_RANGE
    vt.update(DecodedFrame("Dampers", 0x100, 0.003, dict(INPUTS["Dampers"])))
    assert vt.status(0.003).bitmask == 0
    # DBC range (converted to SI) applies even without physical limits
    vt.update(DecodedFrame("ImuAccel", 0x102, 0.004, {**INPUTS["ImuAccel"], "accel_y": 40.0}))
    st = vt.status(0.004)
    assert st.out_of_range_channels == {"accel_y"} and st.bitmask == StatusBits.OUT_OF_RANGE
    # the DBC limits themselves are valid (quantisation round-off tolerated)
    vt.update(DecodedFrame("ImuAccel", 0x102, 0.005, {"accel_x": 32.767, "accel_y": -32.767, "accel_z": 9.81}))
    assert vt.status(0.005).bitmask == 0


def test_stuck_flagged_and_cleared(rig):
    vt, feed, feed_all = rig
    t = 0.0
    k = 0
    # dampers with noise: never stuck
    while t < 1.0:
        k += 1
        feed_all(t, damper_fl=0.001 + 1e-4 * (k % 7), accel_x=0.1 + 1e-3 * (k % 5),
                 damper_fr=0.002 + 1e-4 * (k % 3), damper_rl=0.003 + 1e-4 * (k % 4),
                 damper_rr=0.004 + 1e-4 * (k % 6), accel_y=0.2 + 1e-3 * (k % 4), accel_z=9.81 + 1e-3 * (k % 3))
        t += 0.002
    assert vt.status(t).bitmask == 0
    # damper_rl freezes (others keep moving) for 0.4 s: not yet stuck
    t0 = t
    while t < t0 + 0.8:
        k += 1
        feed_all(t, damper_fl=0.001 + 1e-4 * (k % 7), accel_x=0.1 + 1e-3 * (k % 5),
                 damper_fr=0.002 + 1e-4 * (k % 3), damper_rl=0.0123,
                 damper_rr=0.004 + 1e-4 * (k % 6), accel_y=0.2 + 1e-3 * (k % 4), accel_z=9.81 + 1e-3 * (k % 3))
        st = vt.status(t)
        if t - t0 < 0.49:
            assert st.bitmask == 0, t - t0
        t += 0.002
    st = vt.status(t)
    assert st.stuck_channels == {"damper_rl"} and st.bitmask == StatusBits.STUCK
    assert "damper_rl" in st.invalid_channels
    # constant steering / wheel speeds are normal, never "stuck"
    assert not ({"rack", "wheel_speed_fl", "yaw_rate"} & st.stuck_channels)
    feed("Dampers", t, damper_rl=0.0124)
    assert vt.status(t).bitmask == 0


def test_stuck_configurable(db):
    cfg = ValidityConfig(stuck_after_s=0.1, stuck_channels=frozenset({"rack"}))
    vt = ValidityTracker(db, CMAP, cfg)
    for i in range(100):
        t = i * 0.002
        for m, si in INPUTS.items():
            vt.update(DecodedFrame(m, 0, t, dict(si)))
    st = vt.status(0.198)
    assert st.stuck_channels == {"rack"}  # dampers constant too, but not watched here


def test_bus_error_bit_and_robustness(db):
    vt = ValidityTracker(db, CMAP)
    for m, si in INPUTS.items():
        vt.update(DecodedFrame(m, 0, 0.0, dict(si)))
    vt.mark_bus_error(0.001)
    assert vt.status(0.002).bitmask == StatusBits.BUS_ERROR
    # garbage never raises
    vt.update(DecodedFrame("Dampers", 0x100, "not a time", {"damper_fl": 1.0}))  # type: ignore[arg-type]
    vt.update(None)  # type: ignore[arg-type]
    vt.update(DecodedFrame("NoSuchMessage", 1, 0.0, {}))
    vt.update(DecodedFrame("Dampers", 0x100, 0.003, {"damper_fl": "x"}))  # type: ignore[dict-item]
    assert vt.errors >= 2
    st = vt.status(float("nan"))
    assert isinstance(st.bitmask, int)
    vt.reset()
    assert vt.status(0.0).bitmask & StatusBits.DAMPERS


def test_decoder_to_tracker_with_sna_on_the_wire(db):
    dec = FrameDecoder(db, CMAP)
    vt = ValidityTracker(db, CMAP)
    raw = bytes([0x00, 0x80]) + bytes(6)  # DamperFL = SNA
    vt.update(dec.decode(can.Message(arbitration_id=0x100, is_extended_id=False, data=raw, timestamp=0.0)))
    st = vt.status(0.001)
    assert "damper_fl" in st.nan_channels and st.bitmask & StatusBits.NAN_INPUT
    assert math.isnan(dec.decode(can.Message(arbitration_id=0x100, is_extended_id=False, data=raw)).channels[
        "damper_fl"])


# -- one rule: live (per frame) == offline (vectorised) ----------------------------------------
DEMO_LOG = Path(__file__).resolve().parents[1] / "models" / "fs_car" / "demo" / "autocross_demo.blf"


def _live_and_offline(arr, db, cfg=None):
    """The same frames through the live path (FrameDecoder -> ValidityTracker.status at each
    trigger, lag from the WindowAssembler, as the service does) and the offline one
    (decode_bulk -> replay.row_validity / ValidityRule.rows at the windows' trigger times)."""
    decoded = decode_bulk(arr.t, arr.ids, arr.data, arr.dlc, flags=arr.flags, db=db, channel_map=CMAP)
    win = windows_from_streams(decoded, timebase=trigger_timebase(db, "Dampers"))
    vt = ValidityTracker(db, CMAP, cfg)
    errs = arr.t[(arr.flags & FLAG_ERROR) != 0]
    offline = row_validity(decoded, win.t, vt, None, db, win.clock_lag, bus_errors=errs)
    flags = vt.rule.rows(decoded, win.t, win.clock_lag, errs)
    dec, asm = FrameDecoder(db, CMAP), WindowAssembler()
    live = []
    for m in arrays_to_messages(arr):
        fr = dec.decode(m)
        if fr is None:
            if m.is_error_frame:  # as EstimatorService._rejected marks it
                vt.mark_bus_error(m.timestamp)
            continue
        vt.update(fr)
        if asm.update(fr):
            live.append(vt.status(fr.timestamp, asm.clock_lag))
    assert len(live) == win.n
    return live, offline, flags, win


def _assert_same(live, offline, flags):
    """Bit for bit: the bitmask and invalid channels (what the estimator reads), and every
    field of the status (stale/absent messages, NaN, out-of-range, stuck channels)."""
    np.testing.assert_array_equal(np.array([s.bitmask for s in live]), offline.bitmask)
    for i, s in enumerate(live):
        inv = frozenset(c for c, v in offline.invalid.items() if v[i])
        assert s.invalid_channels == inv, (i, s, inv)
        assert s == flags.status(i), (i, s, flags.status(i))


@pytest.fixture(scope="module")
def demo_arrays():
    return read_log(DEMO_LOG)


def _slice(arr, t1):
    k = int(np.searchsorted(arr.t, arr.t[0] + t1))
    return LogArrays(*(a[:k] for a in arr))


def _frames_of(arr, db, message, t_from, t_to):
    fid = db.get_message_by_name(message).frame_id
    rel = arr.t - arr.t[0]
    return (arr.ids == fid) & (rel >= t_from) & (rel < t_to)


def _set_raw(arr, sel, byte, raw):
    """Write a little-endian int16 raw value at ``byte`` of the selected frames (Intel signals)."""
    arr.data[sel, byte:byte + 2] = np.frombuffer(np.int16(raw).tobytes(), np.uint8)


def test_live_equals_offline_on_demo_log(db, demo_arrays):
    live, offline, flags, _ = _live_and_offline(demo_arrays, db)
    _assert_same(live, offline, flags)
    assert (offline.bitmask == 0).mean() > 0.99  # a clean log: only the first trigger (nothing else seen yet)


def _fault(kind, arr, db):
    """Inject one fault into a copy of ``arr``; (arrays, config, rows it must flag, bit)."""
    arr = LogArrays(*(a.copy() for a in arr))
    cfg = None
    if kind == "silent":  # the gyro stops for 0.1 s, the upright accelerometers for good after 2 s
        keep = ~_frames_of(arr, db, "ImuGyro", 1.0, 1.1) & ~_frames_of(arr, db, "UprightAccel", 2.0, 99.0)
        arr = LogArrays(*(a[keep] for a in arr))
        return arr, cfg, (1.02, 1.09), StatusBits.IMU_GYRO
    if kind == "sna":  # DamperFR = SNA (raw -32768) for 0.2 s
        _set_raw(arr, _frames_of(arr, db, "Dampers", 1.0, 1.2), 2, -32768)
        return arr, cfg, (1.0, 1.19), StatusBits.NAN_INPUT
    if kind == "stuck":  # DamperRL frozen at one raw value for 1 s (stuck after 0.5 s)
        _set_raw(arr, _frames_of(arr, db, "Dampers", 1.0, 2.0), 4, 1234)
        return arr, cfg, (1.51, 1.99), StatusBits.STUCK
    if kind == "out_of_range":  # DamperFL 300 mm, outside a configured 200 mm physical limit
        _set_raw(arr, _frames_of(arr, db, "Dampers", 1.0, 1.2), 0, 30000)
        cfg = ValidityConfig(physical_limits={"damper_fl": (-0.2, 0.2)})
        return arr, cfg, (1.0, 1.19), StatusBits.OUT_OF_RANGE
    if kind == "bus_error":  # two error frames on the bus, 0.3 s apart (BUS_ERROR held 0.5 s after the last)
        te = arr.t[0] + np.array([1.0, 1.3]) + 1e-4
        n = te.shape[0]
        extra = LogArrays(te, np.zeros(n, arr.ids.dtype), np.zeros((n, 8), np.uint8), np.zeros(n, arr.dlc.dtype),
                          np.full(n, FLAG_ERROR, arr.flags.dtype))
        order = np.argsort(np.concatenate([arr.t, te]), kind="stable")
        arr = LogArrays(*(np.concatenate([a, b])[order] for a, b in zip(arr, extra)))
        return arr, cfg, (1.001, 1.79), StatusBits.BUS_ERROR
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["silent", "sna", "stuck", "out_of_range", "bus_error"])
def test_live_equals_offline_with_faults(db, demo_arrays, kind):
    arr, cfg, (a, b), bit = _fault(kind, _slice(demo_arrays, 3.0), db)
    live, offline, flags, win = _live_and_offline(arr, db, cfg)
    _assert_same(live, offline, flags)
    rel = win.t - arr.t[0]
    inside = (rel >= a) & (rel <= b)
    assert inside.sum() > 10
    assert (offline.bitmask[inside] & bit).all(), kind  # replay flags the fault (stuck / SNA / limits: new)
    assert not (offline.bitmask[rel > 2.6] & bit).any() or kind == "silent"  # and recovers
    if kind == "silent":
        assert (offline.bitmask[rel > 2.1] & StatusBits.UPRIGHT_ACCEL).all()  # optional, once seen: stale


def test_training_rows_use_the_same_rule(db, demo_arrays, tmp_path):
    """A row the runtime would not trust (here: a stuck damper) is not a valid training row."""
    from fsae_wheelload.physics.basic import BasicModel
    from fsae_wheelload.physics.equilibrium import LinkageModel
    from fsae_wheelload.physics.lut import load_lut
    from fsae_wheelload.physics.vehicle import load_vehicle
    from tools.train.data import compute_arrays

    arr, _, (a, b), _ = _fault("stuck", _slice(demo_arrays, 3.0), db)
    log = write_messages(arrays_to_messages(arr), tmp_path / "stuck.blf")
    models = Path(__file__).resolve().parents[1] / "models" / "fs_car"
    v = load_vehicle(models / "vehicle.toml")
    linkage = LinkageModel(v, load_lut(models / "hardpoints_lut.npz", v))
    rows = compute_arrays(log, linkage, BasicModel(v, linkage=linkage))
    la = read_log(log)
    _, offline, _, win = _live_and_offline(la, db)
    np.testing.assert_array_equal(rows["t"], win.t)
    rel = win.t - la.t[0]
    stuck = (rel >= a) & (rel <= b)
    assert (offline.invalid["damper_rl"][stuck]).all()
    assert not rows["valid"][stuck].any()
    core = np.zeros(win.n, bool)
    for c in ("damper_fl", "damper_fr", "damper_rl", "damper_rr", "rack", "accel_x", "accel_y", "accel_z",
              "roll_rate", "pitch_rate", "yaw_rate", "speed"):
        core |= offline.invalid.get(c, np.zeros(win.n, bool))
    assert not (rows["valid"] & core).any()
    assert rows["valid"][(rel > 0.1) & (rel < 0.9)].all()  # the clean part stays valid


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rule_live_equals_rows_random_streams(db, seed):
    """Random streams (runs of equal values, NaN breaking runs, out-of-range values, gaps longer
    than the timeouts, a required message that starts late, random lags): the per-frame tracker
    and the vectorised rule agree at every frame."""
    rng = np.random.default_rng(seed)
    cfg = ValidityConfig(stuck_after_s=0.05, physical_limits={"damper_fl": (-0.01, 0.01), "accel_y": (-5.0, 5.0)})
    vt = ValidityTracker(db, CMAP, cfg)
    frames, cols = [], {}
    for m, sample in INPUTS.items():
        t, t_end = (0.3 if m == "ImuGyro" else 0.0), 2.0
        ts, vals = [], {k: [] for k in sample}
        cur = dict(sample)
        while t < t_end:
            t += rng.choice([0.002, 0.004, 0.05], p=[0.9, 0.08, 0.02]) + rng.uniform(0, 1e-4)  # gaps
            for k in sample:
                r = rng.random()
                if r < 0.03:
                    cur[k] = math.nan
                elif r < 0.10:
                    cur[k] = float(rng.choice([0.0, 0.005, 0.02, 7.0]))  # runs; some out of the limits
            ts.append(t)
            for k in sample:
                vals[k].append(cur[k])
            frames.append(DecodedFrame(m, 0, t, dict(cur)))
        cols[m] = DecodedMessage(np.array(ts), {k: np.array(v) for k, v in vals.items()})
    frames.sort(key=lambda f: f.timestamp)
    t_q = np.array([f.timestamp for f in frames])
    lag = rng.uniform(0, 0.02, t_q.shape)
    flags = vt.rule.rows(cols, t_q, lag)
    for i, f in enumerate(frames):
        vt.update(f)
        assert vt.status(f.timestamp, float(lag[i])) == flags.status(i), i
    assert flags.stuck and any(v.any() for v in flags.stuck.values())
    assert any(v.any() for v in flags.nan.values()) and any(v.any() for v in flags.out_of_range.values())
    assert any(v.any() for v in flags.stale.values())
