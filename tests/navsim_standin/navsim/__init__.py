"""STAND-IN for the NAVSIM devkit package (tests/navsim_standin/README.md). Not the real devkit."""

STANDIN = True
