"""The `changedet` command line: one command for everything a map engineer does.

Each sub-command is a thin wrapper over plain functions of the packages; errors are one line
on stderr with exit code 1 (failures) or 2 (usage). The command names and options are stable
(DESIGN.md, "Command line"); add options freely.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path
from typing import Optional

import typer

os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")

app = typer.Typer(help="HD-map change detection and prior-map updates.", no_args_is_help=True,
                  add_completion=False, pretty_exceptions_enable=False)


def _flags_shown_as_flags() -> None:
    """typer 0.2x prints a boolean flag's type in help (`--json <bool>`), which reads as if the flag took a value
    (`--json true` is refused): a flag that takes no value shows no type."""
    from typer.core import TyperOption

    shown = TyperOption.display_type_rich
    if getattr(shown, "_changedet_flags", False):
        return

    def display_type_rich(self, ctx):
        if self.is_flag and not self.count:
            return None
        return shown(self, ctx)

    display_type_rich._changedet_flags = True  # type: ignore[attr-defined]
    TyperOption.display_type_rich = display_type_rich


_flags_shown_as_flags()


class CLIError(Exception):
    """A failure to report in one line with exit code 1."""


class CLIUsageError(CLIError):
    """A command line that asks for something impossible whatever the data (an option value out of its choices or
    range, a malformed box): one line with exit code 2, as click's own usage errors."""


def fail(msg: str) -> None:
    raise CLIError(msg)


def usage(msg: str) -> None:
    """Fail as a usage error: one line, exit code 2 (README: 1 for failures, 2 for usage)."""
    raise CLIUsageError(msg)


def echo_json(obj) -> None:
    typer.echo(json.dumps(obj, indent=2, sort_keys=False, default=str))


def warn(msg: str) -> None:
    """A one-line warning on stderr (the command goes on)."""
    typer.echo(f"warning: {one_line(msg)}", err=True)


def one_line(text: object) -> str:
    """A message on one line: the lines of a multi-line one (DuckDB's, Prefect's) joined."""
    return " ".join(line.strip() for line in str(text).splitlines() if line.strip())


LON_RANGE = (-180.0, 180.0)  # WGS84 longitude, degrees
LAT_RANGE = (-90.0, 90.0)  # WGS84 latitude, degrees


def check_bbox(box: Optional[tuple[float, float, float, float]], opt: str, axes: tuple[str, str] = ("X", "Y")
               ) -> Optional[tuple[float, float, float, float]]:
    """A region-metres XMIN,YMIN,XMAX,YMAX box, or a one-line failure for an inverted or non-finite one."""
    if box is None:
        return None
    xmin, ymin, xmax, ymax = box
    if not all(map(math.isfinite, box)):
        usage(f"{opt} {_fmt_box(box)} holds a value that is not a finite number")
    if xmin > xmax or ymin > ymax:
        a, b = axes
        usage(f"{opt} {_fmt_box(box)} is inverted: it needs {a}_MIN <= {a}_MAX and {b}_MIN <= {b}_MAX"
             if a != "X" else f"{opt} {_fmt_box(box)} is inverted: it needs XMIN <= XMAX and YMIN <= YMAX")
    return box


def check_wgs84_bbox(box: Optional[tuple[float, float, float, float]], opt: str
                     ) -> Optional[tuple[float, float, float, float]]:
    """A LON_MIN,LAT_MIN,LON_MAX,LAT_MAX box in degrees, or a one-line failure: out of range (with a hint when
    it reads as LAT,LON order) or inverted. A swapped box that is in range is caught against the region's extent
    (`mapstore.extent.swapped_wgs84_bbox`)."""
    if box is None:
        return None
    check_bbox(box, opt, ("LON", "LAT"))
    lon0, lat0, lon1, lat1 = box
    lon_ok = all(LON_RANGE[0] <= v <= LON_RANGE[1] for v in (lon0, lon1))
    lat_ok = all(LAT_RANGE[0] <= v <= LAT_RANGE[1] for v in (lat0, lat1))
    if not lat_ok and all(LAT_RANGE[0] <= v <= LAT_RANGE[1] for v in (lon0, lon1)):
        usage(f"{opt} {_fmt_box(box)} has latitudes outside -90..90: it looks like LAT,LON order; give "
             f"LON_MIN,LAT_MIN,LON_MAX,LAT_MAX")
    if not (lon_ok and lat_ok):
        usage(f"{opt} {_fmt_box(box)} is outside WGS84 (longitudes -180..180, latitudes -90..90)")
    return box


def _fmt_box(box) -> str:
    return ",".join(f"{v:g}" for v in box)


def check_out_folder(out: Path) -> None:
    """An output file's folder must exist (it is never created behind the user's back)."""
    parent = Path(out).parent
    if not parent.is_dir():
        fail(f"output folder {parent} does not exist (create it first): cannot write {out}")


# ---- helpers the command modules share (the commands live in changedet/cli/<group>.py) ----


def _floats4(text: Optional[str], opt: str) -> Optional[tuple[float, float, float, float]]:
    if text is None:
        return None
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 4:
        usage(f"{opt} needs four comma-separated numbers XMIN,YMIN,XMAX,YMAX, got {text!r}")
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
    except CLIUsageError as e:
        typer.echo(f"error: {one_line(e)}", err=True)
        sys.exit(2)
    except CLIError as e:
        typer.echo(f"error: {one_line(e)}", err=True)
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
        if os.environ.get("CHANGEDET_DEBUG"):
            raise
        if _is_duckdb_error(e):  # a damaged store: one line, never a traceback
            db = _db_arg()
            typer.echo(f"error: store {db or ''} cannot be read ({one_line(e)}); `changedet store check --db "
                       f"{db or 'DB'}` says what is wrong", err=True)
            sys.exit(1)
        if isinstance(e, (ValueError, OSError, RuntimeError)):
            typer.echo(f"error: {type(e).__name__}: {one_line(e)}", err=True)
            sys.exit(1)
        raise


def _is_duckdb_error(e: BaseException) -> bool:
    duckdb = sys.modules.get("duckdb")
    return duckdb is not None and isinstance(e, duckdb.Error)


def _db_arg() -> Optional[str]:
    """The --db value of the command line, to name the store in a message (None when absent)."""
    argv = sys.argv[1:]
    for i, a in enumerate(argv):
        if a == "--db" and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith("--db="):
            return a.split("=", 1)[1]
    return None


if __name__ == "__main__":
    main()
