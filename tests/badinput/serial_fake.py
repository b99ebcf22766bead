"""A scriptable laser head on a real pseudo-terminal for the bad-reply tests.

It serves the documented protocol (docs/laser-head-protocol.md) on the pty master from a
thread; the driver opens the slave with pyserial like a USB adapter. ``damage[verb]`` replaces
the reply to every request with that verb: a function of (sequence number, the correct reply
frame) returning the bytes to send instead (any bytes: truncated, bad CRC, another sequence
number, non-ASCII, overlong, wrong fields)."""

from __future__ import annotations

import os
import select
import threading
import tty
from collections.abc import Callable
from dataclasses import dataclass, field

from drivers.laser_protocol import (
    ErrorCode,
    Request,
    RequestParser,
    encode_error,
    encode_ok,
    format_seq,
)

Damage = Callable[[int, bytes], bytes]


@dataclass
class FakeHead:
    laser_on: bool = False
    exposure_us: int = 1000
    counter: int = 7
    last_action: int | None = None
    protocol: int = 1
    damage: dict[str, Damage] = field(default_factory=dict)
    requests: list[Request] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._master)
        self.port = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="fake-head", daemon=True)

    def start(self) -> FakeHead:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        os.close(self._master)
        os.close(self._slave)

    def performed(self) -> list[str]:
        """The actions the head performed (verb and arguments), in order."""
        return [
            " ".join((r.command.verb, *r.command.args))
            for r in self.requests
            if not r.command.is_query
        ]

    def _serve(self) -> None:
        parser = RequestParser()
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.02)
            if not ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:
                return
            for item in parser.feed(data):
                if isinstance(item, Request):
                    os.write(self._master, self._reply(item))

    def _reply(self, req: Request) -> bytes:
        # An action is performed even when its reply is damaged on the way (the effect is real).
        good = self._good_reply(req)
        damage = self.damage.get(req.command.verb)
        return good if damage is None else damage(req.seq, good)

    def _good_reply(self, req: Request) -> bytes:
        verb, args, seq = req.command.verb, req.command.args, req.seq
        self.requests.append(req)
        if not req.command.is_query:
            self.last_action = seq
        if verb == "ID?":
            return encode_ok(
                seq,
                [
                    ("MODEL", "FAKE-1"),
                    ("SERIAL", "0001"),
                    ("FW", "1.0"),
                    ("PROTO", str(self.protocol)),
                ],
            )
        if verb == "STAT?":
            return encode_ok(seq, self.status_fields())
        if verb == "EXP?":
            return encode_ok(seq, [("EXP", str(self.exposure_us))])
        if verb == "EXP":
            self.exposure_us = int(args[0])
            return encode_ok(seq, [("EXP", args[0])])
        if verb == "LASER":
            self.laser_on = args[0] == "ON"
            return encode_ok(seq, [("LASER", "1" if self.laser_on else "0")])
        if verb == "TRIG":
            self.counter += 1
            return encode_ok(seq, [("CNT", str(self.counter))])
        if verb == "MEAS?":
            return encode_ok(
                seq, [("X", "+1.2500"), ("Y", "-0.5000"), ("Z", "+3.0000"), ("Q", "97")]
            )
        if verb == "RANGE?":
            return encode_ok(seq, [("RANGE", "251.337")])
        return encode_error(seq, ErrorCode.UNKNOWN_COMMAND)

    def status_fields(self) -> list[tuple[str, str]]:
        return [
            ("LASER", "1" if self.laser_on else "0"),
            ("EXP", str(self.exposure_us)),
            ("TEMP", "+35.2"),
            ("ERR", "0"),
            ("CNT", str(self.counter)),
            ("LAST", format_seq(self.last_action)),
        ]
