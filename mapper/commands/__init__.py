"""Subcommands of ``mapper``: each module here is one command (see :mod:`mapper.cli`)."""
