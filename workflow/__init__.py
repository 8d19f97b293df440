"""The paintlight pipeline: captures into zarr tiles, Dask over tiles, assets into the catalog.

The only package that imports dask.
"""
