"""Per-frame and bulk decoders equal cantools; rejects are counted; logs read cleanly."""
from __future__ import annotations

import math
import random

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fsae_wheelload.canio import (
    ALL_CHANNELS,
    FLAG_ERROR,
    FLAG_EXTENDED,
    FLAG_REMOTE,
    REQUIRED_CHANNELS,
    ChannelMap,
    ChannelMapError,
    ChannelSpec,
    DecodeCounters,
    FrameDecoder,
    LogReadError,
    MissingMessagesError,
    decode_bulk,
    frames_to_arrays,
    load_database,
    read_log,
    require_messages,
)

NAN = float("nan")


@pytest.fixture(scope="module")
def db():
    return load_database()


@pytest.fixture(scope="module")
def cmap():
    return ChannelMap.default()


# ------------------------------------------------------------------ reference
def reference(db, cmap, frame_id, data):
    """cantools decode_message (no choices, scaling) converted with the channel map."""
    m = db.get_message_by_frame_id(frame_id)
    phys = db.decode_message(frame_id, bytes(data), decode_choices=False, scaling=True)
    raw = db.decode_message(frame_id, bytes(data), decode_choices=False, scaling=False)
    by_sig = {s.signal: s for s in cmap.by_message(m.name)}
    out = {}
    for sig in m.signals:
        if sig.name not in phys:  # multiplexed signal not selected in this frame
            continue
        spec = by_sig.get(sig.name)
        key = spec.name if spec is not None else sig.name
        sna = [k for k, v in (sig.choices or {}).items() if str(v) == "SNA"]
        if sna and raw[sig.name] == sna[0]:
            out[key] = NAN
        else:
            out[key] = spec.to_si(phys[sig.name]) if spec is not None else float(phys[sig.name])
    return m.name, out


def same(a: float, b: float) -> bool:
    """Bit-identical (NaN equals NaN)."""
    return (math.isnan(a) and math.isnan(b)) or (a == b and math.copysign(1, a) == math.copysign(1, b))


def test_channel_names_and_groups(cmap):
    expected = (
        [f"damper_{c}" for c in ("fl", "fr", "rl", "rr")]
        + ["rack", "steer_wheel", "accel_x", "accel_y", "accel_z", "roll_rate", "pitch_rate", "yaw_rate"]
        + [f"wheel_speed_{c}" for c in ("fl", "fr", "rl", "rr")]
        + ["speed"]
        + [f"upright_accel_{c}" for c in ("fl", "fr", "rl", "rr")]
        + [f"fz_true_{c}" for c in ("fl", "fr", "rl", "rr")]
    )
    assert list(cmap.names) == expected == list(ALL_CHANNELS)
    assert set(cmap.optional) == {"steer_wheel", "speed"} | {
        f"{p}_{c}" for p in ("upright_accel", "fz_true") for c in ("fl", "fr", "rl", "rr")
    }
    assert set(cmap.required) == REQUIRED_CHANNELS
    assert cmap["damper_fl"].scale == 1e-3 and cmap["yaw_rate"].scale == math.pi / 180


def test_si_conversion(db):
    dec = FrameDecoder(db)
    msg = can.Message(arbitration_id=0x100, is_extended_id=False, data=(1234).to_bytes(2, "little", signed=True)
                      + (-500).to_bytes(2, "little", signed=True) + bytes([0x00, 0x80]) + bytes(2))
    fr = dec.decode(msg)
    assert fr.message == "Dampers"
    assert fr.channels["damper_fl"] == pytest.approx(0.01234)
    assert fr.channels["damper_fr"] == pytest.approx(-0.005)
    assert math.isnan(fr.channels["damper_rl"])  # SNA
    assert fr.raw["damper_rl"] == -32768
    gyro = can.Message(arbitration_id=0x103, is_extended_id=False, data=(9000).to_bytes(2, "little") + bytes(6))
    assert dec.decode(gyro).channels["roll_rate"] == pytest.approx(math.radians(90.0))


def _random_payload(rng: random.Random, sna: bool) -> bytes:
    b = bytearray(rng.getrandbits(8) for _ in range(8))
    if sna:
        k = rng.randrange(4) * 2
        b[k : k + 2] = rng.choice([b"\x00\x80", b"\xff\xff"])
    return bytes(b)


