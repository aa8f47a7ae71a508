"""synthtown: a procedural town, driven through and seen from above, in the KITTI-360 raw layout.

One geometry (an open3d triangle mesh) feeds every sensor, so camera images, LiDAR scans and aerial
tiles agree by construction; the whole aerial-ground pipeline runs on it with no downloads.
"""

from .generate import SynthtownConfig, SynthtownError, generate, sequence_name
from .presets import PRESETS, Preset

__all__ = ["PRESETS", "Preset", "SynthtownConfig", "SynthtownError", "generate", "sequence_name"]
