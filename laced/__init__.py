"""laced: long-term human motion prediction with LaCE maps of dynamics."""

__version__ = "0.1.0"
