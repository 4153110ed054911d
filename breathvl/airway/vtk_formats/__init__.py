"""VTK surface files without a VTK dependency: legacy ``.vtk`` POLYDATA (3D Slicer's
default surface export, :mod:`.legacy`) and XML PolyData ``.vtp`` (ParaView's,
:mod:`.vtp`), read and written; :mod:`.cells` holds what both share.

meshio 5.3 reads legacy VTK only as UNSTRUCTURED_GRID and the structured types and has
no VTP format, so :func:`breathvl.airway.io.read_mesh` routes these two here.

Every reader returns vertices (V, 3) float64 and triangles (F, 3) int64: polygons with
more than three corners are fan-triangulated, strips split with alternating winding
(degenerate strip triangles dropped).
"""
