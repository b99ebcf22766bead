"""The contract measurement CSV reader and the generic point CSV reader."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.errors import MeasurementFileError
from cellctl.evaluation.measurements import (
    MEASUREMENT_IDS,
    format_point_csv,
    parse_point_csv_text,
    read_measurements,
    read_point_csv,
    write_point_csv,
)

PAPER = Path(__file__).resolve().parents[2] / "cellctl" / "data" / "paper" / "table4_raw.csv"


def _paper_lines() -> list[str]:
    return PAPER.read_text(encoding="utf-8").splitlines()


def _write(tmp_path: Path, lines: list[str], name: str = "m.csv", bom: bool = False) -> Path:
    path = tmp_path / name
    text = "\n".join(lines) + "\n"
    path.write_bytes((b"\xef\xbb\xbf" if bom else b"") + text.encode("utf-8"))
    return path


def test_paper_file_reads_every_id_with_its_values() -> None:
    points = read_measurements(PAPER)
    assert tuple(points) == MEASUREMENT_IDS
    # Compare against the text itself, parsed independently.
    for line in _paper_lines()[1:]:
        fid, *xyz = line.split(",")
        np.testing.assert_array_equal(points[fid], [float(v) for v in xyz])


def test_whitespace_bom_quotes_and_blank_lines_are_tolerated(tmp_path: Path) -> None:
    lines = [" feature , x ,y, z "] + [
        "  " + ", ".join(part.strip() for part in line.split(",")) + "  "
        for line in _paper_lines()[1:]
    ]
    lines.insert(3, "")
    lines[1] = '"P1",1187.967,386.976,393.078'
    points = read_measurements(_write(tmp_path, lines, bom=True))
    np.testing.assert_array_equal(points["P1"], [1187.967, 386.976, 393.078])
    assert set(points) == set(MEASUREMENT_IDS)


def test_any_row_order_is_accepted(tmp_path: Path) -> None:
    lines = _paper_lines()
    reordered = [lines[0], *reversed(lines[1:])]
    assert read_measurements(_write(tmp_path, reordered)).keys() == set(MEASUREMENT_IDS)


@pytest.mark.parametrize(
    ("mutate", "line", "fragment"),
    [
        (lambda ls: [ls[0], *ls[2:]], 10, "missing feature P1"),
        (lambda ls: [*ls, ls[3]], 12, "duplicate feature id 'P3' (first on line 4)"),
        (lambda ls: [*ls, "P7,1,2,3"], 12, "unknown feature id 'P7'"),
        (lambda ls: [ls[0], "P1,1.0,abc,3.0", *ls[2:]], 2, "P1 y = 'abc' is not a number"),
        (lambda ls: [ls[0], ls[1], "P2,NaN,1,1", *ls[3:]], 3, "P2 x = 'NaN' is not a finite"),
        (lambda ls: [ls[0], ls[1], "P2,1,-inf,1", *ls[3:]], 3, "P2 y = '-inf' is not a finite"),
        (lambda ls: [ls[0], ls[1], "P2,1,1,1e999", *ls[3:]], 3, "not a finite number"),
        (lambda ls: [ls[0], "P1,1,2", *ls[2:]], 2, "expected 4 columns"),
        (lambda ls: [ls[0], "P1,1,2,3,4", *ls[2:]], 2, "expected 4 columns"),
        (lambda ls: [ls[0], "P1,1,,3", *ls[2:]], 2, "(empty)"),
        (lambda ls: [ls[0], ",1,2,3", *ls[2:]], 2, "empty feature id"),
        (lambda ls: [ls[0], "P1,1_000,2,3", *ls[2:]], 2, "not a number"),
        (lambda ls: ["feature,x,y", *ls[1:]], 1, "header must be exactly"),
        (lambda ls: ["Feature,X,Y,Z", *ls[1:]], 1, "header must be exactly"),
        (lambda ls: ["id,x,y,z", *ls[1:]], 1, "header must be exactly"),
        (lambda ls: ls[1:], 1, "header must be exactly"),
    ],
)
def test_bad_files_name_the_file_and_line(
    tmp_path: Path,
    mutate: object,
    line: int,
    fragment: str,
) -> None:
    path = _write(tmp_path, mutate(_paper_lines()))  # type: ignore[operator]
    with pytest.raises(MeasurementFileError) as info:
        read_measurements(path)
    message = str(info.value)
    assert message.startswith(f"{path}, line {line}: "), message
    assert fragment in message
    assert info.value.line == line and info.value.path == str(path)


@pytest.mark.parametrize("content", [b"", b"\n\n", b"\xef\xbb\xbf", b"  \n"])
def test_empty_file_is_refused(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "empty.csv"
    path.write_bytes(content)
    with pytest.raises(MeasurementFileError, match="file is empty"):
        read_measurements(path)


def test_header_only_file_names_every_missing_feature(tmp_path: Path) -> None:
    path = _write(tmp_path, ["feature,x,y,z"])
    with pytest.raises(MeasurementFileError, match=r"missing features P1, P2, P3, P4, P5\.1"):
        read_measurements(path)


def test_unreadable_and_non_utf8_files(tmp_path: Path) -> None:
    with pytest.raises(MeasurementFileError, match="cannot read file"):
        read_measurements(tmp_path / "nope.csv")
    path = tmp_path / "latin1.csv"
    path.write_bytes(b"feature,x,y,z\nP1,1,2,3\nP\xe9,1,2,3\n")
    with pytest.raises(MeasurementFileError, match="line 3: not UTF-8"):
        read_measurements(path)


def test_generic_reader_accepts_any_ids_and_checks_required(tmp_path: Path) -> None:
    path = _write(tmp_path, ["feature,x,y,z", "B1,1,2,3", "B2,4,5,6", "ball_7,7,8,9"])
    points = read_point_csv(path)
    assert list(points) == ["B1", "B2", "ball_7"]
    with pytest.raises(MeasurementFileError, match="missing feature B9"):
        read_point_csv(path, required=["B1", "B9"])
    with pytest.raises(MeasurementFileError, match="no points"):
        read_point_csv(_write(tmp_path, ["feature,x,y,z"], "h.csv"))
    with pytest.raises(MeasurementFileError, match="invalid feature id"):
        read_point_csv(_write(tmp_path, ["feature,x,y,z", "a b,1,2,3"], "s.csv"))


def test_write_then_read_round_trips(tmp_path: Path) -> None:
    points = read_measurements(PAPER)
    out = tmp_path / "copy.csv"
    write_point_csv(out, points)
    again = read_measurements(out)
    for fid in MEASUREMENT_IDS:
        np.testing.assert_array_equal(again[fid], points[fid])


finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e6, max_value=1e6)


@settings(max_examples=100, deadline=None)
@given(
    st.dictionaries(
        st.from_regex(r"[A-Za-z][A-Za-z0-9_.\-]{0,8}", fullmatch=True),
        st.tuples(finite, finite, finite),
        min_size=1,
        max_size=12,
    )
)
def test_format_and_parse_round_trip_exactly(points: dict[str, tuple[float, float, float]]) -> None:
    parsed = parse_point_csv_text(format_point_csv(points), "mem")
    assert list(parsed) == list(points)
    for fid, xyz in points.items():
        assert parsed[fid].tolist() == [float(v) for v in xyz]


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=200))
def test_arbitrary_text_either_parses_to_finite_points_or_raises_cleanly(text: str) -> None:
    try:
        parsed = parse_point_csv_text("feature,x,y,z\n" + text, "fuzz")
    except MeasurementFileError as exc:
        assert exc.path == "fuzz"
        return
    for value in parsed.values():
        assert value.shape == (3,) and all(math.isfinite(v) for v in value)
