"""BREATH-VL navigator library: all the science, no network code.

Conventions (held by tests, the same everywhere):

* Units: millimetres and radians inside the code; degrees only in reports.
* Pose: camera-to-world (CT) rigid transform; camera axes as OpenCV
  (x right, y down, z forward = optical axis).
* Images: pixel coordinates with the origin at the top-left pixel's *corner*,
  so the centre of pixel (row i, column j) is (x, y) = (j + 0.5, i + 0.5).
* Quaternions: (w, x, y, z) in code and on the wire; TUM files store (x, y, z, w).
"""

__version__ = "0.1.0"
