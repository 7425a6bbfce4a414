"""Terrain: digital elevation models georeferenced on the Moon sphere.

A :class:`Dem` is a north-up grid of heights above the reference sphere [m] (NaN where the
source has no data), with its affine transform and projected CRS. Real rasters are read with
rasterio (GeoTIFF, PDS3 ``.LBL``/``.IMG``, ISIS3 ``.cub``; anything GDAL opens with a CRS),
honouring the band's scale/offset and nodata; synthetic lunar terrain comes from
:mod:`sim.terrain.synthetic` in a polar stereographic CRS centred where the scene says. Map <->
planetocentric lat/lon goes through pyproj and the raster's own CRS, never through
``x = R * lon`` shortcuts.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from pathlib import Path

import numpy as np
import pyproj
from affine import Affine

from sim.geometry import body_from_latlon, latlon_from_body
from sim.terrain.crs import branch_transformer, check_dem_crs, nearest_branch_lon_deg
from sim.terrain.errors import TerrainError

__all__ = ["TerrainError", "Dem", "read_dem", "polar_stereographic_crs", "WindowedRaster", "warn_implausible_relief"]


@dataclass(frozen=True, eq=False)
class Dem:
    """A north-up elevation grid on the Moon sphere.

    Attributes
    ----------
    elevation_m : (rows, cols) float32
        Height above the reference sphere [m]; NaN = no data.
    transform : affine.Affine
        Pixel (col, row) corner -> map (x, y) [m].
    crs_wkt : str
        The map CRS (WKT).
    radius_m : float
        Reference sphere radius used to place heights in the body frame [m].
    source : str
        Where the DEM came from (path or ``synthetic``).
    """

    elevation_m: np.ndarray
    transform: Affine
    crs_wkt: str
    radius_m: float
    source: str = "synthetic"
    meta: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.elevation_m.shape)

    @property
    def pixel_size_m(self) -> float:
        """Mean of the absolute x/y pixel sizes [m]."""
        return 0.5 * (abs(self.transform.a) + abs(self.transform.e))

    @cached_property
    def crs(self) -> pyproj.CRS:
        return pyproj.CRS.from_wkt(self.crs_wkt)

    @cached_property
    def _to_lonlat(self) -> pyproj.Transformer:
        return pyproj.Transformer.from_crs(self.crs, self.crs.geodetic_crs, always_xy=True)

    @cached_property
    def _from_lonlat(self) -> pyproj.Transformer:
        # longitude wrapping off (+over): map_from_latlon picks the branch of the raster itself
        return branch_transformer(self.crs_wkt)

    @cached_property
    def _branch_lon_deg(self) -> float:
        """Longitude [deg] of the grid centre on the branch of the raster's map x (see :mod:`sim.terrain.crs`)."""
        rows, cols = self.shape
        xc, yc = self.map_from_pixel((rows - 1) / 2, (cols - 1) / 2)
        lon, _ = self._from_lonlat.transform(float(xc), float(yc), direction="INVERSE")
        if not np.isfinite(lon):  # the centre is off the projection's domain: no branch to prefer
            lon = 0.0
        return float(lon)

    @cached_property
    def wraps_in_longitude(self) -> bool:
        """Whether the columns span exactly one turn of longitude (a global raster on a periodic
        projection, e.g. LOLA LDEM_4): the column after the last is the first one again, so the
        mesh closes the seam between them (:func:`sim.terrain.mesh.mesh_dem`)."""
        rows, cols = self.shape
        if cols < 3:
            return False
        r = np.array([0.0, (rows - 1) / 2.0, rows - 1.0])
        with np.errstate(invalid="ignore"):
            first = self.body_from_map(*self.map_from_pixel(r, np.zeros(3)), np.zeros(3))
            after_last = self.body_from_map(*self.map_from_pixel(r, np.full(3, float(cols))), np.zeros(3))
        gap = np.linalg.norm(first - after_last, axis=-1)
        return bool(np.all(gap < 1e-3 * self.pixel_size_m))

    def map_from_pixel(self, row, col):
        """Map coordinates [m] of pixel centres (fractional rows/cols allowed).

        Parameters
        ----------
        row, col : (...) float

        Returns
        -------
        x_m, y_m : (...) float64
        """
        row = np.asarray(row, dtype=np.float64)
        col = np.asarray(col, dtype=np.float64)
        t = self.transform
        x = t.c + t.a * (col + 0.5) + t.b * (row + 0.5)
        y = t.f + t.d * (col + 0.5) + t.e * (row + 0.5)
        return x, y

    def pixel_from_map(self, x_m, y_m):
        """Fractional (row, col) of map points (pixel centres are integers)."""
        inv = ~self.transform
        x = np.asarray(x_m, dtype=np.float64)
        y = np.asarray(y_m, dtype=np.float64)
        col = inv.a * x + inv.b * y + inv.c - 0.5
        row = inv.d * x + inv.e * y + inv.f - 0.5
        return row, col

    def latlon_from_map(self, x_m, y_m):
        """Planetocentric latitude and east longitude [rad] of map points."""
        lon, lat = self._to_lonlat.transform(np.asarray(x_m, np.float64), np.asarray(y_m, np.float64))
        return np.radians(lat), np.radians(lon)

    def map_from_latlon(self, lat_rad, lon_rad):
        """Map coordinates [m] of planetocentric lat/lon [rad], on the raster's longitude branch.

        A periodic (cylindrical) projection gives each longitude a map x on every branch
        ``x + k * 2 pi R``; this returns the one within half a turn of the grid centre, so an
        equirectangular raster with ``lon_0 = 180``, a global raster and one that crosses the
        antimeridian all find their own pixels (:mod:`sim.terrain.crs`).

        Parameters
        ----------
        lat_rad, lon_rad : (...) float
            Planetocentric latitude and east longitude [rad].

        Returns
        -------
        x_m, y_m : (...) float64
            Map coordinates [m] in the DEM's CRS.
        """
        lon_deg = nearest_branch_lon_deg(np.degrees(np.asarray(lon_rad, np.float64)), self._branch_lon_deg)
        x, y = self._from_lonlat.transform(lon_deg, np.degrees(np.asarray(lat_rad, np.float64)))
        return np.asarray(x), np.asarray(y)

    def map_from_body(self, pos_body_m):
        """Map x, y [m] and height above the sphere [m] of body-frame points.

        Parameters
        ----------
        pos_body_m : (..., 3) float

        Returns
        -------
        x_m, y_m, elev_m : (...) float64
        """
        lat, lon, h = latlon_from_body(pos_body_m, self.radius_m)
        x, y = self.map_from_latlon(lat, lon)
        return x, y, h

    def body_from_map(self, x_m, y_m, elev_m):
        """Body-frame points [m] (..., 3) of map points with heights above the sphere."""
        lat, lon = self.latlon_from_map(x_m, y_m)
        return body_from_latlon(lat, lon, elev_m, self.radius_m)

    def body_from_pixel(self, row, col, elev_m=None):
        """Body-frame points of pixel centres, at the DEM height unless ``elev_m`` is given."""
        x, y = self.map_from_pixel(row, col)
        if elev_m is None:
            elev_m = self.elevation_m[np.asarray(row, int), np.asarray(col, int)]
        return self.body_from_map(x, y, elev_m)

    def elevation_at_map(self, x_m, y_m) -> np.ndarray:
        """Bilinear height [m] at map points; NaN outside the grid or next to no-data."""
        from scipy.ndimage import map_coordinates

        row, col = self.pixel_from_map(x_m, y_m)
        shp = np.shape(row)
        row = np.ravel(row)
        col = np.ravel(col)
        out = map_coordinates(self.elevation_m.astype(np.float64), [row, col], order=1, mode="constant",
                              cval=np.nan, prefilter=False)
        rows, cols = self.shape
        out[(row < 0) | (col < 0) | (row > rows - 1) | (col > cols - 1)] = np.nan
        return out.reshape(shp)

    def center_latlon(self):
        """Planetocentric lat/lon [rad] of the grid centre."""
        rows, cols = self.shape
        return self.latlon_from_map(*self.map_from_pixel((rows - 1) / 2, (cols - 1) / 2))