def test_frame_decoder_equals_cantools(db, cmap):
    rng = random.Random(1)
    dec = FrameDecoder(db, cmap)
    for _ in range(3000):
        m = rng.choice(db.messages)
        data = _random_payload(rng, rng.random() < 0.2)
        fr = dec.decode(can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=data, timestamp=1.5))
        name, ref = reference(db, cmap, m.frame_id, data)
        assert fr.message == name and fr.timestamp == 1.5
        assert fr.channels.keys() == ref.keys()
        for k in ref:
            assert same(fr.channels[k], ref[k]), (name, k, fr.channels[k], ref[k])
    assert dec.counters.decoded == dec.counters.received == 3000


def test_counters_and_rejects(db):
    dec = FrameDecoder(db)
    good = can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes(8))
    frames = [
        good,
        can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8)),  # unknown
        can.Message(arbitration_id=0x100, is_extended_id=True, data=bytes(8)),  # extended, not in DBC
        can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes(6)),  # short
        can.Message(arbitration_id=0x100, is_extended_id=False, is_error_frame=True),
        can.Message(arbitration_id=0x100, is_extended_id=False, is_remote_frame=True, dlc=8),
        can.Message(arbitration_id=0x100, is_extended_id=False, is_fd=True, data=bytes(8)),
    ]
    for f in frames:
        dec.decode(f)
    bad = can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes(8))
    bad.data = None  # malformed object: counted, not raised
    assert dec.decode(bad) is None
    c = dec.counters
    assert (c.received, c.decoded, c.unknown_id, c.bad_dlc, c.error_frame, c.remote_frame, c.fd_frame,
            c.exception) == (8, 1, 2, 1, 1, 1, 1, 1)
    assert c.consistent() and c.received == c.decoded + c.rejected


_IDS = [0x100, 0x101, 0x102, 0x103, 0x104, 0x105, 0x106, 0x200, 0x300, 0x301, 0x302]


@st.composite
def frames(draw):
    ext = draw(st.booleans())
    if draw(st.booleans()):
        aid = draw(st.sampled_from(_IDS))
    else:
        aid = draw(st.integers(0, 0x1FFFFFFF if ext else 0x7FF))
    fd = draw(st.booleans())
    n = draw(st.sampled_from([0, 8, 12, 16, 20, 24, 32, 48, 64]) if fd else st.integers(0, 8))
    data = draw(st.binary(min_size=n, max_size=n))
    dlc = draw(st.one_of(st.just(n), st.integers(0, 15)))
    return can.Message(
        timestamp=draw(st.floats(allow_nan=True, allow_infinity=True)),
        arbitration_id=aid,
        is_extended_id=ext,
        is_fd=fd,
        is_error_frame=draw(st.booleans()) and draw(st.booleans()),
        is_remote_frame=draw(st.booleans()) and draw(st.booleans()),
        dlc=dlc,
        data=data,
        check=False,
    )


_FUZZ_DEC = FrameDecoder(load_database())


@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frames())
def test_fuzz_never_raises(msg):
    c = _FUZZ_DEC.counters
    before = c.received
    out = _FUZZ_DEC.decode(msg)
    assert c.received == before + 1
    assert c.consistent()
    if out is not None:
        assert not (msg.is_error_frame or msg.is_remote_frame or msg.is_fd or msg.is_extended_id)
        assert len(msg.data) == 8 and msg.dlc == 8


# ------------------------------------------------------------------ bulk + logs
N_FRAMES = 12_000


