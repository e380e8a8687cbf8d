"""The ``xsim`` command line: ``main`` (entry point and the validate/backends/export
commands), ``common`` (shared options and the user error), ``study``, ``scoop``, ``optimize``."""

from .main import main

__all__ = ["main"]
