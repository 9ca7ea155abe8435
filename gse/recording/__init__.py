"""Recording: MCAP writing and reading, the raw channels as sources, recovery of a damaged log. Imports decoders and
gse.estimation only."""
