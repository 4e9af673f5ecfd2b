"""The MetaWorld closed loop (sim/README.md)."""
