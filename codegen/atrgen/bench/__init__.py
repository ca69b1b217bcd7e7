"""Benchmarks of the generated two-robot solver against its peers (IPOPT, sqpmethod, alpaqa, OpEn)."""
