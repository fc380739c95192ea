"""Command-line interface: parses, calls the library, prints (results on stdout, progress on stderr).

One module per command; each turns its options into the library's settings object (whose
defaults the options show), calls the library and hands the result to a presenter
(``cli.present``). The project's own errors (``AdaptiveMPCError``) become one line on stderr and
exit status 2; bad flag values are refused by the parser with the flag named (also status 2).
Anything else is a bug and keeps its traceback.
"""

from adaptive_mpc.cli import benchmark, calibrate, refine, review, run, scenario, simulate, table, validate
from adaptive_mpc.cli.app import app

# the order of the help
for _command in (simulate.simulate, calibrate.calibrate, run.run, validate.validate, refine.refine,
                 benchmark.benchmark, review.review):
    app.command()(_command)
app.add_typer(scenario.scenario_app, name="scenario")
app.add_typer(table.table_app, name="table")

__all__ = ["app"]
