"""Initial schema: cycles (results with provenance) and audit_log.

Revision ID: 0001
Revises:
Create Date: 2026-12-13

A frozen copy of cellctl/persistence/tables.py at this revision (later revisions alter it;
this file never changes). ``sa.DateTime(timezone=True)`` is the storage of ``UTCDateTime``.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

_TS = sa.DateTime(timezone=True)


def upgrade() -> None:
    op.create_table(
        "cycles",
        sa.Column("cycle_id", sa.String(64), nullable=False),
        sa.Column("part_id", sa.String(200), nullable=False),
        sa.Column("idempotency_key", sa.String(200), nullable=True),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("decision", sa.String(16), nullable=True),
        sa.Column("fault_code", sa.Integer, nullable=False, server_default="0"),
        sa.Column("fault_text", sa.Text, nullable=False),
        sa.Column("started_at", _TS, nullable=False),
        sa.Column("finished_at", _TS, nullable=True),
        sa.Column("calibration_name", sa.String(200), nullable=True),
        sa.Column("calibration_version", sa.String(200), nullable=True),
        sa.Column("calibration_checksum", sa.String(128), nullable=True),
        sa.Column("program_name", sa.String(200), nullable=False),
        sa.Column("program_version", sa.String(100), nullable=False),
        sa.Column("program_sha256", sa.String(64), nullable=False),
        sa.Column("software_version", sa.String(100), nullable=False),
        sa.Column("provenance", sa.JSON, nullable=False),
        sa.Column("result", sa.JSON, nullable=True),
        sa.Column("raw_measurements", sa.JSON, nullable=True),
        sa.Column("timings", sa.JSON, nullable=True),
        sa.PrimaryKeyConstraint("cycle_id", name="pk_cycles"),
        sa.UniqueConstraint("idempotency_key", name="uq_cycles_idempotency_key"),
        sa.CheckConstraint(
            "state IN ('running', 'done', 'fault', 'aborted')", name="ck_cycles_state_known"
        ),
        sa.CheckConstraint(
            "decision IS NULL OR decision IN ('accept', 'reject')",
            name="ck_cycles_decision_known",
        ),
        sa.CheckConstraint(
            "decision IS NULL OR state = 'done'", name="ck_cycles_decision_only_when_done"
        ),
        sa.CheckConstraint(
            "state <> 'done' OR decision IS NOT NULL", name="ck_cycles_done_has_decision"
        ),
        sa.CheckConstraint(
            "NOT (decision = 'accept' AND fault_code <> 0)", name="ck_cycles_no_accept_with_fault"
        ),
        sa.CheckConstraint(
            "state <> 'done' OR fault_code = 0", name="ck_cycles_done_without_fault"
        ),
        sa.CheckConstraint("state <> 'fault' OR fault_code <> 0", name="ck_cycles_fault_has_code"),
        sa.CheckConstraint("fault_code >= 0", name="ck_cycles_fault_code_nonnegative"),
        sa.CheckConstraint(
            "(state = 'running' AND finished_at IS NULL) "
            "OR (state <> 'running' AND finished_at IS NOT NULL)",
            name="ck_cycles_finished_iff_not_running",
        ),
    )
    op.create_index("ix_cycles_started_at", "cycles", ["started_at"])
    op.create_index("ix_cycles_part_id", "cycles", ["part_id"])
    op.create_index("ix_cycles_state", "cycles", ["state"])
    op.create_table(
        "audit_log",
        sa.Column("id", sa.Integer, nullable=False, autoincrement=True),
        sa.Column("at", _TS, nullable=False),
        sa.Column("actor_role", sa.String(32), nullable=False),
        sa.Column("actor_name", sa.String(200), nullable=False),
        sa.Column("action", sa.String(100), nullable=False),
        sa.Column("detail", sa.JSON, nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_audit_log"),
    )
    op.create_index("ix_audit_log_at", "audit_log", ["at"])


def downgrade() -> None:
    op.drop_index("ix_audit_log_at", table_name="audit_log")
    op.drop_table("audit_log")
    op.drop_index("ix_cycles_state", table_name="cycles")
    op.drop_index("ix_cycles_part_id", table_name="cycles")
    op.drop_index("ix_cycles_started_at", table_name="cycles")
    op.drop_table("cycles")
