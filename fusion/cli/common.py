"""What every ``fusion`` command shares: tables, a progress bar, dates, output checks, warnings."""
from __future__ import annotations

import datetime as dt
import sys
from pathlib import Path

from fusion.errors import ConfigError


def parse_date_ns(text: str) -> int:
    try:
        d = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise ConfigError(f"--date: expected an ISO date such as 2026-06-01 or 2026-06-01T12:00:00Z, got {text!r}") from None
    if d.tzinfo is None:
        d = d.replace(tzinfo=dt.timezone.utc)
    return int(round(d.timestamp() * 1e9))


def is_tty() -> bool:
    return sys.stdout.isatty()


class Progress:
    """A rich progress bar on a TTY; silent otherwise (CI logs stay clean)."""

    def __init__(self, label: str):
        self.label = label
        self._bar = None
        self._task = None

    def __enter__(self):
        if is_tty():
            from rich.progress import BarColumn, Progress as RichProgress, TimeRemainingColumn
            self._bar = RichProgress("[progress.description]{task.description}", BarColumn(),
                                     "{task.completed}/{task.total}", TimeRemainingColumn(), transient=True)
            self._bar.__enter__()
            self._task = self._bar.add_task(self.label, total=None)
        return self

    def __call__(self, done: int, total: int) -> None:
        if self._bar is not None:
            self._bar.update(self._task, completed=done, total=total)

    def __exit__(self, *exc):
        if self._bar is not None:
            self._bar.__exit__(*exc)
        return False


def table(title: str, rows: list[tuple[str, str]]) -> str:
    w = max((len(k) for k, _ in rows), default=0)
    lines = [title, "-" * len(title)]
    lines += [f"  {k:<{w}}  {v}" for k, v in rows]
    return "\n".join(lines)


def print_json(obj) -> None:
    """JSON on stdout for ``info`` / ``field`` (``fusion.report.emit_json`` would import scipy: they stay light)."""
    import json
    print(json.dumps(obj, indent=2, allow_nan=True))


def print_warnings(warnings) -> None:
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)


def output_path(output, src, suffix: str) -> Path:
    """``-o`` (default: ``<stem><suffix>`` beside ``src``), checked: an existing folder, not the input."""
    src = Path(src)
    out = Path(output) if output else src.with_name(src.stem + suffix)
    if out.resolve() == src.resolve():
        raise ConfigError(f"-o {out}: expected an output different from the input log, got the input itself")
    if not out.parent.exists():
        raise ConfigError(f"-o {out}: expected an existing output folder, got none at {out.parent}")
    return out
