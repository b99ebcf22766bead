"""Framing, checksum and payload decoding of the laser head protocol (drivers.laser_protocol).

Expectations come from independent sources: the published CRC-16/CCITT-FALSE check value, a
bitwise CRC written here from the polynomial, and the frames printed in the protocol document.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from drivers.errors import ProtocolError
from drivers.laser_protocol import (
    MAX_FRAME_LEN,
    Command,
    ErrorCode,
    FrameScanner,
    HeadIdentity,
    PointMeasurement,
    RawFrame,
    Rejected,
    RejectReason,
    Reply,
    ReplyParser,
    Request,
    RequestParser,
    StatusReport,
    crc16,
    decode_exposure,
    decode_identity,
    decode_laser,
    decode_point,
    decode_range,
    decode_status,
    decode_trigger,
    encode_error,
    encode_frame,
    encode_ok,
    encode_request,
    format_coordinate,
    format_range,
)

DOC = Path(__file__).resolve().parents[2] / "docs" / "laser-head-protocol.md"


def reference_crc(data: bytes) -> int:
    """CRC-16/CCITT-FALSE, bit by bit from its definition (poly 0x1021, init 0xFFFF)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def test_crc_check_value_is_the_published_one() -> None:
    assert crc16(b"123456789") == 0x29B1
    assert reference_crc(b"123456789") == 0x29B1


def test_crc_matches_reference_on_many_bodies() -> None:
    for n in range(0, 90, 7):
        body = bytes((32 + (i * 37 + n) % 95) for i in range(n))
        assert crc16(body) == reference_crc(body)


def _doc_frames() -> list[bytes]:
    text = DOC.read_text(encoding="utf-8")
    found = re.findall(r"^(?:host|head): ([$!][^\s*]*(?: [^\s*]+)*\*[0-9A-F]{4})$", text, re.M)
    return [f.encode("ascii") + b"\r\n" for f in found]


def test_every_frame_printed_in_the_document_is_valid() -> None:
    frames = _doc_frames()
    assert len(frames) >= 19  # the example session
    for frame in frames:
        body, crc = frame[1:-7], int(frame[-6:-2], 16)
        assert reference_crc(body) == crc, frame
        parser: ReplyParser | RequestParser = (
            RequestParser() if frame.startswith(b"$") else ReplyParser()
        )
        items = parser.feed(frame)
        assert len(items) == 1 and not isinstance(items[0], Rejected), (frame, items)


def test_document_worked_example_register_table() -> None:
    text = DOC.read_text(encoding="utf-8")
    rows = re.findall(r"^\| 0x([0-9A-F]{2}) \| [^|]+ \| ([0-9A-F]{4}) \|$", text, re.M)
    assert len(rows) == 8
    body = bytes(int(b, 16) for b, _ in rows)
    assert body == b"1A STAT?"
    for k, (_, after) in enumerate(rows, start=1):
        assert reference_crc(body[:k]) == int(after, 16)
    assert encode_request(0x1A, Command.query_status()) == b"$1A STAT?*0BC4\r\n"


@pytest.mark.parametrize(
    "command",
    [
        Command.laser(True),
        Command.laser(False),
        Command.set_exposure(10),
        Command.set_exposure(100_000),
        Command.query_exposure(),
        Command.trigger(),
        Command.query_status(),
        Command.query_identity(),
        Command.query_range(),
    ],
)
def test_request_round_trip(command: Command) -> None:
    for seq in (0x00, 0x7F, 0xFF):
        frame = encode_request(seq, command)
        assert frame.startswith(b"$") and frame.endswith(b"\r\n")
        assert reference_crc(frame[1:-7]) == int(frame[-6:-2], 16)
        assert RequestParser().feed(frame) == [Request(seq, command)]


def test_queries_and_actions() -> None:
    assert {
        c.is_query
        for c in (
            Command.query_status(),
            Command.query_exposure(),
            Command.query_identity(),
            Command.query_range(),
        )
    } == {True}
    assert {
        c.is_query for c in (Command.laser(True), Command.set_exposure(500), Command.trigger())
    } == {False}


