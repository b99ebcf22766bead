"""Fuzzing the laser protocol parsers and decoders with hypothesis.

Properties: no crash and no hang on any input; the parser's buffer stays bounded; a frame is
accepted only if its exact bytes were sent (never a frame stitched from garbage and pieces), and
every frame sent intact is recovered, in order, whatever surrounds it; decoders either raise
ProtocolError or return a value whose canonical encoding is exactly the text received.
"""

from __future__ import annotations

import itertools
import time

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.errors import ProtocolError
from drivers.laser_protocol import (
    EXPOSURE_MAX_US,
    EXPOSURE_MIN_US,
    MAX_FRAME_LEN,
    Command,
    PointMeasurement,
    Rejected,
    Reply,
    ReplyParser,
    Request,
    RequestParser,
    StatusReport,
    decode_point,
    decode_status,
    encode_error,
    encode_ok,
    encode_request,
)

FUZZ = settings(
    max_examples=250,
    derandomize=True,  # fixed seed: the same examples on every run
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

SAFE_TEXT = st.text(
    alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x7E, exclude_characters="$!* "),
    min_size=1,
    max_size=8,
)
KEYS = st.sampled_from(["LASER", "EXP", "TEMP", "ERR", "CNT", "LAST", "RANGE", "X_1"])

status_reports = st.builds(
    StatusReport,
    laser_on=st.booleans(),
    exposure_us=st.integers(EXPOSURE_MIN_US, EXPOSURE_MAX_US),
    temperature_c=st.integers(-999, 999).map(lambda t: t / 10),
    error_code=st.integers(0, 99),
    frame_counter=st.integers(0, 2**32 - 1),
    last_action_seq=st.none() | st.integers(0, 255),
)


@st.composite
def reply_frames(draw: st.DrawFn) -> bytes:
    seq = draw(st.integers(0, 255))
    kind = draw(st.integers(0, 2))
    if kind == 0:
        return encode_ok(seq, draw(status_reports).fields())
    if kind == 1:
        pairs = draw(st.dictionaries(KEYS, SAFE_TEXT, max_size=4))
        return encode_ok(seq, list(pairs.items()))
    text = draw(st.none() | SAFE_TEXT)
    return encode_error(draw(st.none() | st.just(seq)), draw(st.integers(1, 99)), text or "")


commands = st.sampled_from(
    [
        Command.laser(True),
        Command.laser(False),
        Command.query_exposure(),
        Command.trigger(),
        Command.query_status(),
        Command.query_identity(),
        Command.query_range(),
    ]
) | st.integers(EXPOSURE_MIN_US, EXPOSURE_MAX_US).map(Command.set_exposure)

request_frames = st.builds(encode_request, st.integers(0, 255), commands)


@st.composite
def corrupted(draw: st.DrawFn, frame: bytes) -> bytes:
    """``frame`` damaged the ways a serial line damages data."""
    kind = draw(st.sampled_from(["flip", "truncate", "insert", "drop", "replace"]))
    buf = bytearray(frame)
    if kind == "flip":
        for _ in range(draw(st.integers(1, 6))):
            i = draw(st.integers(0, len(buf) - 1))
            buf[i] ^= 1 << draw(st.integers(0, 7))
    elif kind == "truncate":
        del buf[draw(st.integers(1, len(buf) - 1)) :]
    elif kind == "insert":
        i = draw(st.integers(1, len(buf) - 1))
        buf[i:i] = draw(st.binary(min_size=1, max_size=8))
    elif kind == "drop":
        i = draw(st.integers(1, len(buf) - 2))
        del buf[i : i + draw(st.integers(1, 3))]
    else:
        i = draw(st.integers(0, len(buf) - 1))
        buf[i] = draw(st.integers(0, 255))
    return bytes(buf)


@st.composite
def dirty_streams(draw: st.DrawFn, frames: st.SearchStrategy[bytes]) -> tuple[bytes, list[bytes]]:
    """A stream of frames, some damaged, with garbage between; returns it and the frames that
    went out intact, in order."""
    stream = bytearray()
    intact: list[bytes] = []
    for _ in range(draw(st.integers(1, 8))):
        stream += draw(st.binary(max_size=20))
        frame = draw(frames)
        damaged = frame if draw(st.booleans()) else draw(corrupted(frame))
        stream += damaged
        # Still intact when the damage left the whole frame in one piece: a bit flipped twice,
        # or bytes added before its start character or after its CR LF (the receiver resyncs on
        # the start character, so "!" + frame is garbage followed by a good frame).
        if frame in damaged:
            intact.append(frame)
    stream += draw(st.binary(max_size=20))
    return bytes(stream), intact


