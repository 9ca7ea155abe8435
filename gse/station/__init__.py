"""The station: configuration, the reference filter as the station feeds it, the monitor's rules, the per-item and
block stations, the verdict. Imports decoders, gse.estimation and gse.recording."""
