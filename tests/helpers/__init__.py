"""What only the tests use: raw-dataset fixtures (KITTI-360, nuScenes, RobotCar layouts), the ImageNet
stand-in file, KITTI-360's published calibration, a brute-force ground-ground reference, and callbacks
that training runs under test load by class path (``helpers.resume_probe.StepLosses``, ...). ``tests/``
is on the path of every test (pytest's rootdir conftest) and of the subprocesses that load these."""
