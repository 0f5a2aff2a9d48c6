"""One module per ``acr`` subcommand group; each exposes ``register(subparsers)``."""
