"""cnmprep: data preparation for CNMNet (Combined Normal Map ground truth, HDF5 shards, frame windows).

Conventions, written once and obeyed everywhere (``cnmprep.geometry.camera``; ``docs/architecture.md``, "Conventions"):

* camera frame: x right, y down, z forward (OpenCV);
* poses are camera-to-world 4x4 float64 matrices, named ``cam_to_world``; an invalid pose is all NaN;
* depth in metres, float32, 0 = invalid;
* unit normals in the camera frame, facing the camera (n . X < 0 for the back-projected point X);
  undefined normals are 0 with a validity mask.
"""

__version__ = "0.1.0"
