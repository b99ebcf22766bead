"""Framing and parsing of the laser head's serial line protocol, version 1.

The protocol is specified in ``docs/laser-head-protocol.md``; this module is its executable
form and does no I/O. Both sides use it: the driver (:mod:`drivers.laser_head`) encodes requests
and parses replies, the simulated head (:mod:`drivers.sim.laser_head`) parses requests and
encodes replies.

Frames (ASCII, one per line)::

    request  $SS VERB[ ARG...]*CCCC<CR><LF>      host -> head
    reply    !SS OK[ KEY=VALUE...]*CCCC<CR><LF>  head -> host
             !SS ER NN[ TEXT]*CCCC<CR><LF>

``SS`` is the request's sequence number (two upper-case hex digits, echoed in the reply, ``--``
in an error reply the head cannot attribute), ``CCCC`` the CRC-16/CCITT-FALSE of the bytes
between the start character and ``*``, in four upper-case hex digits.

The incremental parsers (:class:`ReplyParser`, :class:`RequestParser`) are fed raw bytes in any
chunking and return only complete frames whose framing, character set, checksum and grammar are
all valid; everything else is reported as :class:`Rejected` (or counted as noise when it lies
outside any frame) and the parser resynchronizes on the next start character. Typed payloads are
decoded by the ``decode_*`` functions, which build their result only after every field has been
validated, and raise :class:`~drivers.errors.ProtocolError` otherwise: there is no half-parsed
value.
"""

from __future__ import annotations

import binascii
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum, StrEnum

from drivers.errors import ProtocolError

PROTOCOL_VERSION: int = 1
"""The protocol version this module implements (``PROTO`` field of the ``ID?`` reply)."""

REQUEST_START: bytes = b"$"
REPLY_START: bytes = b"!"
CHECKSUM_MARK: bytes = b"*"
TERMINATOR: bytes = b"\r\n"
FRAMING_CHARS: bytes = b"$!*"
"""Characters that appear only as framing, never inside a frame's body."""

MAX_FRAME_LEN: int = 96
"""Longest frame in bytes, start character to LF inclusive (both directions)."""

SEQ_MODULUS: int = 256
"""Sequence numbers run 0x00..0xFF and wrap."""

CRC_INIT: int = 0xFFFF
"""CRC-16/CCITT-FALSE: polynomial 0x1021, initial value 0xFFFF, no reflection, no final XOR."""

EXPOSURE_MIN_US: int = 10
EXPOSURE_MAX_US: int = 100_000
EXPOSURE_DEFAULT_US: int = 1_000
"""Exposure limits and power-up value (microseconds)."""

COUNTER_MODULUS: int = 2**32
"""The acquisition (frame) counter is an unsigned 32-bit number that wraps."""

HEAD_REPLY_DEADLINE_S: float = 0.020
"""The head starts its reply within this time of the request's LF (TRIG: of the exposure's end)."""

