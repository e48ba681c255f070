"""gonio: sparse BRDF acquisition reconstructed by compressive sensing."""
__version__ = "0.1.0"
