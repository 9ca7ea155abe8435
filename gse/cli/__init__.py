"""The front ends: the ``gse`` command line, running a station and writing its outputs, campaigns, the test-procedure
API and its pytest plugin. The top layer: nothing in gse imports it."""

from gse.cli.commands import main

__all__ = ["main"]
