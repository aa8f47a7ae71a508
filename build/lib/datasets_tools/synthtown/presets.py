"""synthtown presets: how big the town is, how long the drives are, and the sensor resolutions."""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class Preset:
    """Everything a preset fixes. Distances in world units (metres at the default anchor)."""

    name: str
    extent_m: float  # side of the square town
    block_m: float  # mean spacing of the road grid
    n_sequences: int
    route_m: float  # target length of each drive
    frame_spacing_m: float  # mean distance between frames
    image_size: tuple[int, int]  # camera (width, height)
    lidar_beams: int
    lidar_columns: int  # azimuth steps per revolution
    lidar_range_m: float
    zooms: tuple[int, ...] = (19, 20)
    tile_margin_m: float = 40.0  # tiles extend this far past the town so crops at its edge are whole

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS: dict[str, Preset] = {
    # ~150 m square, three short drives: fast enough for the test suite.
    "tiny": Preset(
        name="tiny", extent_m=150.0, block_m=55.0, n_sequences=3, route_m=110.0, frame_spacing_m=2.0,
        image_size=(352, 96), lidar_beams=32, lidar_columns=720, lidar_range_m=80.0,
    ),
    "small": Preset(
        name="small", extent_m=400.0, block_m=70.0, n_sequences=3, route_m=500.0, frame_spacing_m=1.5,
        image_size=(704, 188), lidar_beams=64, lidar_columns=1440, lidar_range_m=100.0,
    ),
    # several kilometres of driving in four overlapping sequences, each sensor rendered at the resolution
    # the demo's consumers use (make demo: configs/synthtown.yaml and configs/baselines/): the camera at
    # 352 x 94, above the 64 px perspective image and resampled onto the 64 px, 0.4 m road-plane raster
    # (an image row spans 0.4 m of road 9.5 m ahead, where the raster's visible part is); the LiDAR keeps
    # the 64 beams, which set the spacing of the ground rings in the 1 m voxels, and turns in 720 steps,
    # 0.5 degree (11 cm at the tile's 12.8 m half-width; the 256-column range images take 2-3 returns per
    # column). A quarter of the camera rays and half of the LiDAR rays of demo-full.
    "demo": Preset(
        name="demo", extent_m=700.0, block_m=80.0, n_sequences=4, route_m=800.0, frame_spacing_m=2.0,
        image_size=(352, 94), lidar_beams=64, lidar_columns=720, lidar_range_m=100.0,
    ),
    # the same town, drives and tiles as demo with KITTI-360-like sensors (the camera at half KITTI-360's
    # 1408 x 376, the HDL-64E's 64 beams at 0.25 degree): the demo preset before 2026-12-22, on which the
    # paper tables in benchmarks/results/ were run.
    "demo-full": Preset(
        name="demo-full", extent_m=700.0, block_m=80.0, n_sequences=4, route_m=800.0, frame_spacing_m=2.0,
        image_size=(704, 188), lidar_beams=64, lidar_columns=1440, lidar_range_m=100.0,
    ),
}
