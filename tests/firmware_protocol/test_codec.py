"""Golden tests of the codec: byte strings written by hand from docs/protocol.md."""

from __future__ import annotations

import contextlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol import codec
from firmware_protocol.codec import (
    Acceleration,
    Accelerometer,
    Ack,
    Calibration,
    CommandNotFound,
    FirmwareInfo,
    LineFramer,
    Proximity,
    Selector,
    Speeds,
    StepCounters,
    Version,
)
from firmware_protocol.errors import ProtocolError

# ---------------------------------------------------------------- ASCII encoders (§2, §5.1)


@pytest.mark.parametrize(
    ("encoded", "golden"),
    [
        (codec.encode_set_speed(500, -500), b"D,500,-500\r"),
        (codec.encode_set_speed(0, 0), b"D,0,0\r"),
        (codec.encode_get_speed(), b"E\r"),
        (codec.encode_set_steps(0, 0), b"P,0,0\r"),
        (codec.encode_set_steps(-32768, 32767), b"P,-32768,32767\r"),
        (codec.encode_get_steps(), b"Q\r"),
        (codec.encode_stop(), b"S\r"),
        (codec.encode_reset(), b"R\r"),
        (codec.encode_version(), b"V\r"),
        (codec.encode_get_proximity(), b"N\r"),
        (codec.encode_get_accelerometer(), b"A\r"),
        (codec.encode_get_selector(), b"C\r"),
        (codec.encode_led(8, 1), b"L,8,1\r"),
        (codec.encode_led(3, 2), b"L,3,2\r"),
        (codec.encode_body_led(0), b"B,0\r"),
        (codec.encode_front_led(1), b"F,1\r"),
        (codec.encode_sound(2), b"T,2\r"),
        (codec.encode_calibrate(), b"K\r"),
        (codec.encode_ascii("D", 1000, 1000), b"D,1000,1000\r"),
    ],
)
def test_ascii_encoding_golden(encoded: bytes, golden: bytes) -> None:
    assert encoded == golden


@pytest.mark.parametrize("letter", sorted("DEPQSRVNACLBFTK"))
def test_ascii_has_exactly_one_cr_terminator_and_no_lf(letter: str) -> None:
    encoded = codec.encode_ascii(letter, 1, 2) if letter in "DPL" else codec.encode_ascii(letter)
    assert encoded.endswith(b"\r")
    assert encoded.count(b"\r") == 1
    assert b"\n" not in encoded
    assert encoded[:1] == letter.encode()


@pytest.mark.parametrize("bad", [("X",), ("d",), ("D", 1.5), ("D", "1"), ("D", True)])
def test_ascii_encoder_rejects_bad_arguments(bad: tuple[object, ...]) -> None:
    with pytest.raises(ValueError):
        codec.encode_ascii(*bad)  # type: ignore[arg-type]


# ---------------------------------------------------------------- binary encoders (§3)


def test_binary_encoding_golden() -> None:
    # −'D' = 0xBC, then left 500 = 0x01F4 LE, right −500 = 0xFE0C LE, then 0x00
    assert codec.encode_binary_set_speed(500, -500) == b"\xbc\xf4\x01\x0c\xfe\x00"
    # −'P' = 0xB0, counters 0, 0 (payload zeros are fine: read with blocking reads)
    assert codec.encode_binary_set_steps(0, 0) == b"\xb0\x00\x00\x00\x00\x00"
    assert codec.encode_binary_set_steps(-1, 256) == b"\xb0\xff\xff\x00\x01\x00"
    assert codec.encode_binary_query("Q") == b"\xaf\x00"  # −'Q' = 0xAF
    assert codec.encode_binary_query("E") == b"\xbb\x00"  # −'E' = 0xBB
    assert codec.encode_binary_query("N") == b"\xb2\x00"  # −'N' = 0xB2 (§1.2 example)
    assert codec.encode_binary_query("A") == b"\xbf\x00"  # −'A' = 0xBF
    assert codec.encode_binary_query("a") == b"\x9f\x00"  # −'a' = 0x9F
    # WIKI: [−'A'][−'N'][0] gets both in one block
    assert codec.encode_binary_query("A", "N") == b"\xbf\xb2\x00"
    assert codec.binary_reply_size("A", "N") == 12 + 16
    assert codec.binary_reply_size("D", "Q") == 4


