"""STAND-IN (tests/navsim_standin/README.md)."""