HEAD_INTERBYTE_TIMEOUT_S: float = 0.100
"""The head abandons a partial request after this long without a byte."""


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (check value: ``crc16(b"123456789") == 0x29B1``)."""
    return binascii.crc_hqx(data, CRC_INIT)


class ErrorCode(IntEnum):
    """Codes of ``ER`` replies. 1..9: the request was refused as a request (nothing was done);
    10 and up: the head refuses because of its own state (nothing was done either)."""

    MALFORMED = 1  # framing or grammar error (bad character, too long, missing field)
    CHECKSUM = 2  # CRC mismatch: the head cannot trust any field, so seq is "--"
    UNKNOWN_COMMAND = 3  # verb not known
    BAD_ARGUMENT = 4  # wrong number or format of arguments
    OUT_OF_RANGE = 5  # argument well-formed but outside its range
    LASER_OFF = 10  # TRIG, RANGE? or MEAS? while the laser is off
    NO_FEATURE = 11  # MEAS?: no feature point within the measuring range
    INTERLOCK = 20  # laser enable input (safety circuit) open; laser forced off
    OVERTEMP = 30  # head temperature above limit; laser forced off
    HARDWARE = 40  # internal hardware fault (laser diode, sensor)

    @property
    def is_request_error(self) -> bool:
        """True for codes that blame the request (protocol level), False for head state."""
        return self.value < 10


class RejectReason(StrEnum):
    """Why a frame candidate (bytes from a start character on) was discarded."""

    TRUNCATED = "truncated"  # a new start character (or an inter-byte timeout) cut it short
    TOO_LONG = "too long"  # more than MAX_FRAME_LEN bytes without an LF
    BAD_TERMINATOR = "bad terminator"  # LF not preceded by CR
    BAD_BYTE = "bad byte"  # a byte outside printable ASCII, or a framing character, inside
    NO_CHECKSUM = "no checksum"  # no '*' followed by exactly four upper-case hex digits
    CHECKSUM = "checksum"  # CRC mismatch
    MALFORMED = "malformed"  # CRC valid, but the body does not follow the grammar


@dataclass(frozen=True)
class Rejected:
    """A discarded frame candidate. ``seq`` is set only when the CRC was valid and the sequence
    field parsed (so it can be trusted); ``data`` holds the raw candidate bytes."""

    reason: RejectReason
    data: bytes
    seq: int | None = None


@dataclass(frozen=True)
class RawFrame:
    """A frame whose framing, character set and checksum are valid; ``body`` lies between the
    start character and ``*``."""

    body: str


_HEX4 = re.compile(rb"[0-9A-F]{4}")
_PRINTABLE = re.compile(rb"[\x20-\x7e]*")
_SEQ_PREFIX = re.compile(r"([0-9A-F]{2}) ")


class FrameScanner:
    """Incremental frame scanner for one direction (``start`` is ``$`` or ``!``).

    :meth:`feed` accepts bytes in any chunking and returns, in order, one :class:`RawFrame` or
    :class:`Rejected` per frame candidate completed by those bytes. Bytes before a start
    character are noise: dropped and counted in :attr:`noise_bytes`. A start character always
    begins a new candidate (cutting the previous one short), so a frame sent intact is recovered
    whatever garbage precedes it. Work per call is linear in the bytes fed; the buffer never
    exceeds :data:`MAX_FRAME_LEN` plus one chunk.
    """

    def __init__(self, start: bytes, max_len: int = MAX_FRAME_LEN):
        if len(start) != 1 or start not in FRAMING_CHARS[:2]:
            raise ValueError(f"start must be b'$' or b'!', got {start!r}")
        self._start = start
        self._max_len = max_len
        self._buf = bytearray()
        self.noise_bytes = 0
        """Bytes dropped outside any frame candidate, since construction."""
        self.rejected = 0
        """Frame candidates rejected, since construction."""

    @property
    def in_frame(self) -> bool:
        """True while a frame candidate has begun but is not complete."""
        return bool(self._buf)

    @property
    def pending_bytes(self) -> int:
        """Bytes held of the incomplete candidate (never more than ``max_len``)."""
        return len(self._buf)

    def abandon_partial(self) -> Rejected | None:
        """Discard a partial frame candidate (the line went quiet mid-frame)."""
        if not self._buf:
            return None
        self.rejected += 1
        rej = Rejected(RejectReason.TRUNCATED, bytes(self._buf))
        self._buf.clear()
        return rej

    def feed(self, data: bytes) -> list[RawFrame | Rejected]:
        out: list[RawFrame | Rejected] = []
        buf = self._buf
        pos = 0
        n = len(data)
        while pos < n:
            if not buf:
                i = data.find(self._start, pos)
                if i < 0:
                    self.noise_bytes += n - pos
                    break
                self.noise_bytes += i - pos
                pos = i
            # A candidate is open (or starts at data[pos]); it ends at the first LF or is cut
            # short by the next start character, whichever comes first.
            search_from = pos + 1 if not buf else pos
            j_lf = data.find(b"\n", search_from)
            j_st = data.find(self._start, search_from)
            if j_lf >= 0 and (j_st < 0 or j_lf < j_st):
                buf += data[pos : j_lf + 1]
                pos = j_lf + 1
                out.append(self._finish(bytes(buf)))
                buf.clear()
            elif j_st >= 0:
                buf += data[pos:j_st]
                pos = j_st
                reason = (
                    RejectReason.TOO_LONG if len(buf) > self._max_len else RejectReason.TRUNCATED
                )
                self.rejected += 1
                out.append(Rejected(reason, bytes(buf)))
                buf.clear()
            else:
                buf += data[pos:]
                pos = n
                if len(buf) > self._max_len:
                    # Drop it now; its remaining bytes up to the next start are noise.
                    self.rejected += 1
                    out.append(Rejected(RejectReason.TOO_LONG, bytes(buf)))
                    buf.clear()
        return out

    def _finish(self, cand: bytes) -> RawFrame | Rejected:
        reason = self._check(cand)
        if reason is not None:
            self.rejected += 1
            return Rejected(reason, cand)
        return RawFrame(cand[1:-7].decode("ascii"))

    def _check(self, cand: bytes) -> RejectReason | None:
        if len(cand) > self._max_len:
            return RejectReason.TOO_LONG
        if not cand.endswith(TERMINATOR):
            return RejectReason.BAD_TERMINATOR
        inner = cand[1:-2]
        if not _PRINTABLE.fullmatch(inner):
            return RejectReason.BAD_BYTE
        if len(inner) < 5 or inner[-5:-4] != CHECKSUM_MARK or not _HEX4.fullmatch(inner[-4:]):
            return RejectReason.NO_CHECKSUM
        body = inner[:-5]
        if any(c in body for c in FRAMING_CHARS):
            return RejectReason.BAD_BYTE
        if crc16(body) != int(inner[-4:], 16):
            return RejectReason.CHECKSUM
        return None


def encode_frame(start: bytes, body: str) -> bytes:
    """Frame ``body``: start character, body, ``*``, CRC in four hex digits, CR LF.

    Raises ValueError for a body with characters outside printable ASCII, framing characters,
    or one that would exceed :data:`MAX_FRAME_LEN` (a programming error on the sending side).
    """
    raw = body.encode("ascii", errors="strict") if body.isascii() else None
    if raw is None or not _PRINTABLE.fullmatch(raw) or any(c in raw for c in FRAMING_CHARS):
        raise ValueError(f"frame body must be printable ASCII without '$', '!', '*': {body!r}")
    frame = b"%s%s*%04X\r\n" % (start, raw, crc16(raw))
    if len(frame) > MAX_FRAME_LEN:
        raise ValueError(f"frame of {len(frame)} bytes exceeds {MAX_FRAME_LEN}: {body!r}")
    return frame


def format_seq(seq: int | None) -> str:
    if seq is None:
        return "--"
    if not 0 <= seq < SEQ_MODULUS:
        raise ValueError(f"sequence number must be 0..255, got {seq}")
    return f"{seq:02X}"


# ---------------------------------------------------------------------------------------------
# Requests (host -> head)

_VERB = r"[A-Z][A-Z0-9_]*\??"
_REQUEST_RE = re.compile(rf"(?P<seq>[0-9A-F]{{2}}) (?P<verb>{_VERB})(?P<args>(?: [^ ]+)*)")


@dataclass(frozen=True)
class Command:
    """A request's verb and arguments. Queries (verb ending in ``?``) change nothing in the
    head, so they are idempotent and may be repeated; every other command is an action."""

    verb: str
    args: tuple[str, ...] = ()

    @property
    def is_query(self) -> bool:
        return self.verb.endswith("?")

    @property
    def text(self) -> str:
        return " ".join((self.verb, *self.args))

    @classmethod
    def laser(cls, on: bool) -> Command:
        return cls("LASER", ("ON" if on else "OFF",))

    @classmethod
    def set_exposure(cls, exposure_us: int) -> Command:
        check_exposure(exposure_us)
        return cls("EXP", (str(exposure_us),))

    @classmethod
    def query_exposure(cls) -> Command:
        return cls("EXP?")

    @classmethod
    def trigger(cls) -> Command:
        return cls("TRIG")

    @classmethod
    def query_status(cls) -> Command:
        return cls("STAT?")

    @classmethod
    def query_identity(cls) -> Command:
        return cls("ID?")

    @classmethod
    def query_range(cls) -> Command:
        return cls("RANGE?")

    @classmethod
    def query_point(cls) -> Command:
        return cls("MEAS?")


def check_exposure(exposure_us: int) -> int:
    """Validate an exposure time in microseconds; ValueError names the bad value."""
    if isinstance(exposure_us, bool) or not isinstance(exposure_us, int):
        raise ValueError(f"exposure must be an integer number of microseconds, got {exposure_us!r}")
    if not EXPOSURE_MIN_US <= exposure_us <= EXPOSURE_MAX_US:
        raise ValueError(
            f"exposure {exposure_us} us outside {EXPOSURE_MIN_US}..{EXPOSURE_MAX_US} us"
        )
    return exposure_us


@dataclass(frozen=True)
class Request:
    """A validated request frame."""

    seq: int
    command: Command


def encode_request(seq: int, command: Command) -> bytes:
    """The request frame for ``command`` with sequence number ``seq`` (0..255)."""
    if not re.fullmatch(_VERB, command.verb) or any(not a or " " in a for a in command.args):
        raise ValueError(f"not a valid command: {command!r}")
    return encode_frame(REQUEST_START, f"{format_seq(seq)} {command.text}")


def parse_request_body(body: str) -> Request | None:
    m = _REQUEST_RE.fullmatch(body)
    if m is None:
        return None
    args = tuple(m["args"].split(" ")[1:]) if m["args"] else ()
    return Request(int(m["seq"], 16), Command(m["verb"], args))


class RequestParser:
    """Head-side incremental parser: bytes in, :class:`Request` or :class:`Rejected` out."""

    def __init__(self) -> None:
        self.scanner = FrameScanner(REQUEST_START)

    def feed(self, data: bytes) -> list[Request | Rejected]:
        return [_to_request(item) for item in self.scanner.feed(data)]

    def abandon_partial(self) -> Rejected | None:
        return self.scanner.abandon_partial()


def _to_request(item: RawFrame | Rejected) -> Request | Rejected:
    if isinstance(item, Rejected):
        return item
    req = parse_request_body(item.body)
    if req is not None:
        return req
    return _malformed(REQUEST_START, item.body)


def _malformed(start: bytes, body: str) -> Rejected:
    m = _SEQ_PREFIX.match(body)
    seq = int(m[1], 16) if m else None
    return Rejected(RejectReason.MALFORMED, encode_frame(start, body), seq)


# ---------------------------------------------------------------------------------------------
# Replies (head -> host)

_KEY = r"[A-Z][A-Z0-9_]*"
_REPLY_RE = re.compile(
    r"(?:(?P<seq>[0-9A-F]{2}) OK(?P<fields>(?: " + _KEY + r"=[^ ]+)*)"
    r"|(?P<eseq>[0-9A-F]{2}|--) ER (?P<code>[0-9]{2})(?: (?P<text>[^ ].*))?)"
)


@dataclass(frozen=True)
class Reply:
    """A validated reply frame. ``seq`` is None for an unattributable error (``--``).
    ``ok`` replies carry ``fields`` (key/value pairs in order, keys unique); error replies carry
    ``code`` (0 for ``OK``) and free ``text``."""

    seq: int | None
    ok: bool
    fields: tuple[tuple[str, str], ...] = ()
    code: int = 0
    text: str = ""

    def field_map(self) -> dict[str, str]:
        return dict(self.fields)


def encode_ok(seq: int, fields: Sequence[tuple[str, str]] | Mapping[str, str] = ()) -> bytes:
    """An ``OK`` reply frame with the given key/value fields (in order)."""
    items = list(fields.items()) if isinstance(fields, Mapping) else list(fields)
    for k, v in items:
        if not re.fullmatch(_KEY, k) or not v or " " in v:
            raise ValueError(f"invalid reply field {k!r}={v!r}")
    body = f"{format_seq(seq)} OK" + "".join(f" {k}={v}" for k, v in items)
    return encode_frame(REPLY_START, body)


def encode_error(seq: int | None, code: int, text: str = "") -> bytes:
    """An ``ER`` reply frame; ``seq`` None gives ``--`` (the request could not be attributed)."""
    if not 0 < code < 100:
        raise ValueError(f"error code must be 1..99, got {code}")
    if text.startswith(" "):
        raise ValueError(f"error text must not start with a space: {text!r}")
    body = f"{format_seq(seq)} ER {code:02d}" + (f" {text}" if text else "")
    return encode_frame(REPLY_START, body)


def parse_reply_body(body: str) -> Reply | None:
    m = _REPLY_RE.fullmatch(body)
    if m is None:
        return None
    if m["seq"] is not None:
        pairs = tuple(
            (k, v) for k, _, v in (tok.partition("=") for tok in m["fields"].split(" ")[1:])
        )
        if len({k for k, _ in pairs}) != len(pairs):
            return None  # duplicate keys: ambiguous, so refused
        return Reply(int(m["seq"], 16), True, pairs)
    eseq = None if m["eseq"] == "--" else int(m["eseq"], 16)
    code = int(m["code"])
    if code == 0:
        return None
    return Reply(eseq, False, code=code, text=m["text"] or "")


class ReplyParser:
    """Host-side incremental parser: bytes in, :class:`Reply` or :class:`Rejected` out."""

    def __init__(self) -> None:
        self.scanner = FrameScanner(REPLY_START)

    def feed(self, data: bytes) -> list[Reply | Rejected]:
        return [_to_reply(item) for item in self.scanner.feed(data)]

    def abandon_partial(self) -> Rejected | None:
        return self.scanner.abandon_partial()

    @property
    def in_frame(self) -> bool:
        return self.scanner.in_frame


def _to_reply(item: RawFrame | Rejected) -> Reply | Rejected:
    if isinstance(item, Rejected):
        return item
    reply = parse_reply_body(item.body)
    if reply is not None:
        return reply
    return _malformed(REPLY_START, item.body)


# ---------------------------------------------------------------------------------------------
# Typed payloads

_UINT = re.compile(r"0|[1-9][0-9]{0,9}")
_BOOL = re.compile(r"[01]")
# Canonical forms only (no leading zeros), so that a decoded value re-encodes to the same text.
_TEMP = re.compile(r"[+-](?:0|[1-9][0-9]{0,2})\.[0-9]")
_RANGE = re.compile(r"(?:0|[1-9][0-9]{0,3})\.[0-9]{3}")
_COORD = re.compile(r"[+-](?:0|[1-9][0-9]{0,3})\.[0-9]{4}")
_SEQ_OR_NONE = re.compile(r"[0-9A-F]{2}|--")
_TOKEN = re.compile(r"[A-Za-z0-9._+-]{1,24}")


@dataclass(frozen=True)
class StatusReport:
    """The ``STAT?`` payload. ``last_action_seq`` is the sequence number of the last action
    (LASER, EXP set, TRIG) the head performed, None if none since power-up;
    ``frame_counter`` counts acquisitions (TRIG) modulo 2**32; temperature in deg C."""

    laser_on: bool
    exposure_us: int
    temperature_c: float
    error_code: int
    frame_counter: int
    last_action_seq: int | None

    def fields(self) -> list[tuple[str, str]]:
        return [
            ("LASER", "1" if self.laser_on else "0"),
            ("EXP", str(self.exposure_us)),
            ("TEMP", f"{self.temperature_c:+.1f}"),
            ("ERR", str(self.error_code)),
            ("CNT", str(self.frame_counter)),
            ("LAST", format_seq(self.last_action_seq)),
        ]


@dataclass(frozen=True)
class HeadIdentity:
    """The ``ID?`` payload."""

    model: str
    serial: str
    firmware: str
    protocol: int

    def fields(self) -> list[tuple[str, str]]:
        return [
            ("MODEL", self.model),
            ("SERIAL", self.serial),
            ("FW", self.firmware),
            ("PROTO", str(self.protocol)),
        ]


def _require(reply: Reply, what: str, keys: Sequence[str]) -> dict[str, str]:
    if not reply.ok:
        raise ProtocolError(f"{what}: expected an OK reply, got error {reply.code:02d}")
    fields = reply.field_map()
    missing = [k for k in keys if k not in fields]
    if missing:
        raise ProtocolError(f"{what} reply lacks field(s) {', '.join(missing)}: {reply.fields}")
    return fields


_EXPECTED: dict[re.Pattern[str], str] = {
    _UINT: "an unsigned decimal integer without leading zeros",
    _BOOL: "0 or 1",
    _TEMP: "a signed temperature with one decimal, e.g. +35.2",
    _RANGE: "a range in mm with three decimals, e.g. 251.337",
    _COORD: "a signed coordinate in mm with four decimals, e.g. -12.3456",
    _SEQ_OR_NONE: "two upper-case hex digits or --",
    _TOKEN: "1..24 characters A-Z a-z 0-9 . _ + -",
}


def _match(pattern: re.Pattern[str], value: str, what: str) -> str:
    if not pattern.fullmatch(value):
        expected = _EXPECTED.get(pattern)
        hint = f" (expected {expected})" if expected else ""
        raise ProtocolError(f"{what}: malformed value {value!r}{hint}")
    return value


def _uint(value: str, what: str, upper: int) -> int:
    n = int(_match(_UINT, value, what))
    if n >= upper:
        raise ProtocolError(f"{what}: value {n} out of range (< {upper})")
    return n


def _exposure(value: str, what: str) -> int:
    n = _uint(value, what, EXPOSURE_MAX_US + 1)
    if n < EXPOSURE_MIN_US:
        raise ProtocolError(f"{what}: exposure {n} us below {EXPOSURE_MIN_US} us")
    return n


def decode_status(reply: Reply) -> StatusReport:
    f = _require(reply, "STAT?", ("LASER", "EXP", "TEMP", "ERR", "CNT", "LAST"))
    last = _match(_SEQ_OR_NONE, f["LAST"], "STAT? LAST")
    return StatusReport(
        laser_on=_match(_BOOL, f["LASER"], "STAT? LASER") == "1",
        exposure_us=_exposure(f["EXP"], "STAT? EXP"),
        temperature_c=float(_match(_TEMP, f["TEMP"], "STAT? TEMP")),
        error_code=_uint(f["ERR"], "STAT? ERR", 100),
        frame_counter=_uint(f["CNT"], "STAT? CNT", COUNTER_MODULUS),
        last_action_seq=None if last == "--" else int(last, 16),
    )


def decode_exposure(reply: Reply) -> int:
    """Exposure (us) from the reply to ``EXP?`` or ``EXP <us>``."""
    return _exposure(_require(reply, "EXP", ("EXP",))["EXP"], "EXP")


def decode_laser(reply: Reply) -> bool:
    """Laser state from the reply to ``LASER ON|OFF``."""
    return _match(_BOOL, _require(reply, "LASER", ("LASER",))["LASER"], "LASER") == "1"


def decode_trigger(reply: Reply) -> int:
    """The acquisition counter from the reply to ``TRIG``."""
    return _uint(_require(reply, "TRIG", ("CNT",))["CNT"], "TRIG CNT", COUNTER_MODULUS)


def decode_range(reply: Reply) -> float | None:
    """Range in mm from the reply to ``RANGE?``; None when no target is in the measuring range."""
    value = _require(reply, "RANGE?", ("RANGE",))["RANGE"]
    if value == "NONE":
        return None
    return float(_match(_RANGE, value, "RANGE? RANGE"))


QUALITY_MAX: int = 100
"""Quality of a ``MEAS?`` point is reported in percent, 0..100."""


@dataclass(frozen=True)
class PointMeasurement:
    """The ``MEAS?`` payload: the feature point the head found, in the SENSOR frame (mm;
    origin at the stand-off point, z along the optical axis towards the head, x along the
    laser line), and its detection quality in percent (0..100)."""

    x_mm: float
    y_mm: float
    z_mm: float
    quality: int = QUALITY_MAX

    @property
    def point_mm(self) -> tuple[float, float, float]:
        return (self.x_mm, self.y_mm, self.z_mm)

    def fields(self) -> list[tuple[str, str]]:
        """The reply fields; ValueError for a value the protocol cannot carry."""
        if (
            isinstance(self.quality, bool)
            or not isinstance(self.quality, int)
            or not (0 <= self.quality <= QUALITY_MAX)
        ):
            raise ValueError(f"quality must be an integer 0..{QUALITY_MAX}, got {self.quality!r}")
        return [
            ("X", format_coordinate(self.x_mm)),
            ("Y", format_coordinate(self.y_mm)),
            ("Z", format_coordinate(self.z_mm)),
            ("Q", str(self.quality)),
        ]


def format_coordinate(value_mm: float) -> str:
    """A ``MEAS?`` coordinate: sign, integer part without leading zeros, exactly 4 decimals
    (``+0.0000`` for zero, also for -0.0). ValueError outside -9999.9999..+9999.9999 mm."""
    text = f"{value_mm:+.4f}"
    if text == "-0.0000":
        text = "+0.0000"
    if not _COORD.fullmatch(text):
        raise ValueError(f"coordinate {value_mm!r} mm cannot be encoded (|value| < 10000 mm)")
    return text


def decode_point(reply: Reply) -> PointMeasurement:
    """The feature point (sensor frame, mm) and quality from the reply to ``MEAS?``."""
    f = _require(reply, "MEAS?", ("X", "Y", "Z", "Q"))
    coords = []
    for k in ("X", "Y", "Z"):
        text = _match(_COORD, f[k], f"MEAS? {k}")
        if text == "-0.0000":
            raise ProtocolError(f"MEAS? {k}: negative zero is not the canonical form (+0.0000)")
        coords.append(float(text))
    x, y, z = coords
    quality = _uint(f["Q"], "MEAS? Q", QUALITY_MAX + 1)
    return PointMeasurement(x, y, z, quality)


def decode_identity(reply: Reply) -> HeadIdentity:
    f = _require(reply, "ID?", ("MODEL", "SERIAL", "FW", "PROTO"))
    return HeadIdentity(
        model=_match(_TOKEN, f["MODEL"], "ID? MODEL"),
        serial=_match(_TOKEN, f["SERIAL"], "ID? SERIAL"),
        firmware=_match(_TOKEN, f["FW"], "ID? FW"),
        protocol=_uint(f["PROTO"], "ID? PROTO", 1000),
    )


def format_range(range_mm: float | None) -> str:
    """The ``RANGE`` field value for a range in mm (None: no target)."""
    if range_mm is None:
        return "NONE"
    text = f"{range_mm:.3f}"
    if not _RANGE.fullmatch(text):
        raise ValueError(f"range {range_mm} mm cannot be encoded (0..9999.999 mm)")
    return text