def test_binary_encoder_rejects_out_of_range_speeds() -> None:
    with pytest.raises(ValueError):
        codec.encode_binary_set_speed(40000, 0)
    with pytest.raises(ValueError):
        codec.binary_command("Z")
    with pytest.raises(ValueError):
        codec.binary_command("D", b"\x00")


# ---------------------------------------------------------------- framing (§1.2, §1.3)


def test_framer_splits_crlf_lines_across_chunks() -> None:
    framer = LineFramer()
    assert framer.feed(b"q,10") == []
    assert framer.feed(b"34,1029\r") == [b"q,1034,1029"]
    assert framer.feed(b"\nd\r\n") == [b"d"]  # the \n after a chunk-final \r is swallowed
    assert framer.pending == b""


def test_framer_tolerates_bare_lf_and_drops_empty_lines() -> None:
    framer = LineFramer()
    assert framer.feed(b"\nd\n\r\n\r\ns\n") == [b"d", b"s"]


def test_framer_banner_and_elib_reset_answer() -> None:
    # ELIB recorded the R answer as "r\r" directly followed by the banner (§1.3).
    data = (
        b"r\r\x0c\x07WELCOME to the SerCom protocol on e-Puck\r\n"
        b'the EPFL education robot type "H" for help\r\n'
    )
    lines = LineFramer().feed(data)
    assert lines == [
        b"r",
        b"\x0c\x07WELCOME to the SerCom protocol on e-Puck",
        b'the EPFL education robot type "H" for help',
    ]
    assert [codec.is_banner_line(x) for x in lines] == [False, True, True]


def test_framer_passes_garbage_as_lines_and_bounds_length() -> None:
    framer = LineFramer(max_line=8)
    lines = framer.feed(b"\xff\xfe\x00garbage-without-end")
    assert lines and all(len(x) <= 8 for x in lines)
    assert b"".join(lines) + framer.pending == b"\xff\xfe\x00garbage-without-end"
    pending = framer.pending
    assert framer.clear() == pending
    assert framer.pending == b""


# ---------------------------------------------------------------- ASCII replies (§2)


@pytest.mark.parametrize(
    ("command", "raw", "expected"),
    [
        ("D", b"d\r\n", Ack("d")),
        ("P", b"p\r\n", Ack("p")),
        ("S", b"s\r\n", Ack("s")),
        ("L", b"l\r\n", Ack("l")),
        ("B", b"b\r\n", Ack("b")),
        ("F", b"f\r\n", Ack("f")),
        ("T", b"t\r\n", Ack("t")),
        ("R", b"r\r\n", Ack("r")),
        ("E", b"e,500,-500\r\n", Speeds(500, -500)),
        ("E", b"e,-19565,-1297\r\n", Speeds(-19565, -1297)),  # ELIB BTcom garbage sample
        ("Q", b"q,1034,1029\r\n", StepCounters(1034, 1029)),
        ("Q", b"q,-32768,32767\r\n", StepCounters(-32768, 32767)),
        (
            "N",
            b"n,313,113,391,178,127,198,108,666\r\n",
            Proximity((313, 113, 391, 178, 127, 198, 108, 666)),
        ),
        ("A", b"a,1892,2206,2800\r\n", Accelerometer(1892, 2206, 2800)),
        ("C", b"c,0\r\n", Selector(0)),
        ("C", b"c,15\r\n", Selector(15)),
        ("Q", b"z,Command not found\r\n", CommandNotFound()),
        ("D", b"z,Command not found\r\n", CommandNotFound()),
    ],
)
def test_parse_reply_golden(command: str, raw: bytes, expected: object) -> None:
    assert codec.parse_reply(command, raw, dialect="epuck1") == expected
    # same reply given as lines (as the framer hands them over)
    assert codec.parse_reply(command, [raw.rstrip(b"\r\n")], dialect="epuck1") == expected


def test_parse_calibration_two_lines() -> None:
    raw = (
        b"k, Starting calibration - Remove any object in sensors range\r\n"
        b"k, Calibration finished\r\n"
    )
    reply = codec.parse_reply("K", raw)
    assert isinstance(reply, Calibration)
    assert reply.lines[1] == "k, Calibration finished"
    with pytest.raises(ProtocolError):
        codec.parse_reply("K", b"k, Starting calibration - Remove any object in sensors range\r\n")


