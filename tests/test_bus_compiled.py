"""The compiled pack/decode functions (hil.bus.compiled) against the codec's generic path, frame by frame:
the same bytes, the same frames, and where the generic path refuses a value, the same FrameError."""

from __future__ import annotations

import math
import random

import pytest

from hil.bus.codec import Codec, FrameError, default_codec

CODEC = default_codec()
NAMES = CODEC.names()


def _outcome(fn, *args):
    try:
        return ("ok", fn(*args))
    except FrameError as exc:
        return ("error", str(exc))


def _values(rng: random.Random, codec: Codec, name: str) -> list:
    """One value per signal: mostly valid, some at the edges, some off the range, some of other types."""
    frame = codec._by_name[name]
    out = []
    for _, lo, hi, is_int in frame.fields:
        lo_f = -1e6 if math.isinf(lo) else lo
        hi_f = 1e6 if math.isinf(hi) else hi
        r = rng.random()
        if is_int:
            v = rng.randint(int(lo_f), int(hi_f))
            if r < 0.15:
                v = float(v)  # an integral float (a DAC code from numpy)
            elif r < 0.2:
                v = v + 0.5  # not an integer
            elif r < 0.25:
                v = int(hi_f) + 1  # off the range or the wire type
            elif r < 0.3:
                v = True
        else:
            v = rng.uniform(lo_f, hi_f)
            if r < 0.05:
                v = math.nan
            elif r < 0.1:
                v = hi_f * 2 + 1
            elif r < 0.15:
                v = int(v)
        out.append(v)
    return out


@pytest.mark.parametrize("name", NAMES)
def test_pack_equals_the_generic_path(name: str) -> None:
    rng = random.Random(name)
    cls = CODEC.frame(name)
    fast = CODEC.packer(cls)
    for _ in range(300):
        f = cls(*_values(rng, CODEC, name))
        assert _outcome(fast, f) == _outcome(CODEC._pack_generic, f), f


@pytest.mark.parametrize("name", NAMES)
def test_decode_equals_unpack(name: str) -> None:
    rng = random.Random(name + "/rx")
    info = CODEC.info(name)
    dec = CODEC.fast_decoder(info.frame_id)
    cls = CODEC.frame(name)
    payloads = []
    for _ in range(200):
        try:
            payloads.append(CODEC._pack_generic(cls(*_values(rng, CODEC, name))))
        except FrameError:
            pass
    payloads += [rng.randbytes(info.length) for _ in range(200)]  # checksum and ranges mostly wrong
    payloads += [rng.randbytes(info.length + 1), b""]
    for data in payloads:
        got = dec(data)
        want = _outcome(CODEC.unpack, info.frame_id, data)
        if got is None:
            # The generic path decides: a frame the compiled one does not take (cantools), or the error.
            assert want[0] == "error" or CODEC._by_name[name].packer is None, (data, want)
        else:
            assert want == ("ok", got) and type(got) is cls
            assert all(a == b or (a != a and b != b) for a, b in zip(got, want[1], strict=True))


def test_the_checksum_is_computed_whatever_the_frame_holds() -> None:
    cls = CODEC.frame("JOINT_STATE_J1")
    assert CODEC.pack(cls(7, 1234, 0.5, 0.25, 0)) == CODEC.pack(cls(7, 1234, 0.5, 0.25, 999))
    data = CODEC.pack(cls(7, 1234, 0.5, 0.25))
    assert CODEC.fast_decoder(cls.ID)(data).crc == int.from_bytes(data[12:14], "little")
    bad = data[:12] + bytes([data[12] ^ 1]) + data[13:]
    assert CODEC.fast_decoder(cls.ID)(bad) is None
    with pytest.raises(FrameError, match="CRC mismatch"):
        CODEC.unpack(cls.ID, bad)
