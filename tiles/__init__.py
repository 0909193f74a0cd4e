"""The raster store: scene grids, Cloud-Optimized GeoTIFF storage, block paging and window reads.

Knows nothing of learning. Coordinates are in the scene CRS (projected, metres); raster
indices are (row, col) from the upper-left corner.
"""
