from abhm_cli.cli import main

main()
