"""Log I/O (canio/logs.py): the vectorised BLF / MF4 readers equal python-can's readers bit for
bit, the numpy BLF writer equals python-can's BLFWriter byte for byte, and incomplete files are
reported (truncated / unfinalised BLF: a warning naming the file; truncated MF4: a clear error)."""

from __future__ import annotations

import logging
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import can
import numpy as np
import pytest

from fsae_wheelload.canio import blf
from fsae_wheelload.canio.logs import (
    IncompleteLogError,
    LogArrays,
    LogReadError,
    read_log,
    write_frames,
    write_messages,
)

REPO = Path(__file__).resolve().parent.parent
DEMO_LOG = REPO / "models" / "fs_car" / "demo" / "autocross_demo.blf"
SIM_DIR = REPO / "data" / "sim"
T0 = 1717200000.0


def assert_identical(a: LogArrays, b: LogArrays) -> None:
    """Same dtypes, shapes and bytes in every column (timestamps compared as float64 bit patterns)."""
    for name, x, y in zip(LogArrays._fields, a, b):
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name


def mixed_messages(n: int = 4000, seed: int = 1) -> list[can.Message]:
    """Standard / extended data frames of every dlc, remote frames and error frames."""
    rng = np.random.default_rng(seed)
    out = []
    t = T0 + 0.123456789
    for _ in range(n):
        t += float(rng.exponential(2e-4))
        r = rng.random()
        ext = bool(rng.random() < 0.2)
        aid = int(rng.integers(0, 1 << 29 if ext else 1 << 11))
        if r < 0.03:
            out.append(can.Message(timestamp=t, arbitration_id=aid, is_extended_id=ext, is_error_frame=True,
                                   dlc=int(rng.integers(0, 9)), data=bytes(rng.integers(0, 256, 8, np.uint8))))
        elif r < 0.06:
            out.append(can.Message(timestamp=t, arbitration_id=aid, is_extended_id=ext, is_remote_frame=True,
                                   dlc=int(rng.integers(0, 9))))
        else:
            k = int(rng.integers(0, 9))
            out.append(can.Message(timestamp=t, arbitration_id=aid, is_extended_id=ext,
                                   data=bytes(rng.integers(0, 256, k, np.uint8)), channel=int(rng.integers(0, 2))))
    return out


@pytest.fixture(scope="module")
def mixed_blf(tmp_path_factory) -> Path:
    return write_messages(mixed_messages(), tmp_path_factory.mktemp("logs") / "mixed.blf")


# --------------------------------------------------------------------------- BLF reader identity
def test_fast_blf_equals_python_can_on_the_demo_log():
    fast = blf.read_blf(DEMO_LOG)  # raises BlfFallback if it could not read it itself
    assert_identical(LogArrays(fast.t, fast.ids, fast.data, fast.dlc, fast.flags),
                     read_log(DEMO_LOG, reader="python-can"))
    assert fast.objects == fast.header.object_count and fast.complete


def test_fast_blf_equals_python_can_on_mixed_frames(mixed_blf):
    fast = blf.read_blf(mixed_blf)
    slow = read_log(mixed_blf, reader="python-can")
    assert_identical(LogArrays(fast.t, fast.ids, fast.data, fast.dlc, fast.flags), slow)
    assert_identical(read_log(mixed_blf), slow)
    assert (slow.flags & 4).any() and (slow.flags & 2).any() and (slow.flags & 1).any()


def test_reader_flag_and_environment(mixed_blf, monkeypatch):
    monkeypatch.setenv("FSAE_WHEELLOAD_LOG_READER", "python-can")
    assert_identical(read_log(mixed_blf), read_log(mixed_blf, reader="auto"))
    monkeypatch.setenv("FSAE_WHEELLOAD_LOG_READER", "bogus")
    with pytest.raises(ValueError, match="FSAE_WHEELLOAD_LOG_READER"):
        read_log(mixed_blf)