def test_counter_ranges_per_dialect() -> None:
    # e-puck1 counters are int16; e-puck2 ASCII counters are 32-bit (§2 Q)
    with pytest.raises(ProtocolError):
        codec.parse_reply("Q", b"q,32768,0\r\n", dialect="epuck1")
    assert codec.parse_reply("Q", b"q,32768,-40000\r\n", dialect="epuck2") == StepCounters(
        32768, -40000
    )
    assert codec.parse_reply("Q", b"q,2147483647,-2147483648\r\n", dialect="epuck2") == (
        StepCounters(2147483647, -2147483648)
    )
    with pytest.raises(ProtocolError):
        codec.parse_reply("Q", b"q,2147483648,0\r\n", dialect="epuck2")
    with pytest.raises(ProtocolError):
        codec.parse_reply("E", b"e,-32769,0\r\n", dialect="epuck1")


@pytest.mark.parametrize(
    ("command", "raw"),
    [
        ("Q", b"q,1034\r\n"),  # truncated
        ("Q", b"q,1034,\r\n"),
        ("Q", b"q,10a4,1029\r\n"),  # garbled digit
        ("Q", b"q,1034,1029,7\r\n"),  # extra field
        ("Q", b"q, 1034,1029\r\n"),  # int() would accept the space; the firmware never sends it
        ("Q", b"q,1_034,1029\r\n"),  # int() would accept the underscore
        ("Q", b"q,\xd9\xa1,2\r\n"),  # non-ASCII (Arabic-Indic digit one in UTF-8)
        ("Q", b"d\r\n"),  # wrong letter
        ("Q", b"e,1,2\r\n"),  # wrong letter, well formed
        ("Q", b""),  # nothing
        ("D", b"q,1,2\r\n"),
        ("D", b"d,\r\n"),
        ("D", b"D\r\n"),  # upper case is the request, not the reply
        ("N", b"n,1,2,3,4,5,6,7\r\n"),  # seven values
        ("N", b"n,1,2,3,4,5,6,7,-8\r\n"),  # negative prox
        ("C", b"c,16\r\n"),  # selector is 0..15
        ("A", b"a,1,2\r\n"),
        ("Q", b"q,1034,1029\r\nq,1,2\r\n"),  # two lines for a one-line reply
        ("Q", b"q," + b"9" * 5000 + b",1\r\n"),  # would trip int()'s digit limit
        ("V", b"v,Version 9.9 Never\r\n"),
        ("V", b"HW version: FFF7\r\n"),
    ],
)
def test_parse_reply_rejects_malformed(command: str, raw: bytes) -> None:
    with pytest.raises(ProtocolError) as info:
        codec.parse_reply(command, raw, dialect="epuck1")
    assert isinstance(info.value.data, bytes)
    if raw:
        assert info.value.data  # carries the offending bytes


# ---------------------------------------------------------------- V and dialects (§2.1)


@pytest.mark.parametrize(
    ("lines", "dialect", "firmware", "hw", "reply_lines"),
    [
        ([b"v,Version 1.1.3 September 2006"], "epuck1", "btcom", None, 1),
        ([b"v,Version 2.0.0 January 2008"], "epuck1", "btcom", None, 1),
        (
            [b"v,Version 1.2.2 August 2008 GCtronic", b"HW version: 13"],
            "epuck1",
            "asercom",
            "13",
            2,
        ),
        (
            [b"v,Version 1.5.3 November 2016 (Webots)", b"HW version: 8A"],
            "epuck1",
            "webots",
            "8A",
            2,
        ),
        (
            [b"v,Version 2.0 January 2018 GCtronic", b"HW version: FFF7"],
            "epuck2",
            "asercom",
            "FFF7",
            2,
        ),
        # first line alone: the caller learns a second line is to come
        ([b"v,Version 2.0 January 2018 GCtronic"], "epuck2", "asercom", None, 2),
        ([b"v,Version 1.2.2 August 2008 GCtronic"], "epuck1", "asercom", None, 2),
    ],
)
def test_detect_dialect(
    lines: list[bytes], dialect: str, firmware: str, hw: str | None, reply_lines: int
) -> None:
    info = codec.detect_dialect(lines)
    assert isinstance(info, FirmwareInfo)
    assert (info.dialect, info.firmware, info.hw_version, info.reply_lines) == (
        dialect,
        firmware,
        hw,
        reply_lines,
    )
    assert info.version_text.startswith("Version ")
    assert info.spec.name == dialect