@lru_cache(maxsize=64)
def polar_stereographic_crs(*, center_lat_deg: float, center_lon_deg: float, radius_m: float) -> pyproj.CRS:
    """Polar stereographic CRS on the Moon sphere, on the pole of ``center_lat_deg``'s hemisphere.

    ``lon_0`` is the centre longitude, so the map's +y axis points from the pole towards the
    centre (south pole) or away from it (north pole), and the centre lies on x = 0. Scale is
    true at the pole (variant B with the standard parallel at the pole).
    """
    # Written as PROJJSON: the same CRS as pyproj's CustomDatum / PolarStereographicBConversion
    # classes give (tests/test_terrain.py compares the two), without their ~0.5-1 s first
    # lookup in PROJ's database.
    lat0 = -90.0 if center_lat_deg <= 0 else 90.0
    pole = "south" if lat0 < 0 else "north"

    def num(x: float):
        return int(x) if float(x).is_integer() else float(x)

    def axis(name, abbreviation, direction, unit):
        return {"name": name, "abbreviation": abbreviation, "direction": direction, "unit": unit}

    def param(name, value, unit, code):
        return {"name": name, "value": num(value), "unit": unit, "id": {"authority": "EPSG", "code": code}}

    projjson = {
        "$schema": "https://proj.org/schemas/v0.7/projjson.schema.json",
        "type": "ProjectedCRS",
        "name": f"Moon {pole} polar stereographic (lon_0 = {center_lon_deg:.12g})",
        "base_crs": {
            "name": f"Moon (sphere R = {radius_m:.12g} m)",
            "datum": {"type": "GeodeticReferenceFrame", "name": "Moon",
                      "ellipsoid": {"name": "Moon sphere", "radius": num(radius_m)}},
            "coordinate_system": {"subtype": "ellipsoidal",
                                  "axis": [axis("Longitude", "lon", "east", "degree"),
                                           axis("Latitude", "lat", "north", "degree")]},
        },
        "conversion": {
            "name": "unknown",
            "method": {"name": "Polar Stereographic (variant B)", "id": {"authority": "EPSG", "code": 9829}},
            "parameters": [param("Latitude of standard parallel", lat0, "degree", 8832),
                           param("Longitude of origin", center_lon_deg, "degree", 8833),
                           param("False easting", 0.0, "metre", 8806),
                           param("False northing", 0.0, "metre", 8807)],
        },
        "coordinate_system": {"subtype": "Cartesian",
                              "axis": [axis("Easting", "E", "east", "metre"),
                                       axis("Northing", "N", "north", "metre")]},
    }
    return pyproj.CRS.from_json_dict(projjson)


