"""Fabrication: the volume made into pieces and job files a machine can run (paper Sec. 5).

Modules: ``heightfield`` (the piecewise-linear surfaces every piece is cut to),
``boundaries`` (layer boundaries made cuttable by the finishing tool),
``split`` (layers into pieces with one flat side), ``solids`` (STEP and STL),
``toolpath``/``gcode``/``machining`` (milling programs and their check),
``printer`` (3MF, meshes and slices for the multi-material printer),
``film`` (the colour texture as an ink image) and ``package`` (the job archive).
"""
