"""agplace: multi-modal aerial-ground place recognition (AGPlace, CVPR 2025)."""

__version__ = "0.1.0"
