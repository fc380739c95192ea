"""The top-level Typer app: its help, --version; every command module registers on it."""


from typing import Annotated

import typer

from adaptive_mpc.cli.help import Group

HELP = ("Tune and schedule the cost weights of a path-following MPC for automated vehicles.\n\n"
        "Start with `adaptive-mpc run` (the tour mission, scheduled from the shipped tables) or `adaptive-mpc "
        "simulate --scenario urban`; `adaptive-mpc scenario list` names the scenarios and missions, `adaptive-mpc "
        "scenario copy urban my_town.toml` starts one's own. Results go to stdout (`--json` on every command that "
        "reports), progress and messages to stderr.")

# help in click's plain layout, readable at 80 columns (cli.help says why not rich's panels)
app = typer.Typer(add_completion=False, no_args_is_help=True, help=HELP, cls=Group, rich_markup_mode=None,
                  context_settings={"help_option_names": ["-h", "--help"]})


def _version(value: bool) -> None:
    if value:
        from adaptive_mpc import __version__

        print(f"adaptive-mpc {__version__}")
        raise typer.Exit()


@app.callback()
def _main(version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                                help="print the version and exit")] = False) -> None:
    """Tune and schedule the cost weights of a path-following MPC for automated vehicles."""
