"""One module per `mmbev` subcommand (HELP, add_arguments(parser), run(args)); the library never imports
these."""
