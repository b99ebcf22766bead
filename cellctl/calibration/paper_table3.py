"""Build the bundled calibration ``paper-table3`` from the paper's Table 3.

The numbers are read from ``cellctl/data/paper/table3_parameters.csv`` (the transcription of
the paper); :func:`build` is deterministic, so a test regenerates it and compares with the
shipped ``cellctl/data/calibrations/paper-table3.json``. Regenerate the file with::

    python -m cellctl.calibration.paper_table3
"""

from __future__ import annotations

import csv
import io
import sys
from importlib import resources
from pathlib import Path

from cellctl.calibration.calfile import Calibration, _with_checksum, save_calibration
from cellctl.errors import CalibrationError
from cellctl.geometry.gantry_model import PARAMETER_NAMES, GantryParameters

NAME = "paper-table3"
CREATED_AT = "2026-12-13T00:00:00Z"
"""Fixed timestamp (when the bundled file was generated), so :func:`build` is reproducible."""

ASSUMED_SENSOR_NOISE_MM = 0.02
"""The paper states no sensor noise; this is an assumption (the default of calibrate_gantry)."""

CITATION = (
    "Dunin Barkovski, Samuel, Yang: Compensation of Installation Errors in a Laser "
    "Vision System and Dimensional Inspection of Automobile Chassis, Table 3"
)

NOTES: tuple[str, ...] = (
    "Ball-screw row of Table 3 is scrambled in the text; the printed order 1.000232, 0.999656, "
    "1.000137, 0.999828 is taken as k_x1, k_x2, k_y, k_z.",
    "theta and psi are the angles of rail X2 and of the Z ram to the cell axes X, Y, Z. The "
    "free parameters are cos(theta_y), cos(theta_z) = sqrt(1 - cos^2 theta_x - cos^2 theta_y) "
    "(eq. 1), cos(psi_x), cos(psi_y); psi_z follows from eq. 6. Printed theta_z 89.997580 deg "
    "vs eq. 1 89.997576 deg, printed psi_z 0.385410 deg vs eq. 6 0.385409 deg: consistent "
    "to the printed rounding.",
    "Eq. 7 is garbled; the model uses the geometry's vector form p = B + Z' w - S_z e_z with "
    "w = (cos psi_x, cos psi_y, cos psi_z) (docs/gantry-model.md). A reading circulating with "
    "the x term as B_x - Z' cos psi_x matches the printed Table 6 slightly better; the angles "
    "are kept as printed.",
    "The paper publishes no uncertainties or covariance: standard_uncertainty and covariance "
    "are null.",
    "sensor_noise_mm = 0.02 is an assumption; the paper gives no sensor noise.",
    "The paper's golden-sample raw readings are not published (Table 2 is after "
    "transformation), so no residuals are available.",
    "With unknown part placements, s_y, s_z, h_y, cos_theta_y and one combination of h_z and "
    "cos_psi_y move the compensated points (to first order) only rigidly: golden-sample data "
    "cannot identify them, so the printed S_y, S_z are whatever the search drew.",
)


def _read_table3() -> dict[str, list[float]]:
    text = (resources.files("cellctl") / "data" / "paper" / "table3_parameters.csv").read_text(
        encoding="utf-8"
    )
    rows: dict[str, list[float]] = {}
    for rec in csv.DictReader(io.StringIO(text)):
        values = [rec["x"], rec["y"], rec["z"]]
        if rec["parameter"] == "ball_screw_printed_order":
            # The fourth printed value sits in the note column ("0.999828 (fourth value; ...)").
            values.append(rec["note"].split()[0])
        rows[rec["parameter"]] = [float(v) for v in values if v not in ("", None)]
    for key, n in (
        ("h_mm", 3),
        ("theta_deg", 3),
        ("psi_deg", 3),
        ("s_mm", 2),
        ("ball_screw_printed_order", 4),
    ):
        if len(rows.get(key, [])) != n:
            raise CalibrationError(f"table3_parameters.csv: row {key!r} needs {n} values")
    return rows


def _table2() -> list[dict[str, object]]:
    text = (resources.files("cellctl") / "data" / "paper" / "table2_golden.csv").read_text(
        encoding="utf-8"
    )
    out: list[dict[str, object]] = []
    for rec in csv.DictReader(io.StringIO(text)):
        out.append(
            {
                "id": rec["feature"],
                "cmm_mm": [float(rec[f"cmm_{a}"]) for a in "xyz"],
                "laser_after_transformation_mm": [float(rec[f"laser_{a}"]) for a in "xyz"],
            }
        )
    return out


def paper_parameters() -> GantryParameters:
    """Table 3 as :class:`GantryParameters` (interpretations in :data:`NOTES`)."""
    t = _read_table3()
    return GantryParameters.from_paper_angles(
        t["h_mm"],
        t["theta_deg"][:2],
        t["psi_deg"][:2],
        t["s_mm"][0],
        t["s_mm"][1],
        t["ball_screw_printed_order"],
    )


def build() -> Calibration:
    """The ``paper-table3`` calibration (deterministic)."""
    t = _read_table3()
    params = paper_parameters()
    source = {
        "paper": CITATION,
        "table3_printed": {
            "h_mm": t["h_mm"],
            "theta_deg": t["theta_deg"],
            "psi_deg": t["psi_deg"],
            "s_y_mm": t["s_mm"][0],
            "s_z_mm": t["s_mm"][1],
            "ball_screw_printed_order": t["ball_screw_printed_order"],
        },
        "golden_sample_table2": _table2(),
        "placements": [],
        "residuals_before_mm": None,
        "residuals_after_mm": None,
        "notes": list(NOTES),
    }
    cal = Calibration(
        name=NAME,
        created_at=CREATED_AT,
        gantry=params,
        covariance=None,
        standard_uncertainty=dict.fromkeys(PARAMETER_NAMES),
        sensor_noise_mm=ASSUMED_SENSOR_NOISE_MM,
        method="paper-monte-carlo",
        source=source,
    )
    return _with_checksum(cal)


def bundled_path() -> Path:
    """Where the bundled file lives in a source checkout."""
    return Path(__file__).resolve().parent.parent / "data" / "calibrations" / f"{NAME}.json"


def main(argv: list[str] | None = None) -> int:
    """Write the bundled file (or to the path given as the only argument)."""
    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0]) if args else bundled_path()
    save_calibration(build(), out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
