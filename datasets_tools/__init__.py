"""Dataset construction for aerial-ground place recognition: GNSS, tiles, synthtown."""

__version__ = "0.1.0"
