"""Codec: every DBC frame round-trips; bad input raises FrameError naming the frame/signal or id."""

from __future__ import annotations

import math
import random
import struct
from pathlib import Path

import can
import cantools
import pytest

from hil.bus.codec import CRC_SIGNAL, DEFAULT_DBC, Codec, FrameError, crc_ok


@pytest.fixture(scope="module")
def codec() -> Codec:
    return Codec()


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def _values(codec: Codec, name: str, rng: random.Random, pick: str) -> dict[str, float | int]:
    """In-range values: 'lo', 'hi' or 'random' for every signal (floats already at float32 precision)."""
    frame = codec._frame(name)
    out: dict[str, float | int] = {}
    for key, lo, hi, is_int in frame.fields:
        if key == CRC_SIGNAL:
            continue  # computed by the codec
        if pick == "random":
            out[key] = rng.randint(int(lo), int(hi)) if is_int else _f32(rng.uniform(lo, hi))
        else:
            v = lo if pick == "lo" else hi
            out[key] = int(v) if is_int else v
    return out


def test_default_dbc_path() -> None:
    assert isinstance(DEFAULT_DBC, Path) and DEFAULT_DBC.is_file()


def test_lookups(codec: Codec) -> None:
    assert len(codec.names()) == 54
    assert codec.frame_id("SETPOINT_J2") == 0x042 and codec.name_of(0x042) == "SETPOINT_J2"
    assert codec.bus_of("SYNC") == "ctrl" and codec.bus_of("ENCODER_J1") == "wiring"
    assert set(codec.names("wiring")) >= {"DAC_J6", "STATS_PLANT", "HEARTBEAT_PLANT", "EMCY_PLANT"}
    assert codec.info("SETPOINT_J1").signals == ("cycle", "q_d", "qd_d", "qdd_d", "crc")


@pytest.mark.parametrize("pick", ["lo", "hi", "random"])
def test_every_frame_round_trips(codec: Codec, pick: str) -> None:
    rng = random.Random(7)
    for name in codec.names():
        info = codec.info(name)
        values = _values(codec, name, rng, pick)
        msg = codec.encode(name, values)
        assert (msg.arbitration_id, len(msg.data), msg.is_fd, msg.bitrate_switch, msg.is_extended_id) == (
            info.frame_id,
            info.length,
            info.is_fd,
            info.is_fd,
            False,
        )
        got_name, got = codec.decode(msg)
        crc = codec._frame(name).crc
        if crc is not None:  # the E2E checksum, filled in on encode
            stored = int.from_bytes(msg.data[crc[0]:crc[0] + 2], "little")
            assert crc_ok(msg.data, crc) and got.pop(CRC_SIGNAL) == stored
        assert got_name == name and got == values
        for key, v in got.items():
            assert type(v) is type(values[key]), (name, key)


def test_fast_path_matches_cantools(codec: Codec) -> None:
    db = cantools.database.load_file(str(DEFAULT_DBC))
    rng = random.Random(3)
    for name in codec.names():
        assert codec._frame(name).packer is not None, f"{name} fell back to cantools"
        values = _values(codec, name, rng, "random")
        data = bytes(codec.encode(name, values).data)
        if codec._frame(name).crc is not None:
            values[CRC_SIGNAL] = codec.decode(codec.encode(name, values))[1][CRC_SIGNAL]
        ref = db.get_message_by_name(name).encode(values, strict=True)
        assert data == ref, name


def test_fd_flags_follow_dbc(codec: Codec) -> None:
    sync = codec.encode("SYNC", {"cycle": 1})
    dac = codec.encode("DAC_J1", {"cycle": 1, "code": -5})
    assert (sync.is_fd, sync.bitrate_switch) == (True, True)
    assert (dac.is_fd, dac.bitrate_switch) == (False, False)