def _make_frames(db) -> list[can.Message]:
    rng = random.Random(7)
    msgs = db.messages
    out = []
    t = 1_700_000_000.0
    for i in range(N_FRAMES):
        t += 0.0002
        r = rng.random()
        if r < 0.01:
            out.append(can.Message(timestamp=t, arbitration_id=rng.randrange(0x400, 0x7FF),
                                   is_extended_id=False, data=_random_payload(rng, False)))
        elif r < 0.015:
            out.append(can.Message(timestamp=t, arbitration_id=0x100, is_extended_id=True,
                                   data=_random_payload(rng, False)))
        elif r < 0.02:
            out.append(can.Message(timestamp=t, arbitration_id=0x101, is_extended_id=False, data=bytes(5)))
        elif r < 0.022:
            out.append(can.Message(timestamp=t, arbitration_id=0x100, is_extended_id=False,
                                   is_remote_frame=True, dlc=8))
        elif r < 0.024:
            out.append(can.Message(timestamp=t, arbitration_id=0, is_extended_id=False, is_error_frame=True))
        else:
            m = rng.choice(msgs)
            out.append(can.Message(timestamp=t, arbitration_id=m.frame_id, is_extended_id=False,
                                   data=_random_payload(rng, rng.random() < 0.1)))
    return out


@pytest.fixture(scope="module")
def generated(db, tmp_path_factory):
    frames_ = _make_frames(db)
    d = tmp_path_factory.mktemp("logs")
    paths = {}
    for suffix in (".blf", ".asc"):
        p = d / f"gen{suffix}"
        with can.Logger(str(p)) as w:
            for f in frames_:
                w.on_message_received(f)
        paths[suffix] = p
    return frames_, paths


def _check_bulk_against_cantools(db, cmap, arr):
    counters = DecodeCounters()
    out = decode_bulk(arr.t, arr.ids, arr.data, arr.dlc, flags=arr.flags, db=db, channel_map=cmap,
                      counters=counters)
    # reference, frame by frame
    ref: dict[str, list] = {}
    fd = FrameDecoder(db, cmap)
    for i in range(len(arr.t)):
        msg = can.Message(timestamp=arr.t[i], arbitration_id=int(arr.ids[i]),
                          is_extended_id=bool(arr.flags[i] & FLAG_EXTENDED),
                          is_remote_frame=bool(arr.flags[i] & FLAG_REMOTE),
                          is_error_frame=bool(arr.flags[i] & FLAG_ERROR),
                          dlc=int(arr.dlc[i]), data=bytes(arr.data[i, : arr.dlc[i]]))
        fr = fd.decode(msg)
        if fr is None:
            continue
        name, vals = reference(db, cmap, fr.frame_id, msg.data)
        ref.setdefault(name, []).append((arr.t[i], vals))
    assert counters.as_dict() == fd.counters.as_dict()
    assert counters.consistent()
    assert set(out) == set(ref)
    total = 0
    for name, rows in ref.items():
        t, ch = out[name]
        assert np.array_equal(t, np.array([r[0] for r in rows]))
        for k in rows[0][1]:
            expect = np.array([r[1][k] for r in rows], dtype=np.float64)
            got = ch[k]
            assert got.dtype == np.float64
            # bit-identical, NaN in the same places
            assert np.array_equal(got.view(np.uint64)[~np.isnan(got)], expect.view(np.uint64)[~np.isnan(expect)])
            assert np.array_equal(np.isnan(got), np.isnan(expect)), (name, k)
        total += len(rows)
    return counters, total


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_bulk_decode_bit_identical_through_logs(db, cmap, generated, suffix):
    frames_, paths = generated
    arr = read_log(paths[suffix])
    assert len(arr.t) == len(frames_)
    ref = read_log(paths[suffix], reader="python-can")  # the vectorised BLF reader equals python-can's
    for name, x, y in zip(arr._fields, arr, ref):
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), name
    # payloads survive the log format
    for i in (0, 1, 500, len(frames_) - 1):
        f = frames_[i]
        if not f.is_remote_frame:
            assert bytes(arr.data[i, : arr.dlc[i]]) == bytes(f.data)
    counters, total = _check_bulk_against_cantools(db, cmap, arr)
    assert total >= 10_000
    assert counters.unknown_id > 0 and counters.bad_dlc > 0
    assert counters.error_frame > 0 and counters.remote_frame > 0
    assert counters.received == len(frames_)


