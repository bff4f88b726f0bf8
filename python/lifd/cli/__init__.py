"""The ``lifd`` command line: one entry point with subcommands (``lifd --help`` lists them)."""