def test_exposure_argument_checked_before_encoding() -> None:
    for bad in (9, 100_001, -1):
        with pytest.raises(ValueError, match="outside"):
            Command.set_exposure(bad)
    for bad_type in (1.5, "500", True):
        with pytest.raises(ValueError, match="integer"):
            Command.set_exposure(bad_type)  # type: ignore[arg-type]


def test_reply_round_trips() -> None:
    rep = StatusReport(True, 500, -12.5, 30, 2**32 - 1, 0xFF)
    frame = encode_ok(0x42, rep.fields())
    assert len(frame) <= MAX_FRAME_LEN
    (reply,) = ReplyParser().feed(frame)
    assert isinstance(reply, Reply) and reply.seq == 0x42 and reply.ok
    assert decode_status(reply) == rep
    ident = HeadIdentity("LTH-200", "000123", "1.4.2", 1)
    (reply,) = ReplyParser().feed(encode_ok(1, ident.fields()))
    assert isinstance(reply, Reply) and decode_identity(reply) == ident
    for value in (0.0, 251.337, 9999.999, None):
        (reply,) = ReplyParser().feed(encode_ok(2, [("RANGE", format_range(value))]))
        assert isinstance(reply, Reply) and decode_range(reply) == value
    (reply,) = ReplyParser().feed(encode_ok(3, [("CNT", "7")]))
    assert isinstance(reply, Reply) and decode_trigger(reply) == 7
    (reply,) = ReplyParser().feed(encode_ok(4, [("LASER", "1")]))
    assert isinstance(reply, Reply) and decode_laser(reply) is True
    (reply,) = ReplyParser().feed(encode_ok(5, [("EXP", "100000")]))
    assert isinstance(reply, Reply) and decode_exposure(reply) == 100_000


def test_error_replies() -> None:
    (reply,) = ReplyParser().feed(encode_error(0x21, ErrorCode.OUT_OF_RANGE, "EXP 10..100000"))
    assert reply == Reply(0x21, False, code=5, text="EXP 10..100000")
    (reply,) = ReplyParser().feed(encode_error(None, ErrorCode.CHECKSUM))
    assert reply == Reply(None, False, code=2)
    assert ErrorCode.BAD_ARGUMENT.is_request_error and not ErrorCode.LASER_OFF.is_request_error


def _frame_with_body(start: bytes, body: bytes) -> bytes:
    return start + body + b"*%04X\r\n" % reference_crc(body)


@pytest.mark.parametrize(
    ("raw", "reason"),
    [
        (b"!1A OK EXP=500*0000\r\n", RejectReason.CHECKSUM),
        (b"!1A OK EXP=500*e791\r\n", RejectReason.NO_CHECKSUM),  # hex must be upper case
        (b"!1A OK EXP=500\r\n", RejectReason.NO_CHECKSUM),
        (b"!1A OK EXP=500*E791\n", RejectReason.BAD_TERMINATOR),
        (b"!1A OK EXP=500*E791\r\r\n", RejectReason.BAD_BYTE),
        (b"!1A OK\x00EXP=500*E791\r\n", RejectReason.BAD_BYTE),
        (b"!1A OK EXP=5$0*E791\r\n", RejectReason.BAD_BYTE),
        (b"!1A OK EXP=500*E791*E791\r\n", RejectReason.BAD_BYTE),
        (b"!" + b"A" * MAX_FRAME_LEN + b"\r\n", RejectReason.TOO_LONG),
        (_frame_with_body(b"!", b"1A OK EXP=500 EXP=500"), RejectReason.MALFORMED),  # dup key
        (_frame_with_body(b"!", b"1A OK  EXP=500"), RejectReason.MALFORMED),  # double space
        (_frame_with_body(b"!", b"1a OK EXP=500"), RejectReason.MALFORMED),  # lower-case seq
        (_frame_with_body(b"!", b"-- OK EXP=500"), RejectReason.MALFORMED),  # -- only with ER
        (_frame_with_body(b"!", b"1A ER 00"), RejectReason.MALFORMED),  # ER 00 is not an error
        (_frame_with_body(b"!", b"1A ER 5"), RejectReason.MALFORMED),
        (_frame_with_body(b"!", b"1A MAYBE"), RejectReason.MALFORMED),
    ],
)
def test_reply_rejections(raw: bytes, reason: RejectReason) -> None:
    parser = ReplyParser()
    items = parser.feed(raw)
    assert [type(i) for i in items] == [Rejected] and items[0].reason is reason  # type: ignore[union-attr]
    good = encode_ok(0x1B, [("EXP", "500")])
    assert parser.feed(good) == [Reply(0x1B, True, (("EXP", "500"),))]


