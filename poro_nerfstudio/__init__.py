"""poro_nerfstudio: a nerfstudio method that renders with an optical-porosity model instead of NeRF densities.

Importing the package prints nothing, downloads nothing and touches no GPU; the modules import what they need.
"""

__version__ = "0.1.0"
