"""``adaptive-mpc review``: summarize a recording and open it."""


from typing import Annotated

import typer

from adaptive_mpc.cli import present
from adaptive_mpc.cli.present import fail
from adaptive_mpc.errors import AdaptiveMPCError, ConfigError


def review(
    file: Annotated[str, typer.Argument(help="a .rrd recording written with --rerun")],
    as_json: Annotated[bool, typer.Option("--json", help="print the summary as one JSON object")] = False,
    open_viewer: Annotated[bool | None, typer.Option("--open/--no-open", help="open the rerun viewer "
                                                     "(default: where it can: a display and the viewer "
                                                     "program)")] = None,
) -> None:
    """Summarize a recording and open it in the rerun viewer.

    The summary: entities, time range, events, crash."""
    from adaptive_mpc.viz import review as rv

    try:
        summary = rv.summarize(rv.read_recording(file))
        missing = rv.viewer_missing()
        if open_viewer and missing is not None:
            raise ConfigError(f"--open: the viewer cannot open here: {missing}")
    except AdaptiveMPCError as exc:
        fail(str(exc))
    if open_viewer or (open_viewer is None and missing is None):
        rv.open_viewer(file)
        summary["viewer"] = "opened"
    if as_json:
        present.print_json(summary)
    else:
        present.review(file, summary)
