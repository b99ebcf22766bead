"""Bad replies from the laser head over a real pseudo-terminal (a scripted head,
tests/badinput/serial_fake.py): truncated frames, bad CRC, another sequence number, non-ASCII
bytes, overlong lines, NaN/inf/out-of-range numbers, missing or duplicate fields, refusals with
known and unknown codes.

Each gives the specific driver error whose message names the command and what was wrong (the
reject reason of the last bad frame, the field and the value with the expected form), and
nothing the driver stores changes: its identity, exposure and last-action bookkeeping stay as
they were, and no action is sent twice."""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Iterator
from typing import Any

import pytest

from drivers.errors import DeviceFault, DriverError, ProtocolError
from drivers.laser_head import (
    LaserCommandTimeout,
    LaserProtocolError,
    SerialLaserHead,
    SerialLaserSettings,
)
from drivers.laser_protocol import MAX_FRAME_LEN, crc16, encode_error, encode_frame, encode_ok
from tests.badinput.serial_fake import Damage, FakeHead


def bad_crc(seq: int, good: bytes) -> bytes:
    crc = int(good[-6:-2], 16) ^ 0x0001
    return good[:-6] + b"%04X\r\n" % crc


def truncated(seq: int, good: bytes) -> bytes:
    return good[: len(good) // 2]


def other_seq(seq: int, good: bytes) -> bytes:
    body = good[1:-7].decode()
    return encode_frame(b"!", f"{(seq + 1) % 256:02X}{body[2:]}")


def non_ascii(seq: int, good: bytes) -> bytes:
    body = good[1:-7] + b"\xe9"
    return b"!" + body + b"*%04X\r\n" % crc16(body)


def overlong(seq: int, good: bytes) -> bytes:
    body = f"{seq:02X} OK EXP=1000 PAD={'9' * MAX_FRAME_LEN}".encode()
    return b"!" + body + b"*%04X\r\n" % crc16(body)


def lf_only(seq: int, good: bytes) -> bytes:
    return good[:-2] + b"\n"


def fields(*pairs: tuple[str, str]) -> Damage:
    return lambda seq, good: encode_ok(seq, list(pairs))


def raw_body(text: str) -> Damage:
    return lambda seq, good: encode_frame(b"!", text.format(seq=f"{seq:02X}"))


def refuse(code: int, text: str = "") -> Damage:
    return lambda seq, good: encode_error(seq, code, text)


def unattributed(seq: int, good: bytes) -> bytes:
    return encode_error(None, 2)


STAT = [
    ("LASER", "0"),
    ("EXP", "1000"),
    ("TEMP", "+35.2"),
    ("ERR", "0"),
    ("CNT", "7"),
    ("LAST", "--"),
]


def stat_with(**changes: str) -> Damage:
    pairs = [(k, changes.get(k, v)) for k, v in STAT if changes.get(k, v) != ""]
    return fields(*pairs)


Op = Callable[[SerialLaserHead], Awaitable[Any]]


def exposure(d: SerialLaserHead) -> Awaitable[Any]:
    return d.exposure(timeout_s=1.0)


def status(d: SerialLaserHead) -> Awaitable[Any]:
    return d.status_report(timeout_s=1.0)


def measure(d: SerialLaserHead) -> Awaitable[Any]:
    return d.measurement(timeout_s=1.0)


def identity(d: SerialLaserHead) -> Awaitable[Any]:
    return d.query_identity(timeout_s=1.0)


# (id, verb damaged, operation, error type, message parts)
CASES: list[tuple[str, str, Damage, Op, type[DriverError], tuple[str, ...]]] = [
    (
        "bad-crc",
        "EXP?",
        bad_crc,
        exposure,
        LaserProtocolError,
        ("no valid reply from the laser head to EXP?", "last bad frame: checksum"),
    ),
    (
        "truncated",
        "EXP?",
        truncated,
        exposure,
        LaserProtocolError,
        ("to EXP?", "last bad frame: truncated"),
    ),
    (
        "non-ascii",
        "STAT?",
        non_ascii,
        status,
        LaserProtocolError,
        ("to STAT?", "last bad frame: bad byte"),
    ),
    (
        "overlong",
        "EXP?",
        overlong,
        exposure,
        LaserProtocolError,
        ("to EXP?", "last bad frame: too long"),
    ),
    (
        "lf-without-cr",
        "EXP?",
        lf_only,
        exposure,
        LaserProtocolError,
        ("last bad frame: bad terminator",),
    ),
    (
        "duplicate-field",
        "EXP?",
        raw_body("{seq} OK EXP=100 EXP=200"),
        exposure,
        LaserProtocolError,
        ("last bad frame: malformed",),
    ),
    (
        "bad-grammar",
        "EXP?",
        raw_body("{seq} YES EXP=100"),
        exposure,
        LaserProtocolError,
        ("last bad frame: malformed",),
    ),
    (
        "other-sequence",
        "EXP?",
        other_seq,
        exposure,
        LaserCommandTimeout,
        ("to EXP?", "reply(ies) with another sequence number ignored"),
    ),
    (
        "unattributed-error",
        "EXP?",
        unattributed,
        exposure,
        LaserProtocolError,
        ("unattributed error reply(ies) discarded",),
    ),
    (
        "exp-nan",
        "EXP?",
        fields(("EXP", "nan")),
        exposure,
        ProtocolError,
        ("EXP: malformed value 'nan' (expected an unsigned decimal integer",),
    ),
    (
        "exp-negative",
        "EXP?",
        fields(("EXP", "-5")),
        exposure,
        ProtocolError,
        ("EXP: malformed value '-5'",),
    ),
    (
        "exp-below-range",
        "EXP?",
        fields(("EXP", "5")),
        exposure,
        ProtocolError,
        ("EXP: exposure 5 us below 10 us",),
    ),
    (
        "exp-above-range",
        "EXP?",
        fields(("EXP", "100001")),
        exposure,
        ProtocolError,
        ("EXP: value 100001 out of range (< 100001)",),
    ),
    (
        "exp-missing",
        "EXP?",
        fields(("EXPO", "1000")),
        exposure,
        ProtocolError,
        ("EXP reply lacks field(s) EXP",),
    ),
    (
        "stat-missing-cnt",
        "STAT?",
        stat_with(CNT=""),
        status,
        ProtocolError,
        ("STAT? reply lacks field(s) CNT",),
    ),
    (
        "stat-temp-inf",
        "STAT?",
        stat_with(TEMP="+inf"),
        status,
        ProtocolError,
        ("STAT? TEMP: malformed value '+inf' (expected a signed temperature",),
    ),
    (
        "stat-laser-2",
        "STAT?",
        stat_with(LASER="2"),
        status,
        ProtocolError,
        ("STAT? LASER: malformed value '2' (expected 0 or 1)",),
    ),
    (
        "stat-counter-overflow",
        "STAT?",
        stat_with(CNT="4294967296"),
        status,
        ProtocolError,
        ("STAT? CNT: value 4294967296 out of range",),
    ),
    (
        "stat-last-lowercase",
        "STAT?",
        stat_with(LAST="0a"),
        status,
        ProtocolError,
        ("STAT? LAST: malformed value '0a' (expected two upper-case hex digits or --)",),
    ),
    (
        "meas-x-nan",
        "MEAS?",
        fields(("X", "nan"), ("Y", "+0.0000"), ("Z", "+0.0000"), ("Q", "90")),
        measure,
        ProtocolError,
        ("MEAS? X: malformed value 'nan' (expected a signed coordinate in mm",),
    ),
    (
        "meas-y-inf",
        "MEAS?",
        fields(("X", "+1.0000"), ("Y", "-inf"), ("Z", "+0.0000"), ("Q", "90")),
        measure,
        ProtocolError,
        ("MEAS? Y: malformed value '-inf'",),
    ),
    (
        "meas-three-decimals",
        "MEAS?",
        fields(("X", "+1.000"), ("Y", "+0.0000"), ("Z", "+0.0000"), ("Q", "90")),
        measure,
        ProtocolError,
        ("MEAS? X: malformed value '+1.000'",),
    ),
    (
        "meas-negative-zero",
        "MEAS?",
        fields(("X", "-0.0000"), ("Y", "+0.0000"), ("Z", "+0.0000"), ("Q", "90")),
        measure,
        ProtocolError,
        ("MEAS? X: negative zero",),
    ),
    (
        "meas-no-quality",
        "MEAS?",
        fields(("X", "+1.0000"), ("Y", "+0.0000"), ("Z", "+0.0000")),
        measure,
        ProtocolError,
        ("MEAS? reply lacks field(s) Q",),
    ),
    (
        "meas-quality-101",
        "MEAS?",
        fields(("X", "+1.0000"), ("Y", "+0.0000"), ("Z", "+0.0000"), ("Q", "101")),
        measure,
        ProtocolError,
        ("MEAS? Q: value 101 out of range (< 101)",),
    ),
    (
        "id-bad-token",
        "ID?",
        fields(("MODEL", "FAKE/1"), ("SERIAL", "1"), ("FW", "1"), ("PROTO", "1")),
        identity,
        ProtocolError,
        ("ID? MODEL: malformed value 'FAKE/1'",),
    ),
    (
        "refused-bad-argument",
        "EXP?",
        refuse(4, "why"),
        exposure,
        LaserProtocolError,
        ("laser head refused EXP?", "error 04 BAD_ARGUMENT: why"),
    ),
    (
        "refused-unknown-code",
        "EXP?",
        refuse(77),
        exposure,
        DeviceFault,
        ("laser head refused EXP?", "error 77 UNKNOWN"),
    ),
    ("refused-hardware", "MEAS?", refuse(40), measure, DeviceFault, ("error 40 HARDWARE",)),
]


@pytest.fixture
def head() -> Iterator[FakeHead]:
    h = FakeHead().start()
    yield h
    h.stop()


async def connected(head: FakeHead, **kw: Any) -> SerialLaserHead:
    kw.setdefault("query_retries", 1)
    kw.setdefault("reply_timeout_s", 0.08)
    drv = SerialLaserHead(SerialLaserSettings(port=head.port, reconnect=False, **kw))
    await drv.connect(timeout_s=2.0)
    return drv


def stored(drv: SerialLaserHead) -> tuple[Any, ...]:
    """What the driver keeps between calls (identity, exposure, last-action bookkeeping)."""
    return (drv.identity, drv._exposure_us, drv._last_action_seq, drv._last_action_known)


@pytest.mark.parametrize(
    ("verb", "damage", "op", "error", "needles"),
    [c[1:] for c in CASES],
    ids=[c[0] for c in CASES],
)
async def test_bad_reply_is_refused_naming_what_is_wrong(
    head: FakeHead,
    verb: str,
    damage: Damage,
    op: Op,
    error: type[DriverError],
    needles: tuple[str, ...],
) -> None:
    drv = await connected(head)
    try:
        before = stored(drv)
        performed = head.performed()
        head.damage[verb] = damage
        with pytest.raises(error) as info:
            await op(drv)
        assert type(info.value) is error or isinstance(info.value, error)
        for needle in needles:
            assert needle in str(info.value), str(info.value)
        assert stored(drv) == before, "a bad reply must not change what the driver stores"
        assert head.performed() == performed, "a query never makes the head act"
        del head.damage[verb]
        # The line recovers: the next call gets the head's true value.
        assert await drv.exposure(timeout_s=1.0) == head.exposure_us
    finally:
        await drv.close()


async def test_action_answered_with_another_value_keeps_the_stored_exposure(head: FakeHead) -> None:
    drv = await connected(head)
    try:
        await drv.set_exposure(500, timeout_s=1.0)
        assert drv._exposure_us == 500
        head.damage["EXP"] = fields(("EXP", "400"))
        with pytest.raises(LaserProtocolError, match="head answered EXP=400 to EXP 800"):
            await drv.set_exposure(800, timeout_s=1.0)
        assert drv._exposure_us == 500, "the refused answer is not stored"
        assert head.performed().count("EXP 800") == 1, "sent once, never repeated"
        head.damage["LASER"] = fields(("LASER", "0"))
        with pytest.raises(LaserProtocolError, match="head answered LASER=0 to LASER ON"):
            await drv.laser(True, timeout_s=1.0)
        head.damage["TRIG"] = fields(("CNT", "abc"))
        with pytest.raises(ProtocolError, match="TRIG CNT: malformed value 'abc'"):
            await drv.trigger(timeout_s=1.0)
        assert head.performed().count("TRIG") == 1
    finally:
        await drv.close()


async def test_damaged_action_reply_is_recovered_from_the_status_not_resent(head: FakeHead) -> None:
    drv = await connected(head)
    try:
        head.damage["TRIG"] = bad_crc
        n = await drv.trigger(timeout_s=1.0)
        assert n == head.counter and head.performed().count("TRIG") == 1
        # With the status garbled too, the outcome is unknown and said so; nothing is resent.
        head.damage["STAT?"] = bad_crc
        with pytest.raises(
            LaserProtocolError, match="could not learn whether the head performed it"
        ) as info:
            await drv.trigger(timeout_s=1.0)
        assert info.value.executed is None
        assert head.performed().count("TRIG") == 2
    finally:
        await drv.close()


async def test_wrong_protocol_version_is_refused_at_connect(head: FakeHead) -> None:
    head.protocol = 2
    drv = SerialLaserHead(SerialLaserSettings(port=head.port, reconnect=False))
    with pytest.raises(LaserProtocolError, match="speaks protocol 2; this driver speaks 1"):
        await drv.connect(timeout_s=1.0)
    assert drv.identity is None
    await drv.close()
