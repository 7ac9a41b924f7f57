"""The `changedet` command line: one command for everything a map engineer does.

Each sub-command is a thin wrapper over plain functions of the packages; errors are one line
on stderr with exit code 1 (failures) or 2 (usage). The command names and options are stable
(DESIGN.md, "Command line"); add options freely.
"""

from __future__ import annotations

import json
import os
import sys
from typing import Optional

import typer

os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")

app = typer.Typer(help="HD-map change detection and prior-map updates.", no_args_is_help=True,
                  add_completion=False, pretty_exceptions_enable=False)


class CLIError(Exception):
    """A failure to report in one line with exit code 1."""


def fail(msg: str) -> None:
    raise CLIError(msg)


def echo_json(obj) -> None:
    typer.echo(json.dumps(obj, indent=2, sort_keys=False, default=str))


# ---- helpers the command modules share (the commands live in changedet/cli/<group>.py) ----


def _floats4(text: Optional[str], opt: str) -> Optional[tuple[float, float, float, float]]:
    if text is None:
        return None
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 4:
        fail(f"{opt} needs four comma-separated numbers XMIN,YMIN,XMAX,YMAX, got {text!r}")
    return vals  # type: ignore[return-value]


def _table_text(columns: list[str], rows: list[tuple], max_rows: int) -> str:
    """Rows as an aligned text table (floats with 4 significant decimals)."""
    def cell(v) -> str:
        if v is None:
            return ""
        if isinstance(v, float):
            return f"{v:.6g}"
        return str(v)

    shown = [[cell(v) for v in r] for r in rows[:max_rows]]
    widths = [max([len(c)] + [len(r[i]) for r in shown]) for i, c in enumerate(columns)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(columns, widths)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths)) for r in shown]
    lines.append(f"({len(rows)} row{'s' if len(rows) != 1 else ''}"
                 + (f", first {max_rows} shown)" if len(rows) > max_rows else ")"))
    return "\n".join(lines)


def _quiet_prefect(verbose: bool) -> None:
    """Prefect's own INFO logs (every task run's state) only with --verbose; set before flows are imported."""
    if not verbose:
        os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")


def main() -> None:
    try:
        app(standalone_mode=False)
    except CLIError as e:
        typer.echo(f"error: {e}", err=True)
        sys.exit(1)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except typer.Abort:
        typer.echo("aborted", err=True)
        sys.exit(1)
    except Exception as e:  # click usage errors and known failures
        try:  # typer >= 0.20 vendors its own click; older typer uses the click package
            from typer import _click as click
        except ImportError:
            import click

        if isinstance(e, click.exceptions.UsageError):
            e.show()
            sys.exit(2)
        if isinstance(e, click.exceptions.ClickException):
            e.show()
            sys.exit(e.exit_code)
        if isinstance(e, (ValueError, OSError, RuntimeError)) and not os.environ.get("CHANGEDET_DEBUG"):
            typer.echo(f"error: {type(e).__name__}: {e}", err=True)
            sys.exit(1)
        raise


if __name__ == "__main__":
    main()
