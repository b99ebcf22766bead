"""Part programs: which features a part has, their nominals, tolerances and measurement poses.

A part program is a TOML file (parsed with :mod:`tomllib`) validated strictly: unknown keys,
missing fields, wrong types, negative tolerances, duplicate ids and lower-arm features without
exactly three poses are refused with :class:`~cellctl.errors.PartProgramError` naming the key
(and the line, where it can be located in the text). Layout (see ``docs/evaluation.md``)::

    name = "front-chassis"
    version = "1"
    [defaults]                       # all optional
    fit_method = "simplex"           # kabsch | simplex | minimax
    uncertain_policy = "reject"      # reject | accept
    coverage_factor = 2.0
    monte_carlo_samples = 2000
    monte_carlo_seed = 14253
    [[features]]
    id = "P1"
    kind = "flange_point"            # used by the best fit
    nominal_mm = [438.0, 318.0, -3.0]          # design frame
    tolerance_mm = [0.5, 0.5, 0.5]             # symmetric +-, per axis
    gantry_pose = { x_mm = 1187.967, y_mm = 386.976, z_mm = 393.078, r_deg = 0.0 }
    [[features]]
    id = "P5"
    kind = "lower_arm_point"         # circle through three poses, cut by z = plane_z_mm
    nominal_mm = [-15.3, -723.9, -78.2]
    tolerance_mm = [1.0, 1.0, 1.0]
    plane_z_mm = -78.2
    [[features.poses]]               # exactly three
    id = "P5.1"                      # the id in the measurement file
    scara_pose = "P5.1"              # named SCARA pose that presents the lower arm
    gantry_pose = { x_mm = 734.206, y_mm = 1428.692, z_mm = 468.118, r_deg = 0.0 }

Nominals are in the design (part) frame; gantry poses are axis targets in the cell frame (mm, deg).
"""

from __future__ import annotations

import hashlib
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal, cast, get_args

import numpy as np
from numpy.typing import NDArray

from cellctl.errors import PartProgramError
from cellctl.evaluation.measurements import FEATURE_ID_PATTERN

FeatureKind = Literal["flange_point", "lower_arm_point"]
FitMethodName = Literal["kabsch", "simplex", "minimax"]
UncertainPolicyName = Literal["reject", "accept"]

FIT_METHODS: tuple[str, ...] = get_args(FitMethodName)
UNCERTAIN_POLICIES: tuple[str, ...] = get_args(UncertainPolicyName)
FEATURE_KINDS: tuple[str, ...] = get_args(FeatureKind)
BUNDLED_PROGRAM = "front-chassis"
POSES_PER_LOWER_ARM = 3
# A rigid best fit needs at least three non-collinear points.
MIN_FLANGE_POINTS = 3
MIN_MONTE_CARLO_SAMPLES = 10

KeyPath = tuple[str | int, ...]
# Keys written as arrays of tables ([[features]], [[features.poses]]), for locating lines.
_ARRAY_TABLES = frozenset({"features", "poses"})


@dataclass(frozen=True)
class GantryPose:
    """A gantry target in the cell frame: axis positions in mm, R axis in degrees."""

    x_mm: float
    y_mm: float
    z_mm: float
    r_deg: float = 0.0


@dataclass(frozen=True)
class LowerArmPose:
    """One of the three positions the SCARA presents a lower arm in."""

    id: str  # id of the reading in the measurement file, e.g. "P5.1"
    scara_pose: str  # named SCARA pose
    gantry_pose: GantryPose | None


@dataclass(frozen=True)
class FeatureSpec:
    """One feature: nominal and symmetric tolerance per axis, in the design frame (mm)."""

    id: str
    kind: FeatureKind
    nominal_mm: NDArray[np.float64]
    tolerance_mm: NDArray[np.float64]
    gantry_pose: GantryPose | None = None  # flange points
    poses: tuple[LowerArmPose, ...] = ()  # lower-arm points: exactly three
    plane_z_mm: float | None = None  # lower-arm points

    @property
    def measurement_ids(self) -> tuple[str, ...]:
        """Ids this feature needs in the measurement file."""
        if self.kind == "lower_arm_point":
            return tuple(pose.id for pose in self.poses)
        return (self.id,)