# hand-packed BLF objects: every frame type python-can reads, both header versions, both time units,
# padding, skipped object types, stored and deflated containers, objects spanning containers
def _obj(otype: int, payload: bytes, ts: int, *, hver: int = 1, tflags: int = 2) -> bytes:
    hsize = 32 if hver == 1 else 40
    head = struct.pack("<LHHQ", tflags, 0, 0, ts) if hver == 1 else struct.pack("<LBxHQ8x", tflags, 0, 0, ts)
    body = head + payload
    return struct.pack("<4sHHLL", b"LOBJ", hsize, hver, 16 + len(body), otype) + body + b"\0" * (-len(body) % 4)


def _blf_file(objects: list[bytes], chunk: int, start=(2024, 6, 1, 6, 1, 0, 0, 250), methods=(2, 0)) -> bytes:
    stream = b"".join(objects)
    cont = []
    for k, i in enumerate(range(0, len(stream), chunk)):
        part = stream[i:i + chunk]
        method = methods[k % len(methods)]
        body = zlib.compress(part) if method == 2 else part
        osize = 32 + len(body)
        cont.append(struct.pack("<4sHHLL", b"LOBJ", 16, 1, osize, 10) + struct.pack("<H6xL4x", method, len(part))
                    + body + b"\0" * (osize % 4))
    data = b"".join(cont)
    head = struct.pack("<4sLBBBBBBBBQQLL8H8H", b"LOGG", 144, 5, 0, 0, 0, 2, 6, 8, 1, 144 + len(data),
                       144 + len(stream), len(objects), 0, *start, *start)
    return head + b"\0" * (144 - len(head)) + data