def _crc_bitwise(body: bytes) -> int:
    """CRC-16/CCITT-FALSE written out bit by bit (independent of drivers.laser_protocol)."""
    crc = 0xFFFF
    for byte in body:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def _only_intact_or_collisions(accepted: list[bytes], intact: list[bytes], stream: bytes) -> None:
    """Every frame sent intact is accepted, in order, and nothing else but a CRC-16 collision.

    A damaged frame can turn into another well-formed frame whose CRC still matches (about one
    corruption in 65,536): no 16-bit checksum can refuse that, so such a frame may be accepted,
    but only if it stands verbatim in the stream and its CRC, recomputed here independently,
    really matches. Anything else accepted would be a frame the parser invented or half-parsed.
    """
    rest = iter(accepted)
    missing = [f for f in intact if not any(a == f for a in rest)]
    assert missing == [], f"intact frames not accepted in order: {missing}"
    extra = list(accepted)
    for f in intact:
        extra.remove(f)
    for frame in extra:
        assert frame in stream, f"accepted a frame that is not in the stream: {frame!r}"
        body, _, tail = frame[1:].partition(b"*")
        assert int(tail[:4], 16) == _crc_bitwise(body), (
            f"accepted a frame with a bad CRC: {frame!r}"
        )


def chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    return [data[a:b] for a, b in itertools.pairwise(points)]


def reencode_reply(reply: Reply) -> bytes:
    if reply.ok:
        assert reply.seq is not None
        return encode_ok(reply.seq, reply.fields)
    return encode_error(reply.seq, reply.code, reply.text)


def feed_all(parser: ReplyParser | RequestParser, chunks: list[bytes]) -> list[object]:
    out: list[object] = []
    for chunk in chunks:
        out += parser.feed(chunk)
        assert parser.scanner.pending_bytes <= MAX_FRAME_LEN
    return out


@FUZZ
@given(st.binary(max_size=4000), st.lists(st.integers(0, 4000), max_size=20))
def test_random_bytes_never_crash_hang_or_invent_a_frame(data: bytes, cuts: list[int]) -> None:
    for parser in (ReplyParser(), RequestParser()):
        t0 = time.perf_counter()
        items = feed_all(parser, chunked(data, cuts))
        assert time.perf_counter() - t0 < 1.0
        for item in items:
            if isinstance(item, Reply):
                assert reencode_reply(item) in data
            elif isinstance(item, Request):
                assert encode_request(item.seq, item.command) in data
            else:
                assert isinstance(item, Rejected)


@FUZZ
@given(dirty_streams(reply_frames()), st.lists(st.integers(0, 2000), max_size=12))
def test_replies_in_garbage_only_intact_frames_accepted(
    sample: tuple[bytes, list[bytes]], cuts: list[int]
) -> None:
    stream, intact = sample
    accepted = [
        reencode_reply(i)
        for i in feed_all(ReplyParser(), chunked(stream, cuts))
        if isinstance(i, Reply)
    ]
    _only_intact_or_collisions(accepted, intact, stream)


@FUZZ
@given(dirty_streams(request_frames), st.lists(st.integers(0, 2000), max_size=12))
def test_requests_in_garbage_only_intact_frames_accepted(
    sample: tuple[bytes, list[bytes]], cuts: list[int]
) -> None:
    stream, intact = sample
    accepted = [
        encode_request(i.seq, i.command)
        for i in feed_all(RequestParser(), chunked(stream, cuts))
        if isinstance(i, Request)
    ]
    _only_intact_or_collisions(accepted, intact, stream)


@FUZZ
@given(reply_frames(), st.data())
def test_damaged_frame_alone_is_never_accepted(frame: bytes, data: st.DataObject) -> None:
    damaged = data.draw(corrupted(frame))
    items = ReplyParser().feed(damaged)
    for item in items:
        if isinstance(item, Reply):
            # Only possible if the damage left the frame itself intact (e.g. bytes dropped
            # after it were none): then it is byte for byte the frame that was sent.
            assert reencode_reply(item) == frame


