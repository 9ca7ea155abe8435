"""Estimation: quaternions, the tetrahedral geometry, TRIAD, the reference MEKF (numpy and compiled), steady state.
Imports nothing of gse's."""
