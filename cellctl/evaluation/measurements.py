"""Measurement files: the contract CSV ``feature,x,y,z`` and a generic point CSV.

A measurement file holds the raw cell coordinates (mm, the gantry's axis readings as in the
paper's Table 4) of every feature the part program asks for. The bundled front-chassis program
asks for ``P1``..``P4`` (flanges) and ``P5.1``..``P5.3``, ``P6.1``..``P6.3`` (the three SCARA
poses of each lower arm).

Format (a contract, checked strictly because outside tools write these files):

- the first line is the header ``feature,x,y,z``; whitespace around each cell and a UTF-8
  byte-order mark are tolerated, nothing else (no other names, order or extra columns);
- every further non-blank line is ``id,x,y,z`` with a decimal number per coordinate (no NaN, no
  infinity, no thousands separators);
- every id at most once; with a required id set, every required id present and no other id.

Every problem raises :class:`~cellctl.errors.MeasurementFileError` naming the file and the
1-based line.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from cellctl.errors import InputFileError, MeasurementFileError

FLANGE_IDS: tuple[str, ...] = ("P1", "P2", "P3", "P4")
LOWER_ARM_IDS: Mapping[str, tuple[str, str, str]] = {
    "P5": ("P5.1", "P5.2", "P5.3"),
    "P6": ("P6.1", "P6.2", "P6.3"),
}
#: Every id a front-chassis measurement file must hold, in file order.
MEASUREMENT_IDS: tuple[str, ...] = FLANGE_IDS + tuple(
    pose for poses in LOWER_ARM_IDS.values() for pose in poses
)
HEADER: tuple[str, str, str, str] = ("feature", "x", "y", "z")

# A plain decimal number. float() alone would also take "nan", "inf" and "1_000".
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
# Ids go into CSV cells and JSON keys: keep them to a safe alphabet.
FEATURE_ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]*")

Points = dict[str, NDArray[np.float64]]


def parse_point_csv_text(
    text: str,
    source: str,
    *,
    required: Iterable[str] | None = None,
    exact: bool = False,
    error_cls: type[InputFileError] = MeasurementFileError,
) -> Points:
    """Parse CSV text in the ``feature,x,y,z`` format into ``{id: (3,) array in mm}``.

    ``source`` names the file in error messages. ``required`` ids must all be present; with
    ``exact`` no other id is allowed either. The returned dict keeps file order.
    """
    required_ids = tuple(required) if required is not None else ()
    allowed = set(required_ids) if exact else None
    if text.startswith("\ufeff"):
        text = text[1:]
    if not text.strip():
        raise error_cls("file is empty (expected the header 'feature,x,y,z')", path=source)

    points: Points = {}
    first_line: dict[str, int] = {}
    header_seen = False
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    try:
        for row in reader:
            line = reader.line_num
            cells = [cell.strip() for cell in row]
            if not any(cells):
                continue  # blank line (e.g. a trailing newline pair)
            if not header_seen:
                if tuple(cells) != HEADER:
                    raise error_cls(
                        f"header must be exactly 'feature,x,y,z', got {','.join(row)!r}",
                        path=source,
                        line=line,
                    )
                header_seen = True
                continue
            if len(cells) != 4:
                raise error_cls(
                    f"expected 4 columns (feature,x,y,z), got {len(cells)}",
                    path=source,
                    line=line,
                )
            feature = cells[0]
            if not feature:
                raise error_cls("empty feature id", path=source, line=line)
            if not FEATURE_ID_PATTERN.fullmatch(feature):
                raise error_cls(f"invalid feature id {feature!r}", path=source, line=line)
            if allowed is not None and feature not in allowed:
                raise error_cls(
                    f"unknown feature id {feature!r} (expected one of {', '.join(required_ids)})",
                    path=source,
                    line=line,
                )
            if feature in points:
                raise error_cls(
                    f"duplicate feature id {feature!r} (first on line {first_line[feature]})",
                    path=source,
                    line=line,
                )
            coordinates = [
                _parse_coordinate(cell, axis, feature, source, line, error_cls)
                for axis, cell in zip("xyz", cells[1:], strict=True)
            ]
            points[feature] = np.array(coordinates, dtype=np.float64)
            first_line[feature] = line
    except csv.Error as exc:
        raise error_cls(f"not valid CSV: {exc}", path=source, line=reader.line_num) from exc

    if not header_seen:
        raise error_cls("file is empty (expected the header 'feature,x,y,z')", path=source)
    missing = [fid for fid in required_ids if fid not in points]
    if missing:
        raise error_cls(
            f"missing feature{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
            "(end of file reached)",
            path=source,
            line=reader.line_num,
        )
    return points


def _parse_coordinate(
    cell: str,
    axis: str,
    feature: str,
    source: str,
    line: int,
    error_cls: type[InputFileError],
) -> float:
    if not _NUMBER.fullmatch(cell):
        shown = cell if cell else "(empty)"
        lowered = cell.lower().lstrip("+-")
        kind = "not a finite number" if lowered in {"nan", "inf", "infinity"} else "not a number"
        raise error_cls(
            f"{feature} {axis} = {shown!r} is {kind}",
            path=source,
            line=line,
        )
    value = float(cell)
    if not math.isfinite(value):  # e.g. 1e999 overflows to inf
        raise error_cls(
            f"{feature} {axis} = {cell!r} is not a finite number",
            path=source,
            line=line,
        )
    return value


def _read_text(path: str | Path, error_cls: type[InputFileError]) -> str:
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise error_cls(f"cannot read file: {exc.strerror or exc}", path=str(path)) from exc
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise error_cls("not UTF-8 text", path=str(path), line=line) from exc


def read_measurements(
    path: str | Path,
    ids: Sequence[str] = MEASUREMENT_IDS,
) -> Points:
    """Read a measurement file: exactly the ids ``ids`` (default: the front-chassis set).

    Returns ``{id: raw cell coordinates (3,) in mm}`` in file order.
    """
    text = _read_text(path, MeasurementFileError)
    return parse_point_csv_text(text, str(path), required=ids, exact=True)


def read_point_csv(
    path: str | Path,
    required: Iterable[str] | None = None,
    *,
    error_cls: type[InputFileError] = MeasurementFileError,
) -> Points:
    """Read a ``feature,x,y,z`` file with any ids (golden-sample raw readings, references).

    ``required`` ids must be present; other ids are allowed. At least one point is required.
    """
    text = _read_text(path, error_cls)
    points = parse_point_csv_text(text, str(path), required=required, error_cls=error_cls)
    if not points:
        raise error_cls("no points after the header", path=str(path))
    return points


def format_point_csv(points: Mapping[str, Sequence[float] | NDArray[np.float64]]) -> str:
    """Render points in the contract format (``repr`` precision, so values round-trip)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(HEADER)
    for feature, xyz in points.items():
        values = [float(v) for v in np.asarray(xyz, dtype=np.float64).reshape(3)]
        writer.writerow([feature, *(repr(v) for v in values)])
    return out.getvalue()


def write_point_csv(
    path: str | Path,
    points: Mapping[str, Sequence[float] | NDArray[np.float64]],
) -> None:
    """Write points to ``path`` in the contract format, atomically (a failed write leaves an
    existing file as it was)."""
    from cellctl.calibration.calfile import write_atomically

    write_atomically(path, format_point_csv(points).encode("utf-8"))
