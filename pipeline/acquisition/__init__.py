"""Acquisition: numeric code behind the stages that prepare a capture before lumitexels.

``hdr``        exposure brackets -> one linear radiance image (Debevec & Malik 1997)
``meshclean``  scanned mesh repair, smoothing and decimation (pymeshlab, fast-simplification)
``poses``      camera pose refinement from image features (pycolmap), anchored to the mesh
``lights``     light intensity from a grey card, light position from mirror-sphere highlights
``scenes``     small synthetic acquisition scenes with known truth (tests, docs, benchmarks)

These modules work on arrays and files; they never open the object's USD stage (the stage
modules in :mod:`pipeline.stages` do that).
"""
