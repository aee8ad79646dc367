"""Viewer: nerfstudio's viewer frames. Which frame the viewer asks for, and the moving preview (a bake of the field, the image march) behind ``get_outputs_for_camera``."""