def test_btcom_2_is_not_mistaken_for_asercom_2() -> None:
    # WBR accepts anything starting "Version 2." – that would take BTcom 2.0.0 for an e-puck2.
    info = codec.detect_dialect([b"v,Version 2.0.0 January 2008"])
    assert info.dialect == "epuck1"
    assert info.spec.speed_limit == 1000


def test_version_reply_via_parse_reply() -> None:
    raw = b"v,Version 2.0 January 2018 GCtronic\r\nHW version: FFF7\r\n"
    reply = codec.parse_reply("V", raw)
    assert isinstance(reply, Version)
    assert reply.info.dialect == "epuck2"
    assert reply.lines == ("v,Version 2.0 January 2018 GCtronic", "HW version: FFF7")


@pytest.mark.parametrize(
    "lines",
    [
        [],
        [b"Version 1.2.2 August 2008 GCtronic"],  # missing "v,"
        [b"v,Version 1.2.2 August 2008 GCtronic", b"HW revision: 13"],
        [b"v,Version 2.0.0 January 2008", b"HW version: 13"],  # BTcom has one line
        [b"v,Version 1.2.2 August 2008 GCtronic", b"HW version: FFF7", b"x"],
        [b"\xff\xfe"],
        [b"v,Version 7.0 2030"],
        # one printable byte corrupted in the vendor: not taken for BTcom (an e-puck1)
        [b"v,Version 2.0 January 2018 GCtrOnic"],
        [b"v,Version 1.2.2 August 2008 GCt\x72onix"],
        [b"v,Version 1.5.3 November 2016 (Webotz)"],
    ],
)
def test_detect_dialect_rejects(lines: list[bytes]) -> None:
    with pytest.raises(ProtocolError):
        codec.detect_dialect(lines)


def test_expected_reply_lines() -> None:
    btcom = codec.detect_dialect([b"v,Version 2.0.0 January 2008"])
    assert codec.expected_reply_lines("K") == 2
    assert codec.expected_reply_lines("V", btcom) == 1
    assert codec.expected_reply_lines("Q") == 1


# ---------------------------------------------------------------- binary replies (§3.2)


def test_binary_decoders_golden() -> None:
    # −Q: two int16 LE; 1034 = 0x040A, −2 = 0xFFFE
    assert codec.decode_binary_steps(b"\x0a\x04\xfe\xff") == StepCounters(1034, -2)
    assert codec.decode_binary_steps(b"\x00\x80\xff\x7f") == StepCounters(-32768, 32767)
    # −E: 500 = 0x01F4, −500 = 0xFE0C
    assert codec.decode_binary_speeds(b"\xf4\x01\x0c\xfe") == Speeds(500, -500)
    # −N: eight uint16 LE (prox is non-negative: 0xFFFF is 65535, not −1)
    raw_n = b"\x39\x01\x71\x00\x87\x01\xb2\x00\x7f\x00\xc6\x00\x6c\x00\xff\xff"
    assert codec.decode_binary_proximity(raw_n) == Proximity(
        (313, 113, 391, 178, 127, 198, 108, 65535)
    )
    # −a: three int16 LE; 1892 = 0x0764, 2206 = 0x089E, −800 = 0xFCE0
    assert codec.decode_binary_accelerometer(b"\x64\x07\x9e\x08\xe0\xfc") == Accelerometer(
        1892, 2206, -800
    )
    # −A: three float32 LE: 1.0 = 00 00 80 3F, 90.0 = 00 00 B4 42, −0.5 = 00 00 00 BF
    assert codec.decode_binary_acceleration(
        b"\x00\x00\x80\x3f\x00\x00\xb4\x42\x00\x00\x00\xbf"
    ) == Acceleration(1.0, 90.0, -0.5)


