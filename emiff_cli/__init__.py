"""The `emiff` command: one entry point, one module per subcommand (see main.py)."""
