"""nerfstudio method specifications of poro_nerfstudio, installed as ``poro_nerfstudio.method_configs``."""
