"""InstructScene-Sim: a procedural driving world with instruction-conditioned expert futures."""
