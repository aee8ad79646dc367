"""Export: outputs of a trained run. Camera paths, the level-set mesh and mesh silhouettes."""
