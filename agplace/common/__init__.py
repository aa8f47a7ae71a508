"""What agplace and datasets_tools share: facts of the on-disk contract and small utilities.

The arrow points one way: ``datasets_tools`` imports shared facts and utilities from here (and scans
through :mod:`agplace.data.io`); nothing here imports ``datasets_tools``, torch or the rest of agplace,
so the dataset tools stay light. Modules: :mod:`~agplace.common.files` (atomic writes, the output lock),
:mod:`~agplace.common.schema` (the AG dataset's meta.json keys and manifest columns),
:mod:`~agplace.common.lidar` (the LiDAR scan layouts), :mod:`~agplace.common.kitti360_calibration` (the
KITTI-360 calibration files), :mod:`~agplace.common.provenance` (what each tile records of its making),
:mod:`~agplace.common.conditions` (sensor conditions and test-time symmetry sets, shared by training and
evaluation).
"""
