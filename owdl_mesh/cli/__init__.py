"""The ``owdl`` command: one entry point, subcommands as verbs on nouns."""

# The CLI's public face is the ``owdl`` command (``owdl_mesh.cli.main:main``), not Python names.
__all__: list[str] = []
