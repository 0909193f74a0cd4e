"""The raster store: scene grids, Cloud-Optimized GeoTIFF storage, block paging and window reads.

Knows nothing of learning. Coordinates are in the scene CRS (projected, metres); raster
indices are (row, col) from the upper-left corner.
"""

import ctypes

import rasterio._base

# GDAL's own block cache defaults to 5% of RAM and would make memory grow with the scene;
# the paging cache (tiles.cache) is the one meant to hold decoded blocks. GDAL reads the
# GDAL_CACHEMAX setting once, on first use, so the limit is set through its C API — after
# that first use, which would otherwise overwrite it.
GDAL_CACHE_BYTES = 64 * 1024 * 1024
_gdal = ctypes.CDLL(rasterio._base.__file__)
_gdal.GDALGetCacheMax64.restype = ctypes.c_int64
_gdal.GDALSetCacheMax64.argtypes = [ctypes.c_int64]
_gdal.GDALGetCacheMax64()
_gdal.GDALSetCacheMax64(GDAL_CACHE_BYTES)