@dataclass(frozen=True)
class ProgramDefaults:
    """Evaluation defaults a program carries (the CLI may override them)."""

    fit_method: FitMethodName = "simplex"
    uncertain_policy: UncertainPolicyName = "reject"
    coverage_factor: float = 2.0
    monte_carlo_samples: int = 2000
    monte_carlo_seed: int = 14253


@dataclass(frozen=True)
class PartProgram:
    """A validated part program."""

    name: str
    version: str
    features: tuple[FeatureSpec, ...]
    defaults: ProgramDefaults = field(default_factory=ProgramDefaults)
    description: str = ""
    source: str = ""  # path or "bundled:<name>"
    sha256: str = ""  # of the TOML bytes, so a result names the exact program

    @property
    def flange_features(self) -> tuple[FeatureSpec, ...]:
        return tuple(f for f in self.features if f.kind == "flange_point")

    @property
    def lower_arm_features(self) -> tuple[FeatureSpec, ...]:
        return tuple(f for f in self.features if f.kind == "lower_arm_point")

    @property
    def measurement_ids(self) -> tuple[str, ...]:
        """Every id a measurement file for this program must hold, in program order."""
        return tuple(mid for f in self.features for mid in f.measurement_ids)

    def feature(self, feature_id: str) -> FeatureSpec:
        for f in self.features:
            if f.id == feature_id:
                return f
        raise KeyError(feature_id)


# --------------------------------------------------------------------------- loading


