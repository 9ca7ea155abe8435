"""Reporting: the terminal output, the HTML report, CI reports, the live display and the live Foxglove stream. Imports
the layers below, never gse.cli."""