def read_dem(path: str | Path, *, radius_m: float = 1737400.0, band: int = 1, scale: float | None = None,
             offset: float | None = None, vertical: str = "auto", window_px=None,
             max_pixels: int = 64_000_000) -> Dem:
    """Read a DEM raster with rasterio and return heights above the sphere.

    Parameters
    ----------
    path : str or pathlib.Path
        GeoTIFF, PDS3 label, ISIS3 cube, ... (anything GDAL opens) with a CRS.
    radius_m : float
        Body radius [m]: heights are placed on this sphere.
    band : int
        1-based band index.
    scale, offset : float, optional
        Override the band's scale/offset metadata (value = DN * scale + offset).
    vertical : {"auto", "height", "radius"}
        Whether scaled values are heights above the sphere or radii from the centre (then
        ``radius_m`` is subtracted). ``auto``: radius when the median exceeds ``radius_m / 2``
        (LOLA GDR and ISIS radius cubes, whose offset is the sphere radius).
    window_px : (row0, col0, rows, cols), optional
        Read only this window.
    max_pixels : int
        Refuse (before reading anything) windows larger than this.

    Raises
    ------
    TerrainError
        File missing, unreadable or corrupt, no CRS, bad band or window, too large, or no data.
    """
    import rasterio
    from rasterio.errors import RasterioIOError
    from rasterio.windows import Window

    path = Path(path)
    if not path.exists():
        raise TerrainError(f"{path}: DEM file not found; allowed: an existing raster file ({_FORMATS}); relative "
                           "paths resolve against the scene file's folder")
    if path.is_dir():
        raise TerrainError(f"{path}: is a directory; allowed: a raster file ({_FORMATS})")
    if vertical not in ("auto", "height", "radius"):
        raise TerrainError(f"dem.vertical: {vertical!r} is not one of 'auto', 'height', 'radius'")
    try:
        ds = rasterio.open(path)
    except (RasterioIOError, OSError, ValueError) as err:
        raise TerrainError(f"{path}: cannot open as a raster ({err}); allowed: {_FORMATS}") from None
    with ds:
        if ds.crs is None:
            raise TerrainError(f"{path}: raster has no CRS; a DEM must be georeferenced "
                               "(GeoTIFF with a CRS, PDS3 label or ISIS3 cube with a map projection)")
        check_dem_crs(pyproj.CRS.from_user_input(ds.crs), radius_m=radius_m, what=str(path))
        if not (1 <= band <= ds.count):
            raise TerrainError(f"{path}: dem.band = {band} but the raster has {ds.count} band(s); "
                               f"allowed: 1..{ds.count}")
        if ds.transform.b != 0 or ds.transform.d != 0 or ds.transform.e >= 0 or ds.transform.a <= 0:
            raise TerrainError(f"{path}: only north-up rasters are supported (transform {tuple(ds.transform)[:6]})")
        if ds.height < 2 or ds.width < 2:
            raise TerrainError(f"{path}: raster is {ds.height} x {ds.width} pixels; a DEM needs at least 2 x 2")
        if window_px is None:
            win = Window(0, 0, ds.width, ds.height)
        else:
            r0, c0, nr, nc = (int(v) for v in window_px)
            if r0 < 0 or c0 < 0 or nr < 2 or nc < 2 or r0 + nr > ds.height or c0 + nc > ds.width:
                raise TerrainError(f"{path}: dem.window_px = {list(window_px)} is outside the raster "
                                   f"({ds.height} rows x {ds.width} cols); allowed: row0 + rows <= {ds.height}, "
                                   f"col0 + cols <= {ds.width}, rows and cols >= 2")
            win = Window(c0, r0, nc, nr)
        n_pix = int(win.width) * int(win.height)
        if n_pix > max_pixels:
            raise TerrainError(f"{path}: {int(win.height)} x {int(win.width)} = {n_pix} pixels exceeds "
                               f"dem.max_pixels = {max_pixels}; read a window (dem.window_px) or raise the limit")
        _check_raw_size(ds, path)
        try:
            dn = ds.read(band, window=win, masked=True)
        except (RasterioIOError, OSError, ValueError) as err:
            why = str(err.__cause__) if err.__cause__ is not None else str(err)  # rasterio: "see previous"
            raise TerrainError(f"{path}: cannot read band {band} ({why}); the file may be truncated or corrupt") from None
        except MemoryError:
            raise TerrainError(f"{path}: not enough memory to read {int(win.height)} x {int(win.width)} pixels; "
                               "read a window (dem.window_px)") from None
        sc = float(ds.scales[band - 1]) if scale is None else float(scale)
        of = float(ds.offsets[band - 1]) if offset is None else float(offset)
        transform = ds.window_transform(win)
        crs_wkt = ds.crs.to_wkt()
        meta = {"driver": ds.driver, "dtype": ds.dtypes[band - 1], "nodata": ds.nodata, "scale": sc, "offset": of,
                "raster_shape": [ds.height, ds.width]}
    with np.errstate(invalid="ignore", over="ignore"):
        values = dn.astype(np.float64).filled(np.nan) * sc + of
    values[~np.isfinite(values)] = np.nan
    if not np.any(np.isfinite(values)):
        raise TerrainError(f"{path}: every pixel of band {band} is no-data")
    is_radius = vertical == "radius" or (vertical == "auto" and np.nanmedian(values) > 0.5 * radius_m)
    if is_radius:
        values = values - radius_m
    if np.nanmax(np.abs(values)) > 0.1 * radius_m:
        raise TerrainError(f"{path}: heights up to {np.nanmax(np.abs(values)):.4g} m above/below the sphere of "
                           f"R = {radius_m} m are implausible; check dem.vertical, dem.scale and dem.offset")
    meta["vertical"] = "radius" if is_radius else "height"
    warn_implausible_relief(values, radius_m=radius_m, scale=sc, what=str(path), window_px=window_px)
    return Dem(elevation_m=values.astype(np.float32), transform=transform, crs_wkt=crs_wkt, radius_m=radius_m,
               source=str(path), meta=meta)