def test_malformed_with_valid_crc_keeps_its_sequence_number() -> None:
    (item,) = RequestParser().feed(_frame_with_body(b"$", b"1A  STAT?"))
    assert isinstance(item, Rejected) and item.reason is RejectReason.MALFORMED
    assert item.seq == 0x1A
    (item,) = RequestParser().feed(b"$1A STAT?*0BC5\r\n")
    assert isinstance(item, Rejected) and item.reason is RejectReason.CHECKSUM
    assert item.seq is None


def test_resync_after_garbage_and_truncation() -> None:
    good1 = encode_ok(0x01, [("EXP", "500")])
    good2 = encode_ok(0x02, [("CNT", "9")])
    stream = b"\xff\x00garbage\r\n" + good1[:9] + b"\x13!!" + good1 + b"noise" + good2
    items = ReplyParser().feed(stream)
    replies = [i for i in items if isinstance(i, Reply)]
    assert [r.seq for r in replies] == [1, 2]
    assert all(i.reason is RejectReason.TRUNCATED for i in items if isinstance(i, Rejected))


def test_chunking_does_not_matter() -> None:
    frames = [encode_ok(s, [("CNT", str(s * 3))]) for s in range(10)]
    stream = b"xx".join(frames) + b"tail!1A OK"
    whole = ReplyParser().feed(stream)
    parser = ReplyParser()
    byte_by_byte = [item for k in range(len(stream)) for item in parser.feed(stream[k : k + 1])]
    assert whole == byte_by_byte
    assert len([i for i in whole if isinstance(i, Reply)]) == 10
    assert parser.in_frame  # the tail is incomplete, not accepted
    assert isinstance(parser.abandon_partial(), Rejected) and not parser.in_frame


def test_scanner_counts_noise_and_bounds_its_buffer() -> None:
    scanner = FrameScanner(b"!")
    assert scanner.feed(b"abc" * 10) == []
    assert scanner.noise_bytes == 30
    items = scanner.feed(b"!" + b"x" * 500)
    assert [i.reason for i in items if isinstance(i, Rejected)] == [RejectReason.TOO_LONG]
    assert not scanner.in_frame
    body = "1A OK"
    assert scanner.feed(encode_frame(b"!", body)) == [RawFrame(body)]


@pytest.mark.parametrize(
    ("fields", "decoder"),
    [
        ([("EXP", "0500")], decode_exposure),  # leading zero
        ([("EXP", "5")], decode_exposure),  # below the head's range
        ([("EXP", "100001")], decode_exposure),
        ([("EXP", "+500")], decode_exposure),
        ([("EXPO", "500")], decode_exposure),  # missing field
        ([("LASER", "2")], decode_laser),
        ([("CNT", "4294967296")], decode_trigger),
        ([("RANGE", "12.5")], decode_range),
        ([("RANGE", "-1.000")], decode_range),
        ([("MODEL", "X"), ("SERIAL", "1"), ("FW", "1"), ("PROTO", "x")], decode_identity),
    ],
)
def test_decoders_refuse_malformed_values(fields: list[tuple[str, str]], decoder: object) -> None:
    (reply,) = ReplyParser().feed(encode_ok(9, fields))
    assert isinstance(reply, Reply)
    with pytest.raises(ProtocolError):
        decoder(reply)  # type: ignore[operator]


