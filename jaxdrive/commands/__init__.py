"""CLI subcommands (see jaxdrive/cli.py)."""