def bundled_programs() -> tuple[str, ...]:
    """Names of the programs shipped in ``cellctl/data/programs``."""
    root = resources.files("cellctl") / "data" / "programs"
    return tuple(sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml")))


def load_program(path_or_name: str | Path = BUNDLED_PROGRAM) -> PartProgram:
    """Load and validate a part program from a path or a bundled name (``"front-chassis"``).

    A string without a path separator and without the ``.toml`` suffix that is not an existing
    file is taken as a bundled name.
    """
    text_path = str(path_or_name)
    is_name = (
        isinstance(path_or_name, str)
        and "/" not in text_path
        and "\\" not in text_path
        and not text_path.endswith(".toml")
        and not Path(text_path).exists()
    )
    if is_name:
        if text_path not in bundled_programs():
            raise PartProgramError(
                f"no such part program file or bundled program {text_path!r} "
                f"(bundled: {', '.join(bundled_programs())})"
            )
        resource = resources.files("cellctl") / "data" / "programs" / f"{text_path}.toml"
        data = resource.read_bytes()
        source = f"bundled:{text_path}"
    else:
        try:
            data = Path(path_or_name).read_bytes()
        except OSError as exc:
            raise PartProgramError(
                f"cannot read file: {exc.strerror or exc}",
                path=text_path,
            ) from exc
        source = text_path
    return parse_program(data, source)


_TOML_LINE = re.compile(r"at line (\d+)")


def parse_program(data: bytes, source: str) -> PartProgram:
    """Parse and validate TOML bytes; ``source`` names the file in error messages."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise PartProgramError("not UTF-8 text", path=source) from exc
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        match = _TOML_LINE.search(str(exc))
        raise PartProgramError(
            f"not valid TOML: {exc}",
            path=source,
            line=int(match.group(1)) if match else None,
        ) from exc
    validator = _Validator(text, source)
    program = validator.program(doc)
    return PartProgram(
        name=program.name,
        version=program.version,
        features=program.features,
        defaults=program.defaults,
        description=program.description,
        source=source,
        sha256=hashlib.sha256(data).hexdigest(),
    )


# --------------------------------------------------------------------------- validation


def _key_text(path: KeyPath) -> str:
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else part)
    return out or "(top level)"


class _Validator:
    """Checks a parsed TOML document and names the offending key (and line when found)."""

    def __init__(self, text: str, source: str):
        self.lines = text.splitlines()
        self.source = source

    # -- errors

    def fail(self, path: KeyPath, message: str) -> PartProgramError:
        return PartProgramError(
            f"{_key_text(path)}: {message}",
            path=self.source,
            line=self.locate(path),
        )

    def locate(self, path: KeyPath) -> int | None:
        """Best-effort line of ``path`` in the usual layout (one ``[[features]]`` block each)."""
        want: list[tuple[str, int]] = []
        i = 0
        while i + 1 < len(path) and path[i] in _ARRAY_TABLES and isinstance(path[i + 1], int):
            want.append((str(path[i]), int(path[i + 1])))
            i += 2
        rest = [p for p in path[i:] if isinstance(p, str)]
        if not want and len(rest) >= 2:
            want, rest = [(rest[0], -1)], rest[1:]  # a plain [table] such as [defaults]
        key = rest[0] if rest else None
        target = tuple(want)

        header = re.compile(r"^\s*(\[\[?)\s*([A-Za-z0-9_.\-]+)\s*\]")
        counters: dict[str, int] = {}
        current: tuple[tuple[str, int], ...] = ()
        block: int | None = 1 if not target else None
        for number, line in enumerate(self.lines, start=1):
            match = header.match(line)
            if match:
                if block is not None and current == target and key is not None:
                    return block  # the key is not written in its block: name the block
                parts = match.group(2).split(".")
                if match.group(1) == "[[":
                    name = match.group(2)
                    counters[name] = counters.get(name, -1) + 1
                    for deeper in [n for n in counters if n.startswith(name + ".")]:
                        del counters[deeper]
                    current = tuple(
                        (part, counters.get(".".join(parts[: k + 1]), 0))
                        for k, part in enumerate(parts)
                    )
                else:
                    current = tuple((part, -1) for part in parts)
                if current == target:
                    block = number
                    if key is None:
                        return number
                continue
            if (
                key is not None
                and current == target
                and re.match(rf"^\s*{re.escape(key)}\s*=", line)
            ):
                return number
        return block

    # -- primitives

    def table(self, value: Any, path: KeyPath) -> Mapping[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(path, f"must be a table, got {type(value).__name__}")
        return value

    def keys(
        self,
        table: Mapping[str, Any],
        path: KeyPath,
        required: Sequence[str],
        optional: Sequence[str] = (),
    ) -> None:
        for key in table:
            if key not in required and key not in optional:
                allowed = ", ".join([*required, *optional])
                raise self.fail((*path, key), f"unknown key (allowed here: {allowed})")
        for key in required:
            if key not in table:
                raise self.fail((*path, key), "missing")

    def string(self, value: Any, path: KeyPath, choices: Sequence[str] | None = None) -> str:
        if not isinstance(value, str):
            raise self.fail(path, f"must be a string, got {type(value).__name__}")
        if choices is not None and value not in choices:
            raise self.fail(path, f"must be one of {', '.join(choices)}, got {value!r}")
        return value

    def identifier(self, value: Any, path: KeyPath) -> str:
        text = self.string(value, path)
        if not FEATURE_ID_PATTERN.fullmatch(text):
            raise self.fail(path, f"invalid id {text!r} (letters, digits, '.', '_', '-')")
        return text

    def number(self, value: Any, path: KeyPath) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(path, f"must be a number, got {type(value).__name__}")
        result = float(value)
        if not math.isfinite(result):
            raise self.fail(path, f"must be finite, got {value!r}")
        return result

    def integer(self, value: Any, path: KeyPath, minimum: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(path, f"must be an integer, got {type(value).__name__}")
        if value < minimum:
            raise self.fail(path, f"must be >= {minimum}, got {value}")
        return value

    def vector3(
        self, value: Any, path: KeyPath, *, nonnegative: bool = False
    ) -> NDArray[np.float64]:
        if not isinstance(value, list) or len(value) != 3:
            raise self.fail(path, "must be an array of three numbers [x, y, z]")
        out = np.array([self.number(v, (*path, i)) for i, v in enumerate(value)])
        if nonnegative:
            for i, v in enumerate(out):
                if v < 0:
                    raise self.fail((*path, i), f"tolerance must be >= 0, got {v}")
        out.setflags(write=False)
        return out

    # -- structure

    def program(self, doc: Mapping[str, Any]) -> PartProgram:
        self.keys(doc, (), ("name", "version", "features"), ("description", "defaults"))
        name = self.string(doc["name"], ("name",))
        if not name.strip():
            raise self.fail(("name",), "must not be empty")
        version_raw = doc["version"]
        if isinstance(version_raw, bool) or not isinstance(version_raw, str | int):
            raise self.fail(("version",), "must be a string or an integer")
        if not str(version_raw).strip():
            raise self.fail(("version",), "must not be empty")
        description = self.string(doc.get("description", ""), ("description",))
        defaults = self.defaults(doc.get("defaults", {}))
        features_raw = doc["features"]
        if not isinstance(features_raw, list) or not features_raw:
            raise self.fail(("features",), "must be a non-empty array of tables [[features]]")
        features = tuple(self.feature(f, ("features", i)) for i, f in enumerate(features_raw))
        self.check_ids(features)
        return PartProgram(
            name=name,
            version=str(version_raw),
            features=features,
            defaults=defaults,
            description=description,
        )

    def defaults(self, raw: Any) -> ProgramDefaults:
        path: KeyPath = ("defaults",)
        table = self.table(raw, path)
        base = ProgramDefaults()
        self.keys(
            table,
            path,
            (),
            (
                "fit_method",
                "uncertain_policy",
                "coverage_factor",
                "monte_carlo_samples",
                "monte_carlo_seed",
            ),
        )
        fit = self.string(
            table.get("fit_method", base.fit_method), (*path, "fit_method"), FIT_METHODS
        )
        policy = self.string(
            table.get("uncertain_policy", base.uncertain_policy),
            (*path, "uncertain_policy"),
            UNCERTAIN_POLICIES,
        )
        k = self.number(
            table.get("coverage_factor", base.coverage_factor), (*path, "coverage_factor")
        )
        if k <= 0:
            raise self.fail((*path, "coverage_factor"), f"must be > 0, got {k}")
        samples = self.integer(
            table.get("monte_carlo_samples", base.monte_carlo_samples),
            (*path, "monte_carlo_samples"),
            MIN_MONTE_CARLO_SAMPLES,
        )
        seed = self.integer(
            table.get("monte_carlo_seed", base.monte_carlo_seed), (*path, "monte_carlo_seed"), 0
        )
        return ProgramDefaults(
            fit_method=cast(FitMethodName, fit),
            uncertain_policy=cast(UncertainPolicyName, policy),
            coverage_factor=k,
            monte_carlo_samples=samples,
            monte_carlo_seed=seed,
        )

    def gantry_pose(self, raw: Any, path: KeyPath) -> GantryPose:
        table = self.table(raw, path)
        self.keys(table, path, ("x_mm", "y_mm", "z_mm"), ("r_deg",))
        return GantryPose(
            x_mm=self.number(table["x_mm"], (*path, "x_mm")),
            y_mm=self.number(table["y_mm"], (*path, "y_mm")),
            z_mm=self.number(table["z_mm"], (*path, "z_mm")),
            r_deg=self.number(table.get("r_deg", 0.0), (*path, "r_deg")),
        )

    def feature(self, raw: Any, path: KeyPath) -> FeatureSpec:
        table = self.table(raw, path)
        common = ("id", "kind", "nominal_mm", "tolerance_mm")
        if "kind" not in table:
            raise self.fail((*path, "kind"), f"missing (one of {', '.join(FEATURE_KINDS)})")
        kind = self.string(table["kind"], (*path, "kind"), FEATURE_KINDS)
        if kind == "flange_point":
            self.keys(table, path, common, ("gantry_pose",))
        else:
            self.keys(table, path, (*common, "plane_z_mm", "poses"))
        feature_id = self.identifier(table["id"], (*path, "id"))
        nominal = self.vector3(table["nominal_mm"], (*path, "nominal_mm"))
        tolerance = self.vector3(table["tolerance_mm"], (*path, "tolerance_mm"), nonnegative=True)
        if kind == "flange_point":
            pose = None
            if "gantry_pose" in table:
                pose = self.gantry_pose(table["gantry_pose"], (*path, "gantry_pose"))
            return FeatureSpec(
                id=feature_id,
                kind="flange_point",
                nominal_mm=nominal,
                tolerance_mm=tolerance,
                gantry_pose=pose,
            )
        plane_z = self.number(table["plane_z_mm"], (*path, "plane_z_mm"))
        poses_raw = table["poses"]
        if not isinstance(poses_raw, list) or len(poses_raw) != POSES_PER_LOWER_ARM:
            count = len(poses_raw) if isinstance(poses_raw, list) else "no array"
            raise self.fail(
                (*path, "poses"),
                f"a lower-arm feature needs exactly {POSES_PER_LOWER_ARM} poses "
                f"[[features.poses]], got {count}",
            )
        poses = tuple(self.pose(p, (*path, "poses", j)) for j, p in enumerate(poses_raw))
        return FeatureSpec(
            id=feature_id,
            kind="lower_arm_point",
            nominal_mm=nominal,
            tolerance_mm=tolerance,
            poses=poses,
            plane_z_mm=plane_z,
        )

    def pose(self, raw: Any, path: KeyPath) -> LowerArmPose:
        table = self.table(raw, path)
        self.keys(table, path, ("id", "scara_pose"), ("gantry_pose",))
        gantry = None
        if "gantry_pose" in table:
            gantry = self.gantry_pose(table["gantry_pose"], (*path, "gantry_pose"))
        scara = self.string(table["scara_pose"], (*path, "scara_pose"))
        if not scara.strip():
            raise self.fail((*path, "scara_pose"), "must not be empty")
        return LowerArmPose(
            id=self.identifier(table["id"], (*path, "id")),
            scara_pose=scara,
            gantry_pose=gantry,
        )

    def check_ids(self, features: Sequence[FeatureSpec]) -> None:
        seen: dict[str, KeyPath] = {}
        for i, f in enumerate(features):
            entries: list[tuple[str, KeyPath]] = [(f.id, ("features", i, "id"))]
            if f.kind == "lower_arm_point":
                entries += [
                    (p.id, ("features", i, "poses", j, "id")) for j, p in enumerate(f.poses)
                ]
            for ident, path in entries:
                if ident in seen:
                    raise self.fail(
                        path,
                        f"duplicate id {ident!r} (also at {_key_text(seen[ident])})",
                    )
                seen[ident] = path
        flanges = [f for f in features if f.kind == "flange_point"]
        if len(flanges) < MIN_FLANGE_POINTS:
            raise self.fail(
                ("features",),
                f"a best fit needs at least {MIN_FLANGE_POINTS} flange_point features, "
                f"got {len(flanges)}",
            )
        # Collinear (or coincident) nominals leave the rotation about their line free: every
        # best fit would then be arbitrary, so the program is refused, not the part.
        nominals = np.array([f.nominal_mm for f in flanges])
        spread = np.linalg.svd(nominals - nominals.mean(axis=0), compute_uv=False)
        if spread[1] <= 1e-6 * spread[0] + 1e-9:
            raise self.fail(
                ("features",),
                "the flange_point nominals "
                f"({', '.join(f.id for f in flanges)}) are collinear: they do not fix a best "
                "fit (need three points not on one line)",
            )
