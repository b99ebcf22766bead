"""Golden-sample runs: history, drift baseline and activated calibrations survive a restart.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-13

A frozen copy of ``golden_runs`` in cellctl/persistence/tables.py at this revision (later
revisions alter it; this file never changes). ``sa.DateTime(timezone=True)`` is the storage of
``UTCDateTime``.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

_TS = sa.DateTime(timezone=True)
_OPEN = "state IN ('queued', 'running')"


def upgrade() -> None:
    op.create_table(
        "golden_runs",
        sa.Column("golden_cycle_id", sa.String(64), nullable=False),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("requested_by_role", sa.String(32), nullable=False),
        sa.Column("requested_by_name", sa.String(200), nullable=False),
        sa.Column("requested_at", _TS, nullable=False),
        sa.Column("started_at", _TS, nullable=True),
        sa.Column("finished_at", _TS, nullable=True),
        sa.Column("fault_code", sa.Integer, nullable=False, server_default="0"),
        sa.Column("fault_text", sa.Text, nullable=False),
        sa.Column("drift_limit_mm", sa.Float, nullable=False),
        sa.Column("reference_mm", sa.JSON, nullable=True),
        sa.Column("raw_measurements", sa.JSON, nullable=True),
        sa.Column("active", sa.JSON, nullable=True),
        sa.Column("proposed", sa.JSON, nullable=True),
        sa.Column("proposed_document", sa.JSON, nullable=True),
        sa.Column("calibration_error", sa.Text, nullable=True),
        sa.Column("parameters", sa.JSON, nullable=True),
        sa.Column("rms_before_mm", sa.Float, nullable=True),
        sa.Column("rms_after_mm", sa.Float, nullable=True),
        sa.Column("deviations_mm", sa.JSON, nullable=True),
        sa.Column("drift_mm", sa.JSON, nullable=True),
        sa.Column("drift_max_mm", sa.Float, nullable=True),
        sa.Column("drift_alarm", sa.Boolean, nullable=False),
        sa.Column("activated_at", _TS, nullable=True),
        sa.Column("activated_by_role", sa.String(32), nullable=True),
        sa.Column("activated_by_name", sa.String(200), nullable=True),
        sa.Column("base_checksum", sa.String(128), nullable=True),
        sa.PrimaryKeyConstraint("golden_cycle_id", name="pk_golden_runs"),
        sa.CheckConstraint(
            "state IN ('queued', 'running', 'done', 'fault', 'aborted')",
            name="ck_golden_runs_state_known",
        ),
        sa.CheckConstraint(
            f"({_OPEN} AND finished_at IS NULL) OR (NOT {_OPEN} AND finished_at IS NOT NULL)",
            name="ck_golden_runs_finished_iff_ended",
        ),
        sa.CheckConstraint(
            "state <> 'fault' OR fault_code <> 0", name="ck_golden_runs_fault_has_code"
        ),
        sa.CheckConstraint(
            "state <> 'done' OR fault_code = 0", name="ck_golden_runs_done_without_fault"
        ),
        sa.CheckConstraint("fault_code >= 0", name="ck_golden_runs_fault_code_nonnegative"),
        sa.CheckConstraint("drift_limit_mm > 0", name="ck_golden_runs_drift_limit_positive"),
        sa.CheckConstraint(
            "activated_at IS NULL OR (state = 'done' AND proposed_document IS NOT NULL "
            "AND activated_by_name IS NOT NULL AND activated_by_role IS NOT NULL)",
            name="ck_golden_runs_activation_valid",
        ),
    )
    op.create_index("ix_golden_runs_requested_at", "golden_runs", ["requested_at"])
    op.create_index("ix_golden_runs_activated_at", "golden_runs", ["activated_at"])


def downgrade() -> None:
    op.drop_index("ix_golden_runs_activated_at", table_name="golden_runs")
    op.drop_index("ix_golden_runs_requested_at", table_name="golden_runs")
    op.drop_table("golden_runs")