def _exotic_objects(rng: np.random.Generator, n: int = 3000) -> list[bytes]:
    objs = []
    ts = 0
    for i in range(n):
        ts += int(rng.integers(1, 400_000))
        kind = rng.integers(0, 9)
        cid = int(rng.integers(0, 1 << 11)) | (0x80000000 if rng.random() < 0.3 else 0)
        d64 = bytes(rng.integers(0, 256, 64, np.uint8))
        hver = 2 if rng.random() < 0.3 else 1
        tflags, t = (1, ts // 10_000) if rng.random() < 0.2 else (2, ts)
        flags = (0x80 if rng.random() < 0.1 else 0) | (1 if rng.random() < 0.2 else 0)
        dlc = int(rng.integers(0, 16))
        if kind == 0:
            p = struct.pack("<HBBL8s", 1, flags, dlc, cid, d64[:8])
            objs.append(_obj(1, p, t, hver=hver, tflags=tflags))
        elif kind == 1:  # CAN_MESSAGE2: the same head plus frame length / bit count
            p = struct.pack("<HBBL8s", 2, flags, dlc, cid, d64[:8]) + struct.pack("<LBBH", 111, 120, 0, 0)
            objs.append(_obj(86, p, t, hver=hver, tflags=tflags))
        elif kind == 2:
            p = struct.pack("<HHLBBBxLLH2x8s", 1, 0, 0, 0, 0, dlc, 0, cid, 0, d64[:8])
            objs.append(_obj(73, p, t, hver=hver, tflags=tflags))
        elif kind == 3:
            p = struct.pack("<HBBLLBBB5x64s", 1, flags, dlc, cid, 0, 0, int(rng.integers(0, 8)),
                            int(rng.integers(0, 70)), d64)
            objs.append(_obj(100, p, t, hver=hver, tflags=tflags))
        elif kind == 4:  # CAN_FD_MESSAGE_64, sometimes valid bytes > the data field (python-can zero-pads)
            valid = int(rng.integers(0, 65))
            field = valid if rng.random() < 0.7 else int(rng.integers(0, valid + 1))
            fdf = int(rng.choice([0, 0x10, 0x1000, 0x3000]))
            p = struct.pack("<BBBBLLLLLLLHBBL", 1, dlc, valid, 0, cid, 0, fdf, 0, 0, 0, 0, 0, 0, 0, 0) + d64[:field]
            objs.append(_obj(101, p, t, hver=1, tflags=tflags))
        elif kind == 5:  # a global marker / unknown object: skipped
            objs.append(_obj(int(rng.choice([96, 65, 999])), bytes(int(rng.integers(0, 40))), t))
        else:
            p = struct.pack("<HBBL8s", 1, 0, 8, cid & 0x7FF, d64[:8])
            objs.append(_obj(1, p, t))
    objs.append(_obj(1, struct.pack("<HBBL8s", 1, 0, 8, 0x123, d64[:8]), (1 << 53) + 12345))  # Decimal path
    return objs


@pytest.mark.parametrize("chunk", [997, 4096, 128 * 1024])
def test_fast_blf_equals_python_can_on_every_object_type(tmp_path, chunk):
    p = tmp_path / f"exotic_{chunk}.blf"
    p.write_bytes(_blf_file(_exotic_objects(np.random.default_rng(chunk)), chunk))
    fast = blf.read_blf(p)
    slow = read_log(p, reader="python-can")
    assert_identical(LogArrays(fast.t, fast.ids, fast.data, fast.dlc, fast.flags), slow)
    assert (slow.flags & 8).any() and (slow.flags & 4).any() and (slow.flags & 2).any()
    assert fast.objects == 3001 and fast.complete


def test_unknown_header_version_falls_back_to_python_can(tmp_path, caplog):
    objs = _exotic_objects(np.random.default_rng(5), 200)
    objs[50] = objs[50][:6] + struct.pack("<H", 7) + objs[50][8:]  # header version 7
    p = tmp_path / "v7.blf"
    p.write_bytes(_blf_file(objs, 4096))
    with pytest.raises(blf.BlfFallback):
        blf.read_blf(p)
    assert_identical(read_log(p), read_log(p, reader="python-can"))


@pytest.mark.slow
@pytest.mark.skipif(not SIM_DIR.is_dir(), reason="no data/sim")
def test_fast_blf_equals_python_can_on_every_sim_log():
    logs = sorted(SIM_DIR.rglob("*.blf"))
    assert logs
    for p in logs:
        assert_identical(read_log(p), read_log(p, reader="python-can"))


# --------------------------------------------------------------------------- MF4
def test_mf4_asammdf_reader_equals_python_can(tmp_path):
    from fsae_wheelload.canio import mf4

    msgs = mixed_messages(2500, seed=4)
    p = write_messages(msgs, tmp_path / "mixed.mf4")
    fast = mf4.read_mf4(p)
    assert_identical(fast, read_log(p, reader="python-can"))
    assert len(fast.t) == len(msgs)


def test_truncated_mf4_is_a_clear_error_without_traceback(tmp_path):
    p = write_messages(mixed_messages(2000), tmp_path / "full.mf4")
    cut = tmp_path / "cut.mf4"
    cut.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    code = ("import sys; from fsae_wheelload.canio.logs import read_log, LogReadError\n"
            "try:\n    read_log(sys.argv[1], reader=sys.argv[2])\n"
            "except LogReadError as e:\n    print(e)\n")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    for reader in ("auto", "python-can"):
        r = subprocess.run([sys.executable, "-c", code, str(cut), reader], check=False, capture_output=True,
                           text=True, env=env, timeout=120)
        assert "cut.mf4: truncated or damaged MF4" in r.stdout, (r.stdout, r.stderr)
        assert "unsupported" not in r.stdout
        assert "Traceback" not in r.stderr and "Exception ignored" not in r.stderr, r.stderr


# --------------------------------------------------------------------------- incomplete BLF
def test_truncated_blf_warns_with_the_file_and_what_is_missing(mixed_blf, tmp_path, caplog):
    raw = mixed_blf.read_bytes()
    whole = read_log(mixed_blf)
    for frac in (0.5, 0.8):
        cut = tmp_path / f"cut{frac}.blf"
        cut.write_bytes(raw[: int(len(raw) * frac)])
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="fsae_wheelload.canio.logs"):
            fast = read_log(cut)
        msgs = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
        assert len(msgs) == 1 and "\n" not in msgs[0], msgs
        assert f"{cut}: truncated BLF" in msgs[0] and "bytes missing" in msgs[0] and "objects missing" in msgs[0]
        assert 0 < len(fast.t) < len(whole.t)
        # the frames that are there are the log's first frames, as python-can reads them
        slow = read_log(cut, reader="python-can", on_incomplete="ignore")
        assert_identical(fast, slow)
        assert_identical(fast, LogArrays(*(c[: len(fast.t)] for c in whole)))
        with pytest.raises(IncompleteLogError, match=r"cut0\.\d\.blf: truncated BLF"):
            read_log(cut, on_incomplete="error")
        with pytest.raises(IncompleteLogError):
            read_log(cut, reader="python-can", on_incomplete="error")


