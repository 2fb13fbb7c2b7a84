"""envs/libs."""
