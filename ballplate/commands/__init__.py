"""One module per ``ballplate`` subcommand."""