def test_blf_cut_inside_a_container_header_still_reads_what_is_there(mixed_blf, tmp_path, caplog):
    raw = mixed_blf.read_bytes()
    # the second top-level container starts after the first: cut 8 bytes into its object header
    osize = struct.unpack_from("<L", raw, 144 + 8)[0]
    second = 144 + osize + osize % 4
    cut = tmp_path / "cut_header.blf"
    cut.write_bytes(raw[: second + 8])
    with caplog.at_level(logging.WARNING, logger="fsae_wheelload.canio.logs"):
        fast = read_log(cut)
        slow = read_log(cut, reader="python-can")  # python-can alone raises struct.error here
    assert_identical(fast, slow)
    assert sum("truncated BLF" in r.getMessage() for r in caplog.records) == 2


def test_unfinalised_blf_warns(mixed_blf, tmp_path, caplog):
    raw = bytearray(mixed_blf.read_bytes())
    # what python-can leaves on disk before stop(): the placeholder header (size 144, 0 objects, no times)
    raw[:144] = struct.pack("<4sLBBBBBBBBQQLL8H8H", b"LOGG", 144, 5, 0, 0, 0, 2, 6, 8, 1, 144, 144, 0, 0,
                            *([0] * 16)).ljust(144, b"\0")
    p = tmp_path / "open.blf"
    p.write_bytes(bytes(raw))
    with caplog.at_level(logging.WARNING, logger="fsae_wheelload.canio.logs"):
        arr = read_log(p)
    assert any(f"{p}: unfinalised BLF" in r.getMessage() for r in caplog.records)
    assert len(arr.t) == len(read_log(mixed_blf).t)
    with pytest.raises(IncompleteLogError, match="unfinalised"):
        read_log(p, on_incomplete="error")


def test_complete_blf_does_not_warn(mixed_blf, caplog):
    with caplog.at_level(logging.WARNING, logger="fsae_wheelload.canio.logs"):
        read_log(mixed_blf)
        read_log(mixed_blf, reader="python-can")
    assert not caplog.records


def test_damaged_blf_errors_name_the_file(tmp_path):
    garbage = tmp_path / "garbage.blf"
    garbage.write_bytes(b"\x01" * 300)
    with pytest.raises(LogReadError, match=r"garbage\.blf"):
        read_log(garbage)


# --------------------------------------------------------------------------- writers
def test_numpy_blf_writer_equals_python_can_writer(tmp_path):
    rng = np.random.default_rng(2)
    n = 9000  # > 3 containers of 128 KiB
    t = T0 + np.cumsum(rng.exponential(3e-4, n))
    ids = rng.integers(0, 0x800, n)
    data = rng.integers(0, 256, (n, 8), np.uint8)
    fast = blf.write_blf(tmp_path / "fast.blf", t, ids, data, channel=1)
    slow = write_messages((can.Message(timestamp=float(t[i]), arbitration_id=int(ids[i]), is_extended_id=False,
                                       data=bytes(data[i])) for i in range(n)), tmp_path / "slow.blf")
    assert fast.read_bytes() == slow.read_bytes()
    # and through write_frames (channel 0 -> BLF channel 1), in every format it writes, reading back the same
    for suffix in (".blf", ".asc", ".log"):
        p = write_frames(tmp_path / f"frames{suffix}", t, ids, data)
        back = read_log(p)
        assert np.array_equal(back.ids, ids) and np.array_equal(back.data, data)
        assert np.allclose(back.t - back.t[0], t - t[0], rtol=0, atol=2e-6)  # .asc / .log: 1 us, relative
    assert (tmp_path / "frames.blf").read_bytes() == fast.read_bytes()


