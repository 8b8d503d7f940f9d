"""Correspondence to a shared canonical cube, learned from object-centric videos."""

__version__ = "0.1.0"
