"""Engine: training a model. The trainer, its checkpoints, the optimiser of sparse rows and the host-memory setting (nerfstudio's ``engine``)."""
