"""The command-line entry points that take files, fed bad files: `cellctl calibrate`,
`cellctl evaluate` (via $CELLCTL_CALIBRATION), `cellctl results export`.

Each exits 2 with one line on stderr naming the file (and line) and what is wrong, prints
nothing on stdout, and leaves every file as it was: an existing `--out` calibration keeps its
bytes and modification time (the new one is written to a temporary file and renamed into place
only when complete), no temporary file is left behind."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellctl.calibration.calfile import load_calibration, save_calibration
from cellctl.cli import CALIBRATION_ENV
from cellctl.evaluation.measurements import write_point_csv
from drivers.sim.world import Load, World
from drivers.sim.world import Placement as WorldPlacement
from tests.badinput.conftest import FileState, assert_bad_input, run_cli, sqlite_fingerprint


@pytest.fixture(scope="module")
def golden(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Path]]:
    """Three golden-sample placements measured in a simulated cell and their reference."""
    d = tmp_path_factory.mktemp("golden")
    world = World(seed=11, sensor_noise_mm=0.01)
    rng = np.random.default_rng(5)
    nominal = WorldPlacement.nominal_fixture()
    reference = d / "reference.csv"
    write_point_csv(reference, world.golden.reference_mm())
    raws = []
    for i, (dx, dy, rz) in enumerate([(0, 0, 0), (250, 150, 8), (-250, -150, -8)]):
        placement = WorldPlacement(
            Rotation.from_euler("z", rz, degrees=True) * nominal.rotation,
            nominal.translation_mm + np.array([dx, dy, 0.0]),
        )
        path = d / f"golden{i}.csv"
        World.write_raw_csv(path, world.raw_measurements(Load(world.golden, placement), rng))
        raws.append(path)
    return reference, raws


def calibrate_args(reference: Path, raws: list[Path]) -> list[str]:
    args = ["calibrate", str(raws[0]), "--reference", str(reference)]
    for raw in raws[1:]:
        args += ["--golden", str(raw), "--reference", str(reference)]
    return args


@pytest.fixture
def existing_out(tmp_path: Path) -> Path:
    """The installation's current calibration, which a failed calibrate must not touch."""
    out = tmp_path / "active.json"
    save_calibration(load_calibration("paper-table3"), out)
    os.utime(out, ns=(1_000_000_000, 1_000_000_000))  # an old mtime: any write would show
    return out


def damaged_copy(src: Path, dst: Path, old: str, new: str) -> Path:
    text = src.read_text(encoding="utf-8")
    assert old in text
    dst.write_text(text.replace(old, new, 1), encoding="utf-8")
    return dst


def test_calibrate_with_bad_inputs_leaves_the_existing_calibration(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    golden: tuple[Path, list[Path]],
    existing_out: Path,
) -> None:
    reference, raws = golden
    before = FileState.of(existing_out)
    cases: list[tuple[list[str], tuple[str, ...]]] = []
    # A NaN in a golden file (its third line): names the file and the line.
    x_cell = raws[1].read_text().splitlines()[2].split(",")[1]
    bad_raw = damaged_copy(raws[1], tmp_path / "g_nan.csv", f",{x_cell},", ",nan,")
    cases.append(
        (
            calibrate_args(reference, [raws[0], bad_raw]),
            (f"{bad_raw}, line 3: ", "is not a finite number"),
        )
    )
    # A reference lacking an id the golden file has.
    short = tmp_path / "short_ref.csv"
    short.write_text("\n".join(reference.read_text().splitlines()[:-2]) + "\n")
    cases.append((calibrate_args(short, raws), (f"{short}", "missing feature")))
    # A corrupt prior.
    prior = damaged_copy(existing_out, tmp_path / "prior.json", '"k_x1": ', '"k_x1": 1e-3 + ')
    cases.append(
        ([*calibrate_args(reference, raws), "--prior", str(prior)], (f"{prior}", "not valid JSON"))
    )
    # A parameter name that does not exist.
    cases.append(([*calibrate_args(reference, raws), "--fix", "k_q"], ("k_q",)))
    # Pairs that do not match.
    cases.append(
        (
            ["calibrate", str(raws[0]), "--golden", str(raws[1]), "--reference", str(reference)],
            ("needs its --reference",),
        )
    )
    for argv, needles in cases:
        run = run_cli(capsys, [*argv, "--out", str(existing_out)])
        assert_bad_input(run, *needles)
        assert FileState.of(existing_out) == before, argv
    assert sorted(p.name for p in existing_out.parent.iterdir() if p.name.startswith(".")) == []


