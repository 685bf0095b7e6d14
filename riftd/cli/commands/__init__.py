"""The ``riftd`` subcommands, one module each (registered in ``riftd.cli.main``)."""
