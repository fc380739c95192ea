from adaptive_mpc.cli import app

app()
