"""The ``owdl`` command: one entry point, subcommands as verbs on nouns."""
