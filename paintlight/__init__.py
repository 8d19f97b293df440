"""paintlight: the science of relightable painting assets.

Pure numpy/scipy: no files, no dask, no zarr, no click, no printing. ``workflow`` and ``catalog``
build on it; it builds on neither.
"""

__version__ = "0.1.0"
