"""The ``torch-gpdm`` command line, one module per command group (see :mod:`.main`)."""

from .main import build_parser, main

__all__ = ["build_parser", "main"]
