"""Models: the nerfstudio models and their configs. poro-nerfacto, poro-plenoxels, the per-scene settings derived from the data and the reported diagnostics."""
