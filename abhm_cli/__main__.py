from abhm_cli.cli import run

run()