@pytest.mark.parametrize("suffix", [".log", ".csv", ".mf4"])
def test_read_log_other_formats(db, tmp_path, suffix):
    frames_ = _make_frames(db)[:1500]
    p = tmp_path / f"small{suffix}"
    with can.Logger(str(p)) as w:
        for f in frames_:
            w.on_message_received(f)
    arr = read_log(p)
    assert len(arr.t) == len(frames_)
    for i, f in enumerate(frames_):
        if not (f.is_remote_frame or f.is_error_frame):
            assert arr.ids[i] == f.arbitration_id
            assert bytes(arr.data[i, : arr.dlc[i]]) == bytes(f.data)
    _check_bulk_against_cantools(db, ChannelMap.default(), arr)


def test_bulk_in_memory_and_remapped(db, tmp_path):
    toml = tmp_path / "team.toml"
    toml.write_text(
        "[channels.damper_fl]\nsign = -1\n\n"
        "[channels.rack]\nscale = 0.001\noffset = 0.002\n"
    )
    cmap = ChannelMap.from_toml(toml)
    assert cmap["damper_fl"].sign == -1 and cmap["damper_fl"].scale == 1e-3
    arr = frames_to_arrays(_make_frames(db)[:3000])
    _check_bulk_against_cantools(db, cmap, arr)
    fd = FrameDecoder(db, cmap)
    fr = fd.decode(can.Message(arbitration_id=0x100, is_extended_id=False, data=(100).to_bytes(2, "little") + bytes(6)))
    assert fr.channels["damper_fl"] == pytest.approx(-0.001)


TEAM_DBC = """VERSION ""
NS_ :
BS_:
BU_: A
BO_ 16 Moto: 8 A
 SG_ DamperA : 7|12@0- (0.05,-1) [-100|100] "mm" A
 SG_ DamperB : 11|16@0+ (0.01,0) [0|655.35] "mm" A
BO_ 17 Mux: 8 A
 SG_ Sel M : 0|8@1+ (1,0) [0|255] "" A
 SG_ Rack m0 : 8|16@1- (0.01,0) [-300|300] "mm" A
 SG_ Steer m1 : 8|16@1- (0.1,0) [-3000|3000] "deg" A
BO_ 18 Short: 3 A
 SG_ AccX : 4|16@1- (0.001,0) [-30|30] "m/s^2" A
"""


def test_team_dbc_motorola_mux_short(tmp_path):
    """Motorola signals go through the fast path, multiplexed messages through cantools; both exact."""
    p = tmp_path / "team.dbc"
    p.write_text(TEAM_DBC)
    db = load_database(p)
    cmap = ChannelMap.from_specs(
        [
            ChannelSpec("damper_fl", "Moto", "DamperA", 1e-3),
            ChannelSpec("damper_fr", "Moto", "DamperB", 1e-3, 0.0, -1),
            ChannelSpec("rack", "Mux", "Rack", 1e-3),
            ChannelSpec("accel_x", "Short", "AccX"),
        ]
    )
    rng = random.Random(3)
    frames_ = []
    for i in range(600):
        m = rng.choice(db.messages)
        data = bytearray(rng.getrandbits(8) for _ in range(m.length))
        if m.name == "Mux":
            data[0] = rng.choice([0, 1])
        frames_.append(can.Message(timestamp=float(i), arbitration_id=m.frame_id, is_extended_id=False,
                                   data=bytes(data)))
    fd = FrameDecoder(db, cmap)
    for f in frames_:
        fr = fd.decode(f)
        _, ref = reference(db, cmap, f.arbitration_id, f.data)
        assert fr.channels.keys() == ref.keys()
        for k in ref:
            assert same(fr.channels[k], ref[k])
    arr = frames_to_arrays(frames_)
    out = decode_bulk(arr.t, arr.ids, arr.data, arr.dlc, flags=arr.flags, db=db, channel_map=cmap)
    moto = [f for f in frames_ if f.arbitration_id == 16]
    exp = np.array([reference(db, cmap, 16, f.data)[1]["damper_fl"] for f in moto])
    assert np.array_equal(out["Moto"].channels["damper_fl"], exp)
    short = [f for f in frames_ if f.arbitration_id == 18]
    exp = np.array([reference(db, cmap, 18, f.data)[1]["accel_x"] for f in short])
    assert np.array_equal(out["Short"].channels["accel_x"], exp)


