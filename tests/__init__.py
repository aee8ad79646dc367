"""Tests, mirroring the package: one folder per stage of poro_nerfstudio, plus the benchmarks and tools."""
