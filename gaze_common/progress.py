"""The one progress bar of both CLIs: label, bar, done/total, the caller's own fields, elapsed and ETA.

Every long job (annotate, finetune-glc, fit, sim record, eval) shows the same columns, so a user reads
them the same way everywhere; the job only chooses its extra fields (rate, loss, successes...).
"""

from __future__ import annotations

from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)


def progress_bar(label: str, enabled: bool, *fields: str) -> Progress:
    """A rich `Progress` (use it as a context manager). `fields` are format strings over the task's
    fields, e.g. `"loss {task.fields[loss]}"`; the task then needs those fields in `add_task`/`update`.
    `enabled=False` draws nothing (for `--no-progress` and for logs)."""
    columns = [TextColumn(f"[bold]{label}[/]"), BarColumn(), MofNCompleteColumn()]
    columns += [TextColumn(field) for field in fields]
    columns += [TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn()]
    return Progress(*columns, disable=not enabled)