#: Heights beyond this fraction of the body radius above or below the sphere get a warning: the
#: Moon's extremes are -9.1 km (Antoniadi) and +10.8 km (Selenean summit), 0.6 % of R; Mars's
#: 0.6 % too. 1.2 % (21 km on the Moon) leaves room for any real lunar product.
RELIEF_WARN_FRACTION = 0.012

_relief_warned: set = set()


def warn_implausible_relief(height_m: np.ndarray, *, radius_m: float, scale: float, what: str,
                            window_px=None) -> list[str]:
    """Warn (RuntimeWarning, once per file and kind) about relief no real body surface has.

    A DEM whose scale is 0 (every pixel the offset: flat), or with heights beyond
    :data:`RELIEF_WARN_FRACTION` of the radius above or below the sphere (a spike, a wrong
    offset or vertical datum), still runs, but is almost certainly a scaling mistake.

    Parameters
    ----------
    height_m : (rows, cols) float
        Heights above the sphere [m] (NaN = no data).
    radius_m : float
        Body radius [m].
    scale : float
        The DN scale that was applied.
    what : str
        The file, named in the message.
    window_px : (row0, col0, rows, cols), optional
        The window read (its offset makes pixel indices refer to the whole raster).

    Returns
    -------
    list of str
        The messages (also those already warned about for this file).
    """
    import warnings

    r0, c0 = (int(window_px[0]), int(window_px[1])) if window_px is not None else (0, 0)
    lim = RELIEF_WARN_FRACTION * radius_m
    msgs = []
    if scale == 0.0:
        msgs.append(("scale", f"{what}: dem.scale is 0, so every pixel is the offset and the DEM is flat; "
                              "check dem.scale (the file's own scale applies when dem.scale is not set)"))
    finite = np.where(np.isfinite(height_m), height_m, np.nan)
    for kind, k in (("high", np.nanargmax(finite)), ("low", np.nanargmin(finite))):
        v = float(finite.flat[k])
        if abs(v) > lim:
            r, c = np.unravel_index(k, finite.shape)
            side = "above" if v > 0 else "below"
            msgs.append((kind, f"{what}: a height of {v:.4g} m ({abs(v) / 1e3:.1f} km {side} the sphere of R = "
                               f"{radius_m:.0f} m, at row {int(r) + r0}, col {int(c) + c0}) is implausible relief for "
                               f"the body (the Moon spans -9.1 to +10.8 km; warning beyond {lim / 1e3:.1f} km = "
                               f"{RELIEF_WARN_FRACTION:.1%} of R); check dem.scale, dem.offset and dem.vertical"))
    for kind, msg in msgs:
        if (what, kind) not in _relief_warned:
            _relief_warned.add((what, kind))
            warnings.warn(msg, RuntimeWarning, stacklevel=3)
    return [m for _, m in msgs]