@FUZZ
@given(reply_frames(), st.integers(1, 95))
def test_truncated_frames_are_never_accepted(frame: bytes, cut: int) -> None:
    cut = min(cut, len(frame) - 1)
    parser = ReplyParser()
    assert [i for i in parser.feed(frame[:cut]) if isinstance(i, Reply)] == []
    follow = encode_ok(0x5A, [("CNT", "1")])
    items = parser.feed(follow)
    assert [i for i in items if isinstance(i, Reply)] == [Reply(0x5A, True, (("CNT", "1"),))]


_ODD_VALUES = {
    "LASER": st.sampled_from(["2", "01", "-1", "T"]),
    "EXP": st.integers(-5, 200_000).map(str) | st.sampled_from(["0500", "1e3", "+10", "9"]),
    "TEMP": st.sampled_from(["+000.5", "+05.0", "35.2", "+35", "+1000.0", "+3.25", "+-1.0"]),
    "ERR": st.integers(0, 150).map(str) | st.sampled_from(["00", "07"]),
    "CNT": st.integers(2**32 - 2, 2**33).map(str) | st.sampled_from(["007", "00"]),
    "LAST": st.sampled_from(["1a", "100", "-", "0", "G0"]),
}


@st.composite
def status_fields(draw: st.DrawFn) -> list[tuple[str, str]]:
    """Mostly-valid STAT? fields: a true report with a few values replaced by odd ones,
    sometimes a field dropped, in any order."""
    fields = dict(draw(status_reports).fields())
    for key in draw(st.lists(st.sampled_from(sorted(_ODD_VALUES)), max_size=2, unique=True)):
        fields[key] = draw(_ODD_VALUES[key])
    if draw(st.integers(0, 5)) == 0:
        del fields[draw(st.sampled_from(sorted(fields)))]
    return draw(st.permutations(list(fields.items())))


@FUZZ
@given(status_fields())
def test_status_decoding_is_all_or_nothing(fields: list[tuple[str, str]]) -> None:
    (reply,) = ReplyParser().feed(encode_ok(0x11, fields))
    assert isinstance(reply, Reply)
    try:
        report = decode_status(reply)
    except ProtocolError:
        return
    # Accepted: every field was present and is exactly the canonical text of the value.
    assert dict(report.fields()) == dict(fields)


@FUZZ
@given(status_reports, st.integers(0, 255))
def test_every_status_round_trips(report: StatusReport, seq: int) -> None:
    frame = encode_ok(seq, report.fields())
    assert len(frame) <= MAX_FRAME_LEN
    (reply,) = ReplyParser().feed(frame)
    assert isinstance(reply, Reply) and reply.seq == seq
    assert decode_status(reply) == report


_COORDS = st.floats(-9999.99994, 9999.99994, allow_nan=False)
_COORD_TEXT = st.from_regex(
    r"[+-](?:0|[1-9][0-9]{0,4})\.[0-9]{3,5}|[+-]?[0-9]{1,3}\.[0-9]{4}", fullmatch=True
)


@FUZZ
@given(_COORDS, _COORDS, _COORDS, st.integers(0, 100), st.integers(0, 255))
def test_every_point_round_trips_to_its_four_decimals(
    x: float, y: float, z: float, quality: int, seq: int
) -> None:
    sent = PointMeasurement(x, y, z, quality)
    (reply,) = ReplyParser().feed(encode_ok(seq, sent.fields()))
    assert isinstance(reply, Reply) and reply.seq == seq
    got = decode_point(reply)
    for a, b in zip(got.point_mm, sent.point_mm, strict=True):
        assert abs(a - b) <= 0.5e-4 + 1e-9
    assert got.quality == quality


@FUZZ
@given(st.lists(st.tuples(st.sampled_from("XYZQ"), _COORD_TEXT | SAFE_TEXT), max_size=5))
def test_point_decoding_is_all_or_nothing(fields: list[tuple[str, str]]) -> None:
    unique = list(dict(fields).items())
    (reply,) = ReplyParser().feed(encode_ok(0x12, unique))
    assert isinstance(reply, Reply)
    try:
        point = decode_point(reply)
    except ProtocolError:
        return
    # Accepted: all four fields present, each exactly the canonical text of its value.
    assert dict(point.fields()) == dict(unique)
