"""`cellctl serve --config` and `cellctl sim` refuse to start on a broken settings file, part
program or calibration: exit 2, one line on stderr naming the file and what is wrong, and the
results database is untouched (not created when absent; same bytes and row counts when
present), because the files are checked before the hardware links and the database are
opened."""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from cellctl.calibration.calfile import document_checksum
from tests.badinput.conftest import (
    FileState,
    assert_bad_input,
    bundled_text,
    run_cli,
    sqlite_fingerprint,
)

ROOT = Path(__file__).resolve().parents[2]
PROGRAM = bundled_text("programs", "front-chassis.toml")
CAL = json.loads(bundled_text("calibrations", "paper-table3.json"))
# Top-level keys must precede this table in the TOML.
CAMERA = '[camera]\ncti_file = "/opt/vendor/producer.cti"\n'


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(os.environ):
        if name.startswith("CELLCTL_") and name != "CELLCTL_CHROMIUM":
            monkeypatch.delenv(name)


@pytest.fixture
def existing_db(tmp_path: Path) -> Path:
    from cellctl.persistence.db import make_engine, upgrade

    path = tmp_path / "results.sqlite"
    engine = make_engine(f"sqlite:///{path}")
    upgrade(engine)
    engine.dispose()
    return path


def config(tmp_path: Path, db: Path, body: str) -> Path:
    path = tmp_path / "cell.toml"
    path.write_text(f'db_url = "sqlite:///{db}"\n' + body, encoding="utf-8")
    return path


def bad_program(tmp_path: Path) -> tuple[Path, int]:
    lines = PROGRAM.split("\n")
    i = next(k for k, line in enumerate(lines) if line.startswith("monte_carlo_samples"))
    lines[i] = "monte_carlo_samples = 3"
    path = tmp_path / "bad.toml"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path, i + 1


def calibration_file(
    tmp_path: Path, name: str, *, sensor: object = None, corrupt: bool = False
) -> Path:
    doc = copy.deepcopy(CAL)
    if sensor is not None:
        doc["sensor"] = sensor
    doc["checksum"]["value"] = document_checksum(doc)
    if corrupt:
        doc["gantry"]["parameters"]["k_z"] = 2.0
    path = tmp_path / name
    path.write_text(json.dumps(doc), encoding="utf-8")
    return path


def cases(tmp_path: Path) -> list[tuple[str, str, tuple[str, ...]]]:
    program, line = bad_program(tmp_path)
    corrupt = calibration_file(tmp_path, "corrupt.json", corrupt=True)
    plain = calibration_file(tmp_path, "plain.json")
    bad_sensor = calibration_file(
        tmp_path, "bad_sensor.json", sensor={"format": "cellctl-sensor", "version": 1}
    )
    return [
        ("toml-syntax", "port = [8000\n", ("cannot read settings", "cell.toml")),
        ("unknown-setting", "colour = 'red'\n", ("unsafe or invalid settings in", "colour")),
        ("bad-value", "port = 70000\n", ("port", "less than or equal to 65535")),
        (
            "bad-program",
            f'program = "{program}"\n',
            (f"{program}, line {line}", "defaults.monte_carlo_samples: must be >= 10"),
        ),
        (
            "missing-program",
            f'program = "{tmp_path}/none.toml"\n',
            ("none.toml", "cannot read file"),
        ),
        (
            "corrupt-calibration",
            f'calibration = "{corrupt}"\n',
            (str(corrupt), "checksum mismatch"),
        ),
        (
            "sweep-without-sensor",
            f'calibration = "{plain}"\nmeasurement = "sweep"\n{CAMERA}',
            ("plain.json", "has no 'sensor' section"),
        ),
        (
            "sweep-bad-sensor",
            f'calibration = "{bad_sensor}"\nmeasurement = "sweep"\n{CAMERA}',
            (str(bad_sensor), "sensor is missing 'design'"),
        ),
        ("simulation-flag", "simulation = true\n", ("use `cellctl sim`",)),
    ]


CASE_IDS = [
    "toml-syntax",
    "unknown-setting",
    "bad-value",
    "bad-program",
    "missing-program",
    "corrupt-calibration",
    "sweep-without-sensor",
    "sweep-bad-sensor",
    "simulation-flag",
]


@pytest.mark.parametrize("case", CASE_IDS)
@pytest.mark.parametrize("db_exists", [False, True], ids=["no-db", "existing-db"])
def test_serve_refuses_to_start_and_leaves_the_database(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    existing_db: Path,
    case: str,
    db_exists: bool,
) -> None:
    body, needles = next((b, n) for c, b, n in cases(tmp_path) if c == case)
    db = existing_db if db_exists else tmp_path / "fresh.sqlite"
    before = sqlite_fingerprint(db) if db_exists else None
    cfg = config(tmp_path, db, body)
    cfg_state = FileState.of(cfg)
    run = run_cli(capsys, ["serve", "--config", str(cfg)])
    assert_bad_input(run, *needles, prefix="cellctl serve: error: ")
    if db_exists:
        assert sqlite_fingerprint(db) == before, "no migration, no row"
    else:
        assert not db.exists(), "no database created"
        assert not Path(f"{db}-wal").exists()
    assert FileState.of(cfg) == cfg_state


def test_serve_process_exits_2_with_one_line(tmp_path: Path, existing_db: Path) -> None:
    """The same as a real process: exit status 2, one stderr line, no traceback, no stdout."""
    program, line = bad_program(tmp_path)
    cfg = config(tmp_path, existing_db, f'program = "{program}"\n')
    before = sqlite_fingerprint(existing_db)
    env = {k: v for k, v in os.environ.items() if not k.startswith("CELLCTL_")}
    proc = subprocess.run(
        [sys.executable, "-m", "cellctl", "serve", "--config", str(cfg)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        env=env,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith(f"cellctl serve: error: {program}, line {line}: ")
    assert sqlite_fingerprint(existing_db) == before


def test_sim_refuses_a_bad_program_before_touching_anything(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    program, line = bad_program(tmp_path)
    monkeypatch.setenv("CELLCTL_PROGRAM", str(program))
    db = tmp_path / "sim.sqlite"
    run = run_cli(capsys, ["sim", "--port", "0", "--db", str(db)])
    assert_bad_input(run, f"{program}, line {line}", prefix="cellctl sim: error: ")
    assert not db.exists()
