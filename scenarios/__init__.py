"""Bundled scenarios (TOML), installed as package data of replay.scenarios."""
