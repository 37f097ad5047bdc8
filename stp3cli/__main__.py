from stp3cli.main import main

main()
