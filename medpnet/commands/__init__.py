"""CLI command groups, one module each; see medpnet/cli.py."""
