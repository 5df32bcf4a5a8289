"""nbv: next-best-view estimation for active object classification."""

__version__ = "0.1.0"
