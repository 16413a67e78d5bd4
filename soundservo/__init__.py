"""soundservo: steer a mobile robot by ear (sound-based control, Magassouba, Bertin, Chaumette)."""

__version__ = "0.1.0"
__all__ = ["__version__"]