# ------------------------------------------------------------------ errors
def test_read_log_errors(tmp_path):
    with pytest.raises(LogReadError, match=r"missing\.blf.*not found"):
        read_log(tmp_path / "missing.blf")
    empty = tmp_path / "empty.asc"
    empty.write_bytes(b"")
    with pytest.raises(LogReadError, match=r"empty\.asc.*empty"):
        read_log(empty)
    garbage = tmp_path / "garbage.blf"
    garbage.write_bytes(bytes(random.Random(0).getrandbits(8) for _ in range(4096)))
    with pytest.raises(LogReadError, match=r"garbage\.blf.*corrupt"):
        read_log(garbage)
    text = tmp_path / "notes.asc"
    text.write_text("hello\nthis is not a CAN log\n")
    with pytest.raises(LogReadError, match=r"notes\.asc.*no CAN frames"):
        read_log(text)
    binary_asc = tmp_path / "bin.asc"
    binary_asc.write_bytes(bytes(range(256)) * 8)
    with pytest.raises(LogReadError, match=r"bin\.asc"):
        read_log(binary_asc)
    odd = tmp_path / "log.xyz"
    odd.write_text("x")
    with pytest.raises(LogReadError, match=r"log\.xyz.*unsupported"):
        read_log(odd)


def test_require_messages(db):
    arr = frames_to_arrays([can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes(8))])
    out = decode_bulk(arr.t, arr.ids, arr.data, arr.dlc, flags=arr.flags, db=db)
    require_messages(out, ["Dampers"])
    with pytest.raises(MissingMessagesError, match="ImuAccel.*Steering|Steering.*ImuAccel") as ei:
        require_messages(out, ["Dampers", "Steering", "ImuAccel"], source="run7.blf")
    assert "run7.blf" in str(ei.value) and "Dampers" in str(ei.value)


# ------------------------------------------------------------------ channel map files
def test_channel_map_toml_errors(tmp_path):
    def write(text):
        p = tmp_path / "m.toml"
        p.write_text(text)
        return p

    cases = [
        ("[channels.dampr_fl]\nsign = 1\n", "channels.dampr_fl.*unknown channel.*damper_fl"),
        ("[channels.damper_fl]\nsign = 2\n", r"channels\.damper_fl\.sign.*expected 1 or -1.*2"),
        ("[channels.damper_fl]\nscale = 0\n", r"channels\.damper_fl\.scale.*non-zero"),
        ("[channels.damper_fl]\noffset = nan\n", r"channels\.damper_fl\.offset.*finite"),
        ("[channels.damper_fl]\nmessage = 3\n", r"channels\.damper_fl\.message.*string"),
        ("[channels.damper_fl]\nfactor = 3\n", r"factor.*unknown key.*message, signal, scale, offset, sign"),
        ("[channels]\ndamper_fl = 3\n", r"channels\.damper_fl.*expected a table"),
        ("[channels\n", "invalid TOML"),
    ]
    for text, pattern in cases:
        p = write(text)
        with pytest.raises(ChannelMapError, match=pattern) as ei:
            ChannelMap.from_toml(p)
        assert str(p) in str(ei.value)
    with pytest.raises(ChannelMapError, match="nope.toml.*not found"):
        ChannelMap.from_toml(tmp_path / "nope.toml")
    assert ChannelMap.from_toml(write("[vehicle]\nmass = 3\n")).specs == ChannelMap.default().specs


def test_validate_against(tmp_path):
    db = load_database()
    assert ChannelMap.default().validate_against(db).names == ChannelMap.default().names
    # a car without upright accelerometers: optional channels pruned
    db.messages.remove(db.get_message_by_name("UprightAccel"))
    db.refresh()
    pruned = ChannelMap.default().validate_against(db)
    assert "upright_accel_fl" not in pruned and "damper_fl" in pruned
    with pytest.raises(ChannelMapError, match="upright_accel_fl.*UprightAccel"):
        ChannelMap.default().validate_against(db, allow_missing_optional=False)
    # a required signal renamed in the team's DBC
    bad = ChannelMap.from_mapping({"damper_rr": {"signal": "DamperRearRight"}}, source="team.toml")
    with pytest.raises(ChannelMapError, match="team.toml.*damper_rr.*DamperRearRight.*Dampers"):
        bad.validate_against(db)
