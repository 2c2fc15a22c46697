from bifrost_cli.cli import main

main()
