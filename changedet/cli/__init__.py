"""The `changedet` command line: `app` (changedet.cli.app) with one module per command group.

Importing this package registers every command: store (init, import, export, tiles, sql, store),
patches (patches, review), vet (vet-rules, vet), night (simulate, logs, run, serve, demo), train, bench (bench, eval,
scenario-pictures)."""

# each module registers its commands on `app`; imported in the order `changedet --help` lists them
from changedet.cli import store  # noqa: F401, I001
from changedet.cli import patches  # noqa: F401
from changedet.cli import vet  # noqa: F401
from changedet.cli import night  # noqa: F401
from changedet.cli import train  # noqa: F401
from changedet.cli import bench  # noqa: F401
from changedet.cli.app import CLIError, app, echo_json, fail, main

__all__ = ["CLIError", "app", "echo_json", "fail", "main"]