@pytest.mark.parametrize(
    ("signals", "needle"),
    [
        ({"cycle": 1, "q_d": 0.0, "qd_d": 0.0}, "qdd_d"),  # missing
        ({"cycle": 1, "q_d": 0.0, "qd_d": 0.0, "qdd_d": 0.0, "bogus": 1}, "bogus"),  # extra
        ({"cycle": 1, "q_d": 7.5, "qd_d": 0.0, "qdd_d": 0.0}, "SETPOINT_J1.q_d"),  # above range
        ({"cycle": 1, "q_d": 0.0, "qd_d": -50.1, "qdd_d": 0.0}, "SETPOINT_J1.qd_d"),  # below range
        ({"cycle": 1, "q_d": math.nan, "qd_d": 0.0, "qdd_d": 0.0}, "SETPOINT_J1.q_d"),  # NaN
        ({"cycle": 65536, "q_d": 0.0, "qd_d": 0.0, "qdd_d": 0.0}, "SETPOINT_J1.cycle"),  # u16 overflow
        ({"cycle": 1.5, "q_d": 0.0, "qd_d": 0.0, "qdd_d": 0.0}, "SETPOINT_J1.cycle"),  # not an integer
        ({"cycle": 1, "q_d": "x", "qd_d": 0.0, "qdd_d": 0.0}, "SETPOINT_J1.q_d"),  # not a number
    ],
)
def test_encode_errors_name_the_signal(codec: Codec, signals: dict, needle: str) -> None:
    with pytest.raises(FrameError, match=needle.replace(".", r"\.")):
        codec.encode("SETPOINT_J1", signals)


def test_encode_accepts_integral_floats_and_numpy_like(codec: Codec) -> None:
    msg = codec.encode("DAC_J2", {"cycle": 3.0, "code": True})
    assert codec.decode(msg) == ("DAC_J2", {"cycle": 3, "code": 1})


def test_enum_range_comes_from_value_table(codec: Codec) -> None:
    with pytest.raises(FrameError, match=r"RUN_CONTROL\.command"):
        codec.encode("RUN_CONTROL", {"command": 5, "state": 0, "n_cycles": 0, "seed": 0})


def test_unknown_frame_name(codec: Codec) -> None:
    with pytest.raises(FrameError, match="NOPE"):
        codec.encode("NOPE", {})


def _raw(frame_id: int, data: bytes, extended: bool = False) -> can.Message:
    return can.Message(arbitration_id=frame_id, data=data, is_extended_id=extended, is_fd=len(data) > 8)


def _sealed(frame_id: int, data: bytes, length: int = 16) -> can.Message:
    """A payload with a valid E2E checksum after it (and the padding), as a sender's software makes it."""
    from binascii import crc_hqx

    crc = crc_hqx(data, crc_hqx(frame_id.to_bytes(2, "little"), 0xFFFF))
    return _raw(frame_id, (data + crc.to_bytes(2, "little")).ljust(length, b"\0"))


@pytest.mark.parametrize(
    ("msg", "needle"),
    [
        (_raw(0x7FF, b"\0" * 8), "0x7FF"),  # unknown id
        (_raw(0x020, b"\0" * 8, extended=True), "0x020"),  # known id, but extended
        (_raw(0x020, b"\0" * 3), r"0x020 \(SYNC\): 3 bytes"),  # wrong length
        (_sealed(0x041, struct.pack("<Hfff", 1, 100.0, 0, 0)), r"0x041 \(SETPOINT_J1\): q_d"),  # out of range
        (_sealed(0x101, struct.pack("<HHff", 1, 2, math.nan, 0)), r"0x101 \(JOINT_STATE_J1\): qd_est"),  # NaN
        (_raw(0x101, struct.pack("<HHffHxx", 1, 2, 0, 0, 0)), r"0x101 \(JOINT_STATE_J1\): CRC mismatch"),
        (_raw(0x70B, bytes([9, 0])), r"0x70B \(HEARTBEAT_JOINT_1\): state"),  # not in the value table
    ],
)
def test_decode_errors_name_the_id(codec: Codec, msg: can.Message, needle: str) -> None:
    with pytest.raises(FrameError, match=needle):
        codec.decode(msg)


FALLBACK_DBC = """VERSION ""

NS_ :

BS_:

BU_: A

BO_ 1 SCALED: 2 A
 SG_ half : 3|10@1- (0.5,1) [-100|100] "" Vector__XXX

BA_DEF_ BO_  "Bus" STRING ;
BA_DEF_DEF_  "Bus" "ctrl";
"""


def test_unaligned_scaled_layout_uses_cantools(tmp_path: Path) -> None:
    path = tmp_path / "scaled.dbc"
    path.write_text(FALLBACK_DBC)
    codec = Codec(path)
    assert codec._frame("SCALED").packer is None
    msg = codec.encode("SCALED", {"half": 12.5})
    assert (msg.is_fd, codec.bus_of("SCALED")) == (False, "ctrl")
    assert codec.decode(msg) == ("SCALED", {"half": 12.5})
    with pytest.raises(FrameError, match=r"SCALED\.half"):
        codec.encode("SCALED", {"half": 101})
