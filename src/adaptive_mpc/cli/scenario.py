"""``adaptive-mpc scenario list|copy``."""


import shlex
from typing import Annotated

import typer

from adaptive_mpc.cli import present
from adaptive_mpc.cli.options import TablesOption
from adaptive_mpc.cli.present import fail
from adaptive_mpc.errors import AdaptiveMPCError

scenario_app = typer.Typer(no_args_is_help=True, help="Scenarios and missions: list them, copy one to make "
                           "one's own.")


@scenario_app.command("list")
def scenario_list(
    tables: TablesOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the list as one JSON object")] = False,
) -> None:
    """List the scenarios and missions and whether their tables fit.

    The scenarios and missions known by name, their files, and whether a table in the tables'
    directory was made from each scenario's file as it is now."""
    from adaptive_mpc.schedule.catalogue import catalogue

    try:
        found = catalogue(tables)
    except AdaptiveMPCError as exc:
        fail(str(exc))
    if as_json:
        present.print_json(found)
    else:
        present.catalogue(found)


@scenario_app.command("copy")
def scenario_copy(
    source: Annotated[str, typer.Argument(help="a scenario name (see scenario list) or .toml file")],
    dest: Annotated[str, typer.Argument(help="the new .toml file")],
    new_id: Annotated[str | None, typer.Option("--id", help="the copy's id (default: the file name's stem)")] = None,
    force: Annotated[bool, typer.Option("--force", help="overwrite DEST if it exists")] = False,
) -> None:
    """Copy a scenario to a new file to make one's own.

    The copy has a new id and a note on what to edit, ready to simulate, calibrate and schedule."""
    from adaptive_mpc.schedule.catalogue import copy_scenario

    try:
        path, scenario = copy_scenario(source, dest, new_id, force)
    except AdaptiveMPCError as exc:
        fail(str(exc))
    q = shlex.quote(str(path))
    present.note(f"wrote {path} (scenario {scenario.id!r}, kind {scenario.kind}). Next:\n"
                 f"  adaptive-mpc simulate --scenario {q}\n"
                 f"  adaptive-mpc calibrate --scenario {q} --out my-tables/{scenario.kind}.json\n"
                 f"  adaptive-mpc run --scenario {q} --tables my-tables\n"
                 "docs/own-scenario.md walks through it")
