"""``adaptive-mpc table show``."""


import json
from typing import Annotated

import typer

from adaptive_mpc.cli import present
from adaptive_mpc.cli.options import PolicyOption
from adaptive_mpc.cli.present import fail
from adaptive_mpc.errors import AdaptiveMPCError, ConfigError

table_app = typer.Typer(no_args_is_help=True, help="Pareto lookup tables.")


@table_app.command("show")
def table_show(
    file: Annotated[str, typer.Argument(help="a Pareto table written by calibrate")],
    situation: Annotated[str | None, typer.Option(help="show this situation's front only, sorted by the policy's "
                                                       "score, the row the scheduler takes marked with the "
                                                       "reason")] = None,
    policy: PolicyOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the table (with --situation: the situation's "
                                                         "view) as one JSON object")] = False,
) -> None:
    """Print a Pareto table, every row with its number.

    With --situation: that situation's front as the scheduler sees it."""
    from adaptive_mpc.schedule.table import load_table

    try:
        t = load_table(file)
        if situation is not None and situation not in t.situations:
            raise ConfigError(f"--situation {situation!r} is not one of the table's: "
                              f"{', '.join(t.situations) or 'none'}")
        view = None
        if situation is not None:
            from adaptive_mpc.schedule.explain import situation_view
            from adaptive_mpc.schedule.policy import load_policy

            world = load_policy(policy)[0].world_for_table(t, policy or "the shipped policy")
            view = situation_view(t, situation, world)
    except AdaptiveMPCError as exc:
        fail(str(exc))
    if as_json:
        print(json.dumps(present.tidy(view)) if view is not None else t.model_dump_json())
    elif view is not None:
        present.situation_view(t, view)
    else:
        present.pareto_table(t, None)
