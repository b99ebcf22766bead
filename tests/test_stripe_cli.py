"""``cellctl stripe`` and ``cellctl bench stripe``: in-process (local root) and as a subprocess."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from cellctl.errors import CellctlError
from cellctl.vision import extract_stripe
from cellctl.vision.stripe_cli import add_bench_stripe_parser, add_stripe_parser

ROOT = Path(__file__).resolve().parents[1]
STRIPE_KEYS = {"width", "height", "position", "peak", "valid", "saturated"}
BENCH_KEYS = {
    "size",
    "extractor_ms",
    "naive_ms",
    "read_limit_ms",
    "ratio_to_read_limit",
    "speedup_vs_naive",
}


def _root() -> argparse.ArgumentParser:
    """A root parser registering the two builders the way cellctl.cli does."""
    parser = argparse.ArgumentParser(prog="cellctl")
    sub = parser.add_subparsers(dest="command", required=True)
    add_stripe_parser(sub)
    bench = sub.add_parser("bench").add_subparsers(dest="bench_command", required=True)
    add_bench_stripe_parser(bench)
    return parser


def _main(argv: list[str]) -> int:
    # Same exit-code mapping as cellctl.cli.main: CellctlError -> 2.
    args = _root().parse_args(argv)
    try:
        return int(args.handler(args))
    except CellctlError as exc:
        print(f"cellctl: error: {exc}", file=sys.stderr)
        return 2


def _stripe_frame(
    width: int, height: int, seed: int, dtype: type = np.uint8, scale: float = 1.0
) -> tuple[NDArray[np.unsignedinteger], NDArray[np.float64]]:
    rng = np.random.default_rng(seed)
    truth = height / 2 + 0.05 * (np.arange(width) - width / 2) + rng.uniform(-0.5, 0.5, width)
    r = np.arange(height, dtype=np.float64)[:, None]
    img = 10 + 170 * np.exp(-0.125 * (r - truth) ** 2) + rng.normal(0, 4, (height, width))
    img[:, : width // 4] = 10 + rng.normal(0, 4, (height, width // 4))  # no stripe there
    truth[: width // 4] = np.nan
    top = np.iinfo(dtype).max
    return np.clip(np.rint(img * scale), 0, top).astype(dtype), truth


def _check_stripe_doc(doc: dict[str, object], width: int, height: int, n: int) -> None:
    assert set(doc) == STRIPE_KEYS
    assert doc["width"] == width and doc["height"] == height
    for key in ("position", "peak", "valid", "saturated"):
        assert isinstance(doc[key], list) and len(doc[key]) == n  # type: ignore[arg-type]


@pytest.mark.parametrize(("dtype", "scale"), [(np.uint8, 1.0), (np.uint16, 256.0)])
def test_stripe_json_columns(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], dtype: type, scale: float
) -> None:
    frame, truth = _stripe_frame(200, 120, 1, dtype, scale)
    path = tmp_path / "frame.png"
    assert cv2.imwrite(str(path), frame)
    assert _main(["stripe", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    _check_stripe_doc(doc, 200, 120, 200)
    position = np.array([np.nan if p is None else p for p in doc["position"]])
    valid = np.array(doc["valid"])
    assert not valid[:50].any() and valid[50:].all()
    assert all(p is None for p in doc["position"][:50])
    assert float(np.sqrt(np.mean((position[50:] - truth[50:]) ** 2))) < 0.08
    np.testing.assert_allclose(doc["peak"], frame.max(axis=0))
    assert doc["saturated"] == [False] * 200


def test_stripe_json_rows(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    frame, _ = _stripe_frame(200, 120, 2)
    vertical = np.ascontiguousarray(frame.T)  # 120 wide, 200 high
    path = tmp_path / "vertical.png"
    assert cv2.imwrite(str(path), vertical)
    assert _main(["stripe", str(path), "--rows", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    _check_stripe_doc(doc, 120, 200, 200)
    expected = extract_stripe(vertical, rows=True)
    got = np.array([np.nan if p is None else p for p in doc["position"]])
    np.testing.assert_allclose(got, expected.position)


def test_stripe_text(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    frame, _ = _stripe_frame(200, 120, 3)
    path = tmp_path / "frame.png"
    cv2.imwrite(str(path), frame)
    assert _main(["stripe", str(path)]) == 0
    out = capsys.readouterr().out
    assert "150 of 200 valid" in out


def test_stripe_bad_images(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    colour = tmp_path / "colour.png"
    cv2.imwrite(str(colour), np.zeros((64, 64, 3), np.uint8))
    assert _main(["stripe", str(colour), "--json"]) == 2
    assert "grey" in capsys.readouterr().err
    assert _main(["stripe", str(tmp_path / "missing.png")]) == 2
    assert "cannot read" in capsys.readouterr().err
    tiny = tmp_path / "tiny.png"
    cv2.imwrite(str(tiny), np.zeros((8, 64), np.uint8))
    assert _main(["stripe", str(tiny)]) == 2
    assert "too small" in capsys.readouterr().err
    notpng = tmp_path / "text.png"
    notpng.write_text("not an image")
    assert _main(["stripe", str(notpng)]) == 2


def test_bench_stripe_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert _main(["bench", "stripe", "--size", "320x256", "--repeat", "5", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc) == BENCH_KEYS
    assert doc["size"] == "320x256"
    for key in BENCH_KEYS - {"size"}:
        assert isinstance(doc[key], float) and doc[key] > 0
    assert doc["ratio_to_read_limit"] == pytest.approx(doc["extractor_ms"] / doc["read_limit_ms"])
    assert doc["speedup_vs_naive"] == pytest.approx(doc["naive_ms"] / doc["extractor_ms"])


def test_bench_stripe_bad_size(capsys: pytest.CaptureFixture[str]) -> None:
    assert _main(["bench", "stripe", "--size", "big"]) == 2
    assert "WIDTHxHEIGHT" in capsys.readouterr().err
    assert _main(["bench", "stripe", "--size", "100x4"]) == 2


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "cellctl", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        check=False,
    )


def test_python_m_cellctl_stripe(tmp_path: Path) -> None:
    frame, _ = _stripe_frame(160, 100, 4)
    path = tmp_path / "frame.png"
    cv2.imwrite(str(path), frame)
    proc = _run("stripe", str(path), "--json")
    assert proc.returncode == 0, proc.stderr
    _check_stripe_doc(json.loads(proc.stdout), 160, 100, 160)
    colour = tmp_path / "colour.png"
    cv2.imwrite(str(colour), np.zeros((64, 64, 3), np.uint8))
    bad = _run("stripe", str(colour), "--json")
    assert bad.returncode == 2
    assert len(bad.stderr.strip().splitlines()) == 1 and "grey" in bad.stderr


def test_python_m_cellctl_bench_stripe() -> None:
    proc = _run("bench", "stripe", "--size", "320x256", "--repeat", "5", "--json")
    assert proc.returncode == 0, proc.stderr
    assert set(json.loads(proc.stdout)) == BENCH_KEYS
