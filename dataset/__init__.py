"""gripforce.dataset: the base layer. HDF5 formats, LED sync, calibration maths, splits.

No hardware and no machine learning live here; everything else imports from this layer.
"""
