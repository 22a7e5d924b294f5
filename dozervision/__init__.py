"""dozervision: the vision computer of a robotic bulldozing rig."""

__version__ = "0.1.0"
