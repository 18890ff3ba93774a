"""The package's version, in a module of its own so that any layer can name it without importing
the package root (which lists the public API, built on every layer)."""

__version__ = "0.1.0"
