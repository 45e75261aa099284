"""srf: rendering deformable surface reflectance fields."""

__version__ = "0.1.0"