def test_numpy_blf_writer_ext_remote_short_dlc(tmp_path):
    rng = np.random.default_rng(3)
    n = 3000
    t = T0 + np.cumsum(rng.exponential(1e-3, n))
    ext = rng.random(n) < 0.4
    rtr = rng.random(n) < 0.1
    dlc = rng.integers(0, 9, n)
    ids = np.where(ext, rng.integers(0, 1 << 29, n), rng.integers(0, 1 << 11, n))
    data = rng.integers(0, 256, (n, 8), np.uint8)
    data[np.arange(8)[None, :] >= dlc[:, None]] = 0
    data[rtr] = 0
    fast = blf.write_blf(tmp_path / "fast.blf", t, ids, data, dlc, extended=ext, remote=rtr)
    msgs = [can.Message(timestamp=float(t[i]), arbitration_id=int(ids[i]), is_extended_id=bool(ext[i]),
                        is_remote_frame=bool(rtr[i]), dlc=int(dlc[i]), data=bytes(data[i, : dlc[i]]))
            for i in range(n)]
    slow = write_messages(msgs, tmp_path / "slow.blf")
    assert fast.read_bytes() == slow.read_bytes()
    assert_identical(read_log(fast), read_log(slow, reader="python-can"))


def test_replay_of_a_truncated_blf_warns_and_stops_early(rt_log, rt_estimator, tmp_path, caplog):
    from fsae_wheelload.replay import replay_logs

    cut = tmp_path / "half.blf"
    raw = rt_log.read_bytes()
    cut.write_bytes(raw[: len(raw) // 2])
    whole = replay_logs([rt_log], rt_estimator)
    with caplog.at_level(logging.WARNING, logger="fsae_wheelload.canio.logs"):
        half = replay_logs([cut], rt_estimator)
    assert any(f"{cut}: truncated BLF" in r.getMessage() for r in caplog.records)
    assert 0 < half.n < whole.n
    np.testing.assert_array_equal(half.estimate.fz[: half.n - 5], whole.estimate.fz[: half.n - 5])


def test_corrupt_container_is_python_cans_error(mixed_blf, tmp_path):
    raw = bytearray(mixed_blf.read_bytes())
    osize = struct.unpack_from("<L", raw, 144 + 8)[0]
    second = 144 + osize + osize % 4
    raw[second + 32 + 10: second + 32 + 60] = b"\xff" * 50  # inside the 2nd container's deflate stream
    p = tmp_path / "corrupt.blf"
    p.write_bytes(bytes(raw))
    for reader in ("auto", "python-can"):
        with pytest.raises(LogReadError, match=r"corrupt\.blf: corrupt or unreadable CAN log \(after \d+ frames\)"):
            read_log(p, reader=reader)


def test_padding_after_the_last_object_is_not_a_cut(tmp_path, caplog):
    objs = _exotic_objects(np.random.default_rng(9), 100)
    objs.append(_obj(96, b"marker", 10**9))  # 6 payload bytes: 2 bytes of padding end the stream
    p = tmp_path / "padded.blf"
    p.write_bytes(_blf_file(objs, 4096))
    r = blf.read_blf(p)
    assert r.complete and r.objects == len(objs)
    with caplog.at_level(logging.WARNING, logger="fsae_wheelload.canio.logs"):
        assert_identical(read_log(p), read_log(p, reader="python-can"))
    assert not caplog.records