def test_binary_block_split() -> None:
    block = b"\x00\x00\x80\x3f\x00\x00\xb4\x42\x00\x00\x00\xbf" + b"\x01\x00" * 8
    replies = codec.decode_binary_block(["D", "A", "N"], block)
    assert replies == [Acceleration(1.0, 90.0, -0.5), Proximity((1,) * 8)]
    with pytest.raises(ProtocolError):
        codec.decode_binary_block(["A", "N"], block[:-1])


@pytest.mark.parametrize(
    ("decoder", "data"),
    [
        (codec.decode_binary_steps, b"\x0a\x04\xfe"),
        (codec.decode_binary_steps, b"\x0a\x04\xfe\xff\x00"),
        (codec.decode_binary_speeds, b""),
        (codec.decode_binary_proximity, b"\x00" * 15),
        (codec.decode_binary_accelerometer, b"\x00" * 7),
        (codec.decode_binary_acceleration, b"\x00" * 11),
        (codec.decode_binary_acceleration, b"\x00\x00\xc0\x7f" + b"\x00" * 8),  # NaN
    ],
)
def test_binary_decoders_reject(decoder: object, data: bytes) -> None:
    with pytest.raises(ProtocolError) as info:
        decoder(data)  # type: ignore[operator]
    assert info.value.data == data


# ---------------------------------------------------------------- properties


_REPLY_TYPES = (
    Ack,
    Speeds,
    StepCounters,
    Proximity,
    Accelerometer,
    Selector,
    Calibration,
    CommandNotFound,
    Version,
)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=40), max_size=8))
def test_framer_and_parsers_only_give_replies_or_protocol_error(chunks: list[bytes]) -> None:
    framer = LineFramer(max_line=64)
    lines: list[bytes] = []
    for chunk in chunks:
        for line in framer.feed(chunk):
            assert b"\r" not in line and b"\n" not in line and line
            lines.append(line)
    for command in sorted(codec.ASCII_COMMANDS):
        for dialect in (None, "epuck1", "epuck2"):
            for candidate in ([line] for line in lines):
                try:
                    reply = codec.parse_reply(command, candidate, dialect=dialect)
                except ProtocolError as err:
                    assert isinstance(err.data, bytes)
                else:
                    assert isinstance(reply, _REPLY_TYPES)
        with contextlib.suppress(ProtocolError):
            codec.parse_reply(command, b"".join(chunks))
    with contextlib.suppress(ProtocolError):
        codec.detect_dialect(lines[:2])


@settings(max_examples=200, deadline=None)
@given(
    st.sampled_from(sorted(codec.ASCII_COMMANDS)),
    st.lists(st.integers(min_value=-(2**31), max_value=2**31 - 1), max_size=3),
    st.binary(max_size=6),
)
def test_valid_replies_with_random_suffix_parse_or_fail_cleanly(
    command: str, values: list[int], suffix: bytes
) -> None:
    text = command.lower().encode() + b"".join(b"," + str(v).encode() for v in values)
    with contextlib.suppress(ProtocolError):
        codec.parse_reply(command, text + suffix + b"\r\n", dialect="epuck2")


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=32))
def test_binary_decoders_only_give_replies_or_protocol_error(data: bytes) -> None:
    for decoder in (
        codec.decode_binary_steps,
        codec.decode_binary_speeds,
        codec.decode_binary_proximity,
        codec.decode_binary_accelerometer,
        codec.decode_binary_acceleration,
    ):
        try:
            reply = decoder(data)
        except ProtocolError as err:
            assert err.data == data
        else:
            assert len(data) in (4, 6, 12, 16)
            assert reply is not None
    with contextlib.suppress(ProtocolError):
        codec.decode_binary_block(["Q", "N"], data)


@settings(max_examples=200, deadline=None)
@given(st.integers(min_value=-32768, max_value=32767), st.integers(-32768, 32767))
def test_binary_set_speed_matches_hand_packing(left: int, right: int) -> None:
    encoded = codec.encode_binary_set_speed(left, right)
    # hand-packed: low byte first (§3.1), two's complement
    lo_l, hi_l = left & 0xFF, (left >> 8) & 0xFF
    lo_r, hi_r = right & 0xFF, (right >> 8) & 0xFF
    assert encoded == bytes([0xBC, lo_l, hi_l, lo_r, hi_r, 0x00])
