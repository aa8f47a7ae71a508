"""Dataset construction for aerial-ground place recognition: GNSS, tiles, synthtown.

What this package shares with agplace lives in :mod:`agplace.common` and is imported from there; agplace.common
never imports datasets_tools.
"""

__version__ = "0.1.0"
