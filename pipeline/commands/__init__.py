"""One module per ``relume`` subcommand; each exposes ``register(subparsers)``."""
