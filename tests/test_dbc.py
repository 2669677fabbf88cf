"""The project DBC: loads strictly, follows the conventions, round-trips."""
from __future__ import annotations

from pathlib import Path

import cantools
import pytest

from fsae_wheelload.canio import DatabaseError, default_dbc_path, load_database

DBC = Path(__file__).resolve().parents[1] / "dbc" / "fsae_wheelload.dbc"

EXPECTED_IDS = {
    "Dampers": 0x100,
    "Steering": 0x101,
    "ImuAccel": 0x102,
    "ImuGyro": 0x103,
    "WheelSpeeds": 0x104,
    "VehicleSpeed": 0x105,
    "UprightAccel": 0x106,
    "WheelForceTransducer": 0x200,
    "WheelLoadEstimate": 0x300,
    "WheelLoadSigma": 0x301,
    "EstimatorStatus": 0x302,
    "DamperZeroOffsets": 0x303,
}
EXPECTED_CYCLE_MS = {
    "Dampers": 2, "Steering": 5, "ImuAccel": 2, "ImuGyro": 2, "WheelSpeeds": 5, "VehicleSpeed": 10,
    "UprightAccel": 2, "WheelForceTransducer": 2, "WheelLoadEstimate": 2, "WheelLoadSigma": 2,
    "EstimatorStatus": 2, "DamperZeroOffsets": 1000,
}


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC), strict=True)


def test_default_path_is_project_dbc():
    assert default_dbc_path().resolve() == DBC.resolve()
    assert {m.name for m in load_database().messages} == set(EXPECTED_IDS)


def test_env_var_overrides(monkeypatch, tmp_path):
    monkeypatch.setenv("FSAE_WHEELLOAD_DBC", str(tmp_path / "nope.dbc"))
    with pytest.raises(DatabaseError, match="nope.dbc"):
        load_database()


def test_load_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.dbc"
    bad.write_text("BO_ this is not a dbc\n")
    with pytest.raises(DatabaseError, match="bad.dbc"):
        load_database(bad)
    with pytest.raises(DatabaseError, match="missing.dbc.*not found"):
        load_database(tmp_path / "missing.dbc")


def test_messages_ids_and_layout(db):
    assert {m.name: m.frame_id for m in db.messages} == EXPECTED_IDS
    for m in db.messages:
        assert m.length == 8, m.name
        assert not m.is_extended_frame, m.name
        assert m.frame_id < 0x800
        assert m.cycle_time == EXPECTED_CYCLE_MS[m.name], m.name
        assert m.comment, m.name
        assert m.senders, m.name
        for s in m.signals:
            assert s.byte_order == "little_endian", (m.name, s.name)
            assert s.unit, (m.name, s.name)
            assert s.comment, (m.name, s.name)
            assert s.minimum is not None and s.maximum is not None


def test_attribute_definitions_and_header_comment():
    text = DBC.read_text()
    assert 'BA_DEF_ BO_ "GenMsgCycleTime" INT' in text
    assert 'BA_DEF_DEF_ "GenMsgCycleTime"' in text
    assert text.count('BA_ "GenMsgCycleTime" BO_') == len(EXPECTED_IDS)
    header = next(line for line in text.splitlines() if line.startswith('CM_ "'))
    assert "ISO 8855" in header and "compression positive" in header


def test_value_tables(db):
    dampers = db.get_message_by_name("Dampers")
    for s in dampers.signals:
        assert s.is_signed and s.length == 16 and s.scale == 0.01
        assert {k: str(v) for k, v in s.choices.items()} == {-32768: "SNA"}
    mode = db.get_message_by_name("EstimatorStatus").get_signal_by_name("Mode")
    assert {k: str(v) for k, v in mode.choices.items()} == {
        0: "MODEL", 1: "PHYSICS_FALLBACK", 2: "DEGRADED", 3: "NO_OUTPUT",
    }
    st = db.get_message_by_name("EstimatorStatus")
    crc = st.get_signal_by_name("Crc8")
    assert (crc.start, crc.length) == (56, 8)
    assert "0x1D" in crc.comment and "0xFF" in crc.comment
    stale = st.get_signal_by_name("StaleInputs").comment
    for word in ("bit0 Dampers", "bit7 NaN", "bit9 stuck", "bit11", "bit13 CAL_DRIFT", "bit14 CAL_ACTIVE"):
        assert word in stale


def test_ranges_fit(db):
    """Ranges from the brief fit the chosen bit widths."""
    def rng(msg, sig):
        s = db.get_message_by_name(msg).get_signal_by_name(sig)
        return s.minimum, s.maximum

    assert rng("Dampers", "DamperFL")[1] >= 327.0
    assert rng("ImuAccel", "AccelZ")[1] >= 32.0
    assert rng("WheelForceTransducer", "FzFL") == (0, 32767)
    assert rng("WheelLoadSigma", "FzSigmaFL")[1] >= 6000


@pytest.mark.parametrize("where", ["min", "mid", "max"])
def test_encode_decode_round_trip(db, where):
    for m in db.messages:
        values = {}
        for s in m.signals:
            lo, hi = s.minimum, s.maximum
            v = {"min": lo, "max": hi, "mid": (lo + hi) / 2}[where]
            values[s.name] = v
        data = m.encode(values, scaling=True, strict=True)
        assert len(data) == 8
        back = m.decode(data, decode_choices=False)
        for s in m.signals:
            assert abs(back[s.name] - values[s.name]) <= abs(s.scale) / 2 + 1e-9, (m.name, s.name, where)


def test_canmatrix_round_trip(tmp_path):
    import canmatrix.formats

    cm = canmatrix.formats.loadp_flat(str(DBC))
    out = tmp_path / "rt.dbc"
    canmatrix.formats.dumpp({"": cm}, str(out))
    cm2 = canmatrix.formats.loadp_flat(str(out))

    def summary(matrix):
        return {
            fr.name: (
                fr.arbitration_id.id,
                fr.size,
                {
                    s.name: (s.start_bit, s.size, float(s.factor), float(s.offset), s.is_signed, s.is_little_endian)
                    for s in fr.signals
                },
            )
            for fr in matrix.frames
        }

    assert summary(cm2) == summary(cm)
    assert set(summary(cm)) == set(EXPECTED_IDS)
    # and cantools still reads canmatrix' output strictly
    db2 = cantools.database.load_file(str(out), strict=True)
    assert {m.name for m in db2.messages} == set(EXPECTED_IDS)