def test_calibrate_cannot_write_out(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], golden: tuple[Path, list[Path]]
) -> None:
    reference, raws = golden
    directory = tmp_path / "out-is-a-dir.json"
    directory.mkdir()
    (directory / "keep").write_text("x")
    run = run_cli(capsys, [*calibrate_args(reference, raws), "--out", str(directory)])
    assert_bad_input(run, f"{directory}: cannot write calibration: ")
    assert (directory / "keep").read_text() == "x"
    run = run_cli(
        capsys, [*calibrate_args(reference, raws), "--out", str(tmp_path / "no" / "c.json")]
    )
    assert_bad_input(run, "cannot write calibration: No such file or directory")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out-is-a-dir.json"], (
        "no temporary file left"
    )


def test_a_successful_calibrate_replaces_the_file_whole(
    capsys: pytest.CaptureFixture[str], golden: tuple[Path, list[Path]], existing_out: Path
) -> None:
    reference, raws = golden
    inode = existing_out.stat().st_ino
    run = run_cli(capsys, [*calibrate_args(reference, raws), "--out", str(existing_out), "--json"])
    assert run.code == 0, run.err
    assert existing_out.stat().st_ino != inode, "renamed into place, not rewritten in place"
    assert load_calibration(existing_out).name == "active"
    umask = os.umask(0o022)
    os.umask(umask)
    assert existing_out.stat().st_mode & 0o777 == 0o666 & ~umask, "the umask's permissions"


def test_bad_active_calibration_from_the_environment(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    bad = tmp_path / "active.json"
    bad.write_text('{"format": "cellctl-calibration", "version": 1}', encoding="utf-8")
    monkeypatch.setenv(CALIBRATION_ENV, str(bad))
    before = FileState.of(bad)
    run = run_cli(capsys, ["evaluate", "--paper", "--json"])
    assert_bad_input(run, f"{bad}: the calibration file is missing 'checksum'")
    assert FileState.of(bad) == before


def test_results_export_bad_databases(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    garbage = tmp_path / "garbage.sqlite"
    garbage.write_bytes(b"this is not a database" * 10)
    for db, needle in [
        (tmp_path / "absent.sqlite", "no SQLite database at"),
        (garbage, "not a SQLite database"),
    ]:
        before = FileState.of(db)
        run = run_cli(capsys, ["results", "export", "--since", "2026-01-01", "--db", str(db)])
        assert_bad_input(run, needle)
        assert FileState.of(db) == before, "export is read-only, also on bad input"
    assert not (tmp_path / "absent.sqlite").exists()


def test_results_export_empty_file_is_not_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    empty = tmp_path / "empty.sqlite"
    empty.write_bytes(b"")
    before = FileState.of(empty)
    run = run_cli(capsys, ["results", "export", "--since", "2026-01-01", "--db", str(empty)])
    assert_bad_input(run, "is an empty file")
    assert FileState.of(empty) == before


@pytest.fixture
def migrated_db(tmp_path: Path) -> Path:
    from cellctl.persistence.db import make_engine, upgrade

    path = tmp_path / "results.sqlite"
    engine = make_engine(f"sqlite:///{path}")
    upgrade(engine)
    engine.dispose()
    return path


def test_results_export_unwritable_out(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], migrated_db: Path
) -> None:
    before = sqlite_fingerprint(migrated_db)
    out = tmp_path / "no-dir" / "x.csv"
    run = run_cli(
        capsys,
        ["results", "export", "--since", "2026-01-01", "--db", str(migrated_db), "--out", str(out)],
    )
    assert sqlite_fingerprint(migrated_db) == before
    assert_bad_input(run, str(out))
