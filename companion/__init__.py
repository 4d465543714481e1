"""companion: markerless precision landing."""
__version__ = "0.1.0"