def test_decode_status_needs_every_field_and_well_formed_values() -> None:
    good = StatusReport(False, 1000, 35.2, 0, 0, None).fields()
    for k in range(len(good)):
        (reply,) = ReplyParser().feed(encode_ok(1, good[:k] + good[k + 1 :]))
        assert isinstance(reply, Reply)
        with pytest.raises(ProtocolError, match="lacks"):
            decode_status(reply)
    for key, bad in [("TEMP", "35.2"), ("TEMP", "+35"), ("LAST", "1a"), ("ERR", "100")]:
        fields = [(k, bad if k == key else v) for k, v in good]
        (reply,) = ReplyParser().feed(encode_ok(1, fields))
        assert isinstance(reply, Reply)
        with pytest.raises(ProtocolError, match=key):
            decode_status(reply)
    (reply,) = ReplyParser().feed(encode_error(1, 10))
    assert isinstance(reply, Reply)
    with pytest.raises(ProtocolError, match="expected an OK"):
        decode_status(reply)


def test_encoders_refuse_what_cannot_be_framed() -> None:
    with pytest.raises(ValueError, match="printable"):
        encode_frame(b"!", "1A OK X=*")
    with pytest.raises(ValueError, match="printable"):
        encode_frame(b"!", "1A OK X=\u00e9")
    with pytest.raises(ValueError, match="exceeds"):
        encode_frame(b"!", "1A OK X=" + "A" * 90)
    with pytest.raises(ValueError, match="sequence"):
        encode_request(256, Command.trigger())
    with pytest.raises(ValueError, match="field"):
        encode_ok(1, [("EXP", "5 0")])
    with pytest.raises(ValueError, match="range"):
        format_range(10_000.0)
    with pytest.raises(ValueError, match="start"):
        FrameScanner(b"#")


# -- MEAS? (feature point in the sensor frame) -----------------------------------------------


def test_point_measurement_round_trips_to_four_decimals() -> None:
    assert Command.query_point().is_query and Command.query_point().text == "MEAS?"
    cases = [
        (PointMeasurement(0.27314, -0.04116, -1.08529, 100), (0.2731, -0.0412, -1.0853)),
        (PointMeasurement(-14.99996, 15.0, 0.0, 0), (-15.0, 15.0, 0.0)),
        (PointMeasurement(-0.00004, 9999.9999, -9999.9999, 57), (0.0, 9999.9999, -9999.9999)),
    ]
    for sent, expected in cases:
        frame = encode_ok(0x3C, sent.fields())
        assert len(frame) <= MAX_FRAME_LEN
        (reply,) = ReplyParser().feed(frame)
        assert isinstance(reply, Reply)
        got = decode_point(reply)
        assert got.point_mm == expected and got.quality == sent.quality
    # a tiny negative value rounds to zero and is sent as +0.0000, the one canonical zero
    assert format_coordinate(-0.00004) == "+0.0000" == format_coordinate(-0.0)
    assert format_coordinate(12.04) == "+12.0400"


@pytest.mark.parametrize(
    ("key", "bad"),
    [
        ("X", "0.1234"),
        ("X", "+01.0000"),
        ("Y", "+1.000"),
        ("Y", "+1.00000"),
        ("Z", "-0.0000"),
        ("Z", "+1e-3"),
        ("Z", "+10000.0000"),
        ("Q", "101"),
        ("Q", "050"),
        ("Q", "-1"),
    ],
)
def test_decode_point_refuses_non_canonical_values(key: str, bad: str) -> None:
    good = PointMeasurement(1.0, -2.0, 3.0, 90).fields()
    fields = [(k, bad if k == key else v) for k, v in good]
    (reply,) = ReplyParser().feed(encode_ok(4, fields))
    assert isinstance(reply, Reply)
    with pytest.raises(ProtocolError, match=key):
        decode_point(reply)
    for k in range(len(good)):
        (reply,) = ReplyParser().feed(encode_ok(4, good[:k] + good[k + 1 :]))
        assert isinstance(reply, Reply)
        with pytest.raises(ProtocolError, match="lacks"):
            decode_point(reply)


def test_point_encoding_refuses_what_the_protocol_cannot_carry() -> None:
    for bad in (10_000.0, -10_000.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="coordinate"):
            format_coordinate(bad)
    for quality in (-1, 101, True, 50.0):
        with pytest.raises(ValueError, match="quality"):
            PointMeasurement(0.0, 0.0, 0.0, quality).fields()  # type: ignore[arg-type]
