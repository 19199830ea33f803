from auvctl.cli import main

main()