#: GDAL drivers whose image data is stored uncompressed (size is known from the header).
_RAW_DRIVERS = frozenset({"PDS", "PDS4", "ISIS2", "ISIS3", "ENVI", "EHdr", "VICAR", "GenBin", "ISCE", "RAW", "BT",
                          "LAN", "MFF", "FIT", "GSBG", "NDF", "PAux", "CPG", "DOQ1", "DOQ2"})


_FORMATS = "GeoTIFF, PDS3 .LBL/.IMG, ISIS3 .cub or another GDAL raster with a CRS"


class WindowedRaster:
    """One band of a georeferenced raster, sampled at map points by windowed reads (rasterio).

    Each call reads only the window that holds the points (plus one pixel for the bilinear
    stencil), so a map as large as the DEM never sits in memory; the interpolation is
    :meth:`Dem.elevation_at_map`'s (bilinear between pixel centres, NaN outside the raster or
    next to no-data).

    Parameters
    ----------
    path : str or pathlib.Path
        Raster file (anything GDAL opens, with a CRS, north-up).
    key : str
        Scene key named in errors (e.g. ``"surface.albedo_path"``).
    crs_wkt : str, optional
        The raster must be in this CRS (the DEM's): TerrainError otherwise.
    valid_range : (float, float), optional
        Allowed values; a window holding others raises TerrainError naming the file.
    band : int
        1-based band.
    """

    def __init__(self, path, *, key: str, crs_wkt: str | None = None, valid_range=None, band: int = 1):
        import rasterio
        from rasterio.errors import RasterioIOError

        self.path, self.key, self.band = Path(path), key, int(band)
        self.valid_range = None if valid_range is None else (float(valid_range[0]), float(valid_range[1]))
        if not self.path.is_file():
            raise TerrainError(f"{key}: {self.path}: file not found; allowed: an existing raster file ({_FORMATS})")
        try:
            with rasterio.open(self.path) as ds:
                if ds.crs is None:
                    raise TerrainError(f"{key}: {self.path}: raster has no CRS; allowed: a georeferenced raster")
                if ds.transform.b != 0 or ds.transform.d != 0 or ds.transform.e >= 0 or ds.transform.a <= 0:
                    raise TerrainError(f"{key}: {self.path}: only north-up rasters are supported "
                                       f"(transform {tuple(ds.transform)[:6]})")
                if not 1 <= self.band <= ds.count:
                    raise TerrainError(f"{key}: {self.path}: band {self.band} but the raster has {ds.count}")
                self.transform, self.shape = ds.transform, (int(ds.height), int(ds.width))
                self.crs_wkt = ds.crs.to_wkt()
                self.scale, self.offset = float(ds.scales[self.band - 1]), float(ds.offsets[self.band - 1])
        except (RasterioIOError, OSError) as err:
            raise TerrainError(f"{key}: {self.path}: cannot open as a raster ({err}); allowed: {_FORMATS}") from None
        if crs_wkt is not None and not self._same_crs(crs_wkt):
            raise TerrainError(f"{key}: {self.path}: raster must be aligned to the DEM: it is in another CRS "
                               f"({pyproj.CRS.from_wkt(self.crs_wkt).name!r}); allowed: the DEM's CRS "
                               f"({pyproj.CRS.from_wkt(crs_wkt).name!r})")

    def _same_crs(self, crs_wkt: str) -> bool:
        """Whether ``crs_wkt`` maps like the raster's CRS (to 1 mm at its corners and centre).

        A GeoTIFF round trip can rewrite a CRS in an equivalent form (polar stereographic
        variant B at the pole as variant A, say), which ``CRS.equals`` calls different.
        """
        mine, other = pyproj.CRS.from_wkt(self.crs_wkt), pyproj.CRS.from_wkt(crs_wkt)
        if mine.equals(other, ignore_axis_order=True):
            return True
        rows, cols = self.shape
        px, py = np.meshgrid([0.0, cols / 2.0, cols], [0.0, rows / 2.0, rows])
        x, y = self.transform @ (px.ravel(), py.ravel())
        try:
            lon, lat = branch_transformer(self.crs_wkt).transform(x, y, direction="INVERSE")
            # the other CRS's map x on the branch of this raster (periodic projections, lon_0 = 180 ...)
            x2, y2 = branch_transformer(crs_wkt).transform(nearest_branch_lon_deg(lon, float(np.asarray(lon)[4])), lat)
        except pyproj.exceptions.ProjError:
            return False
        return bool(np.all(np.hypot(np.asarray(x2) - x, np.asarray(y2) - y) < 1e-3))

    def at_map(self, x_m, y_m) -> np.ndarray:
        """Bilinear values at map points; NaN outside the raster or next to no-data.

        Parameters
        ----------
        x_m, y_m : array_like
            Map coordinates [m] in the raster's CRS (same shape).

        Returns
        -------
        numpy.ndarray
            float64, the shape of ``x_m``.
        """
        import rasterio
        from rasterio.windows import Window
        from scipy.ndimage import map_coordinates

        inv = ~self.transform
        x, y = np.asarray(x_m, np.float64), np.asarray(y_m, np.float64)
        col = (inv.a * x + inv.b * y + inv.c - 0.5).ravel()
        row = (inv.d * x + inv.e * y + inv.f - 0.5).ravel()
        rows, cols = self.shape
        out = np.full(row.shape, np.nan)
        inside = np.isfinite(row) & np.isfinite(col) & (row >= 0) & (col >= 0) & (row <= rows - 1) & (col <= cols - 1)
        if inside.any():
            r0, c0 = int(np.floor(row[inside].min())), int(np.floor(col[inside].min()))
            r1 = min(rows - 1, int(np.floor(row[inside].max())) + 1)
            c1 = min(cols - 1, int(np.floor(col[inside].max())) + 1)
            with rasterio.open(self.path) as ds:
                dn = ds.read(self.band, window=Window(c0, r0, c1 - c0 + 1, r1 - r0 + 1), masked=True)
            with np.errstate(invalid="ignore", over="ignore"):
                vals = dn.astype(np.float64).filled(np.nan) * self.scale + self.offset
            vals[~np.isfinite(vals)] = np.nan
            if self.valid_range is not None:
                lo, hi = self.valid_range
                v = vals[np.isfinite(vals)]
                if v.size and (v.min() < lo or v.max() > hi):
                    raise TerrainError(f"{self.key}: {self.path}: values must lie in {lo:g}-{hi:g} "
                                       f"(found {v.min():.3g}..{v.max():.3g} in rows {r0}-{r1}, cols {c0}-{c1})")
            out[inside] = map_coordinates(vals, [row[inside] - r0, col[inside] - c0], order=1, mode="constant",
                                          cval=np.nan, prefilter=False)
        return out.reshape(np.shape(x))


def _check_raw_size(ds, path: Path) -> None:
    """Refuse raw (uncompressed) rasters whose image file is shorter than the header declares.

    GDAL's raw drivers return zeros, not an error, for rows past the end of a short file, which
    would silently become flat terrain.
    """
    if ds.driver not in _RAW_DRIVERS:
        return
    files = [Path(f) for f in (ds.files or [])]
    data_files = [f for f in files if f.resolve() != path.resolve()] or files
    try:
        have = max(f.stat().st_size for f in data_files) if data_files else 0
    except OSError as err:
        raise TerrainError(f"{path}: cannot stat the image file ({err})") from None
    itemsize = max(np.dtype(t).itemsize for t in ds.dtypes)
    need = int(ds.width) * int(ds.height) * int(ds.count) * itemsize
    if have < need:
        raise TerrainError(f"{path}: the image data is truncated: {ds.height} x {ds.width} x {ds.count} band(s) of "
                           f"{itemsize}-byte samples need {need} bytes but the image file has {have}")
