"""The package version, single-sourced: ``pyproject.toml`` reads it (``dynamic = ["version"]``)."""

__version__ = "0.2.0"
