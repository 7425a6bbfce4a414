"""Campaign files: a base scene expanded over a grid into cases (each simulated and scored by TRN).

Each case builds a scene, simulates it in memory (no dataset is written), runs the reference
Active TRN (:mod:`sim.trn`) on the flight-side columns, scores the fix against truth and
returns one row; rows land in one Parquet table with the case parameters, the valid flag,
the errors in metres and map pixels, and timings. This is how the seed white paper's
Table 6-1 (10,000 cases) and its sensitivity studies are reproduced [1]_.

Campaign file (TOML)
--------------------
::
    name = "table6_1_small"                 # required, [A-Za-z0-9_.-]
    description = "..."                     # optional, free text
    base = "../table6_1/row_20m.toml"       # base scene, relative to this file
    out_dir = "../../renders/campaigns/x"   # default: <this file's folder>/<name>_results
    kind = "table6_1"                       # report layout: "table6_1" | "sensitivity"
    vary = "lidar.range_noise_m"            # sensitivity: the column the report tabulates
    terrain = "map"          # "map": truth terrain from terrain_seed and the [dem] section only
                             # (the case seed then varies lidar, map-distortion and navigation
                             # noise); "scene": from the scene seed, as `sim run` does
    terrain_seed = 2022
    crop = true              # synthetic truth DEM generated only in a window around the case's
                             # footprints (found by casting on a coarse copy of the map)
    crop_margin = 2.0        # window margin = crop_margin x TRN search bound + 16 px
    follow_map = true        # a linear trajectory's start moves with dem.synthetic.center_lat/lon_deg
    altitude_above_terrain = true  # start_altitude_m counts from the median terrain under the
                                   # nominal footprint track (not from the sphere)
    batch_size = 8           # finished cases per results part file

    [grid]                   # cases = product of these lists x rows; first key varies slowest
    seed = [0, 1]
    location = {along_px = [-100, 0, 100], cross_px = [-200, 200]}   # or [[along, cross], ...]
    "dem.synthetic.center_lon_deg" = [0.0, 45.0]
    "trn.min_peak_ratio" = [1.05, 1.2]     # trn.<TrnConfig field>, trn.return = "average"|"first"

    [[rows]]                 # optional linked parameters; rows vary fastest
    label = "60 m"           # row name (report groups by it)
    base = "../table6_1/row_60m.toml"      # optional per-row base scene
    meta = {lat_band_deg_s = "60-75"}      # free columns copied to the results (meta.<key>)
    "onboard_map.distortion_px" = 2.0      # any dotted scene key or trn.* key

    [trn]                    # TrnConfig overrides for every case (after config_from_manifest)
    min_peak_ratio = 1.05

Two more settings: ``independent_noise = true`` gives every case its own scene seed, a hash
of its ``seed`` value and its other parameters except the ``vary`` one (so the noise differs
between maps and locations but is paired across the values of the varied parameter; the
scene seed is the ``scene_seed`` column); ``order = "shuffled"`` runs the grid combinations
in a fixed pseudo-random order (rows still fastest), so a partial run (``--limit``, or an
interrupted one) samples the whole grid evenly. Defaults: kind "sensitivity", vary none
(report by row), terrain "map", terrain_seed 0, crop true, crop_margin 2.0, follow_map true,
altitude_above_terrain false, independent_noise false, order "grid", batch_size 8.
Each case's TRN configuration is :func:`sim.trn.config_from_manifest` of its resolved scene
(search bound from the navigation biases, consistency threshold, noise) with ``[trn]`` and
``trn.*`` overrides on top; ``trn.return = "first"`` rebuilds the measured points from the
first-return ranges (``range_first_m`` along ``dir_nav``) instead of ``point_nav_*``.

Keys of ``[grid]`` and ``[[rows]]`` are dotted scene keys (scene.md), ``seed``, ``trn.*``, or
``location``: the trajectory start moved by ``along_px`` map pixels along the heading and
``cross_px`` to its right (great circle; the heading is kept). Every case has a stable
``case_id`` (hash of its merged scene, TRN settings and campaign settings, below), so a
restarted campaign skips exactly the finished cases.

Validation
----------
The file is a frozen pydantic model, :class:`CampaignFile` (rows :class:`CampaignRow`), built
like the scene's sections (:mod:`sim.scene`): unknown keys, wrong TOML types and bad values
raise :class:`CampaignError` naming the file, the key (``rows[1]."lidar.prf_hz"``) and what
is allowed (``sim`` exits with status 2). Types are strict (no ``"1"`` for 1, no 1 for
``true``, no 1.0 for an integer) and values are kept exactly as written (an integer
``crop_margin`` or grid value stays an integer), because they are hashed into the case ids;
``location`` alone is normalised, to ``[along_px, cross_px]`` float pairs. A dotted key is
checked here down to its section; the rest of it and its values are checked by
:func:`sim.scene.parse_scene` of the first case of every row and value (:func:`expand_cases`).

Case ids
--------
``case_id`` is :func:`sim.campaign.ids.stable_hash` of ``{"scene", "trn", "trn_return",
"location", "settings"}``: the first 16 hex digits of the SHA-256 of its JSON with sorted keys,
separators ``(",", ":")`` and ``default=str``. ``scene`` is the case's merged scene dictionary
(the row's base scene TOML with the case's values set at their dotted keys, the start moved
with the map by ``follow_map``, the scene seed below, ``output`` rerun / exr / per_ray /
waveforms false and no ``dir``, ``raycast.threads = 1``); ``trn`` the ``[trn]`` table updated
by the ``trn.*`` values; ``trn_return`` ``"average"`` or ``"first"``; ``location`` the float
pair or null; ``settings`` ``terrain``, ``terrain_seed``, ``crop``, ``crop_margin`` and
``altitude_above_terrain``. With ``independent_noise`` the scene seed is ``int(stable_hash(pair),
16) >> 2``, ``pair`` = the case's [grid] values except the ``vary`` one, with ``"row"`` = the
row label when ``vary`` is a [grid] key, and ``"seed"`` = its ``seed`` value (else the base
scene's ``seed``, else 0). ``order = "shuffled"`` sorts the grid combinations by
``stable_hash([name, list(combination)])``.

Results directory: ``parts/*.parquet`` (one small file per batch of finished cases, written
to a temporary name and renamed), ``results.parquet`` (every current case once, rewritten
atomically at the end of a run), ``campaign.json`` and ``terrain_cache/`` (the truth maps,
shared by every worker, :mod:`sim.campaign.terrain_cache`; ``run_campaign(terrain_cache=)``). Executors: a local process pool
(default), or Dask distributed (``--dask --workers N`` starts a loopback LocalCluster,
``--scheduler tcp://host:port`` joins a cluster whose workers share the file system).

References
----------
.. [1] NASA HLS Program, "Active Terrain Relative Navigation for Sustained Lunar Landing",
   white paper, 2022 (seed ``000_2615c5a059933a5d``), sections 4.0-5.0 and Table 6-1.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import json
import re
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

from pydantic import AfterValidator, ConfigDict, Field, ValidationError, WrapValidator, model_validator

from sim.campaign import CampaignError
from sim.campaign.ids import stable_hash
from sim.config_errors import format_errors, short_repr
from sim.scene import Scene, SceneError, Section, parse_scene
from sim.tomlfile import read_toml_file
from sim.trn import TrnConfig

__all__ = ["CampaignError", "Campaign", "CampaignFile", "CampaignRow", "load_campaign", "parse_campaign",
           "expand_cases"]


#: The campaign settings, in the order of ``Campaign.settings`` (and of ``campaign.json``).
_SETTINGS = ("kind", "vary", "terrain", "terrain_seed", "crop", "crop_margin", "altitude_above_terrain",
             "follow_map", "independent_noise", "order", "batch_size")
_ROW_KEYS = ("label", "base", "meta")
_RETURNS = ("average", "first")
_NOT_CASE_KEYS = ("scene_path", "schema_version", "name")   # Scene fields a case may not set


# ------------------------------------------------------------------------- the file model

def _verbatim(value, handler):
    """Check ``value`` with the field's validator but keep it exactly as given.

    Strict pydantic still turns an integer into a float for a ``float`` field (2 -> 2.0);
    the campaign values are hashed into the case ids, so they must stay as written.
    """
    handler(value)
    return value


def _trn_fields() -> list[str]:
    return [f.name for f in dataclasses.fields(TrnConfig)]


def _case_key(key: str, *, in_row: bool) -> str:
    """``key`` if it may be a [grid] or [[rows]] key, else ValueError naming what is allowed."""
    if key in ("seed", "location", "trn.return"):
        return key
    if key.startswith("trn."):
        if key[4:] not in _trn_fields():
            close = difflib.get_close_matches(key[4:], _trn_fields(), n=1)
            hint = f"did you mean 'trn.{close[0]}'? " if close else ""
            raise ValueError(f"unknown TrnConfig field; {hint}allowed: trn.return, or trn.<field> with field in "
                             f"{_trn_fields()}")
        return key
    top = key.split(".")[0]
    if top not in Scene.model_fields or top in _NOT_CASE_KEYS:
        tops = [k for k in Scene.model_fields if k not in _NOT_CASE_KEYS] + ["seed", "location", "trn"]
        close = difflib.get_close_matches(top, tops, n=1)
        hint = f"did you mean {close[0]!r}? " if close and close[0] != top else ""
        row = "label, base, meta, " if in_row else ""
        raise ValueError(f"not a scene key; {hint}allowed: {row}seed, location, trn.return, trn.<TrnConfig field>, "
                         "or a dotted scene key such as 'lidar.range_noise_m' (see `sim schema`)")
    return key


def _trn_key(key: str) -> str:
    if key not in _trn_fields():
        close = difflib.get_close_matches(key, _trn_fields(), n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise ValueError(f"unknown TrnConfig field; {hint}allowed: {_trn_fields()}")
    return key


def _name(name: str) -> str:
    if not name or not all(c.isalnum() or c in "_.-" for c in name):
        raise ValueError("letters, digits and _ . - only")
    return name


GridKey = Annotated[str, AfterValidator(lambda k: _case_key(k, in_row=False))]
RowKey = Annotated[str, AfterValidator(lambda k: _case_key(k, in_row=True))]
TrnKey = Annotated[str, AfterValidator(_trn_key)]
#: The values of one [grid] key, kept as written (any TOML value; the scene checks them).
GridValues = Annotated[list[Any], Field(min_length=1, description="the values of this key, as written")]


def _pair(p, where: str) -> list[float]:
    if not (isinstance(p, list) and len(p) == 2
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in p)):
        raise ValueError(f"{where} = {short_repr(p)}: allowed: a pair [along_px, cross_px] of numbers")
    return [float(p[0]), float(p[1])]


def _locations(value, where: str) -> list[list[float]]:
    """A [grid] ``location`` value as ``[along_px, cross_px]`` pairs of floats (a table is expanded)."""
    if isinstance(value, dict):
        if set(value) - {"along_px", "cross_px"} or not value:
            raise ValueError(f"{where}: unknown key(s) {sorted(set(value) - {'along_px', 'cross_px'}) or '(empty)'}; "
                             "allowed: a table {along_px = [...], cross_px = [...]} (a missing one is [0])")
        along = value.get("along_px", [0.0])
        cross = value.get("cross_px", [0.0])
        if not all(isinstance(v, list) and v for v in (along, cross)):
            raise ValueError(f"{where}.along_px and {where}.cross_px: allowed: non-empty arrays of numbers")
        value = [[a, c] for a in along for c in cross]
    if not isinstance(value, list) or not value:
        raise ValueError(f"{where} = {short_repr(value)}: allowed: an array of [along_px, cross_px] pairs or a "
                         "table {along_px = [...], cross_px = [...]}")
    return [_pair(p, f"{where}[{i}]") for i, p in enumerate(value)]


class _CampaignSection(Section):
    model_config = ConfigDict(strict=True)


class CampaignRow(_CampaignSection):
    """One ``[[rows]]`` table: a set of linked values (rows vary fastest).

    Every key of the table other than ``label``, ``base`` and ``meta`` is an override (a dotted
    scene key, ``seed``, ``location`` or ``trn.*``), kept as written in :attr:`overrides`.
    """

    #: What a [[rows]] entry is, in error messages (``overrides`` is not a key of the file).
    allowed_text: ClassVar[str] = ("a table with keys label, base, meta and the row's dotted scene keys, seed, "
                                   "location, trn.*")

    label: str | None = Field(default=None, description="row name, the report groups by it (default row<i>)")
    base: str | None = Field(default=None, description="base scene of this row, relative to the campaign file")
    meta: dict[str, Any] = Field(default_factory=dict, description="free columns copied to the results (meta.<key>)")
    overrides: dict[RowKey, Any] = Field(default_factory=dict, description=(
        "the row's other keys: dotted scene keys, seed, location ([along_px, cross_px]), trn.*"))

    @model_validator(mode="before")
    @classmethod
    def _split(cls, data):
        if not isinstance(data, dict):
            return data
        out = {k: data[k] for k in _ROW_KEYS if k in data}
        out["overrides"] = {k: v for k, v in data.items() if k not in _ROW_KEYS}
        return out


class CampaignFile(_CampaignSection):
    """A campaign TOML file, validated strictly (see the module docstring for the keys).

    Values are checked as TOML types without conversion (a quoted number, a number for a
    boolean or a float for an integer is an error) and kept exactly as written, because they
    are hashed into the case ids; ``location`` is the one value normalised (to float pairs).
    """

    name: Annotated[str, AfterValidator(_name)] = Field(description="campaign name, [A-Za-z0-9_.-]")
    description: str | None = Field(default=None, description="free text")
    base: str | None = Field(default=None, description="base scene, relative to the campaign file")
    out_dir: str | None = Field(default=None, description="results directory (default <folder>/<name>_results)")
    kind: Literal["table6_1", "sensitivity"] = Field(default="sensitivity", description="report layout")
    vary: str | None = Field(default=None, description="sensitivity: the column the report tabulates")
    terrain: Literal["map", "scene"] = Field(default="map", description=(
        "map: truth terrain from terrain_seed and [dem] only; scene: from the scene seed"))
    terrain_seed: Annotated[int, Field(ge=0)] = 0
    crop: bool = Field(default=True, description="generate the truth DEM only around the case's footprints")
    crop_margin: Annotated[float, Field(ge=0.0), WrapValidator(_verbatim)] = Field(
        default=2.0, description="crop window margin = crop_margin x TRN search bound + 16 px")
    altitude_above_terrain: bool = Field(default=False, description=(
        "start_altitude_m counts from the median terrain under the nominal footprint track"))
    follow_map: bool = Field(default=True, description=(
        "a linear trajectory's start moves with dem.synthetic.center_lat/lon_deg"))
    independent_noise: bool = Field(default=False, description=(
        "every case its own scene seed, paired across the values of vary"))
    order: Literal["grid", "shuffled"] = Field(default="grid", description="run order of the grid combinations")
    batch_size: Annotated[int, Field(ge=1)] = Field(default=8, description="finished cases per results part file")
    grid: dict[GridKey, GridValues] = Field(default_factory=dict, description=(
        "key -> list of values; cases = their product x rows, first key slowest"))
    rows: Annotated[list[CampaignRow], Field(min_length=1)] = Field(
        default_factory=lambda: [CampaignRow()], description="linked values, one table per row ([[rows]])")
    trn: dict[TrnKey, Any] = Field(default_factory=dict, description="TrnConfig overrides for every case")

    @model_validator(mode="before")
    @classmethod
    def _location_pairs(cls, data):
        """``location`` in [grid] (pairs or a table) and in [[rows]] (one pair) -> float pairs."""
        if not isinstance(data, dict):
            return data
        data = dict(data)
        grid = data.get("grid")
        if isinstance(grid, dict) and "location" in grid:
            data["grid"] = {**grid, "location": _locations(grid["location"], "grid.location")}
        rows = data.get("rows")
        if isinstance(rows, list):
            data["rows"] = [{**r, "location": _pair(r["location"], f"rows[{i}].location")}
                            if isinstance(r, dict) and "location" in r else r for i, r in enumerate(rows)]
        return data

    @model_validator(mode="after")
    def _consistent(self):
        for i, r in enumerate(self.rows):
            if r.base is None and self.base is None:
                raise ValueError(f"rows[{i}]: no base scene: give base at the top level or in every [[rows]]")
            both = [k for k in r.overrides if k in self.grid]
            if both:
                raise ValueError(f"rows[{i}]: {both[0]!r} is both in [grid] and in a row; give it in one place")
            if "trn.return" in r.overrides and r.overrides["trn.return"] not in _RETURNS:
                raise ValueError(f'rows[{i}]."trn.return" = {short_repr(r.overrides["trn.return"])}: allowed: '
                                 f"{' or '.join(map(repr, _RETURNS))}")
        for v in self.grid.get("trn.return", []):
            if v not in _RETURNS:
                raise ValueError(f'grid."trn.return": value {short_repr(v)}: allowed: '
                                 f"{' or '.join(map(repr, _RETURNS))}")
        vary = self.vary
        if vary is not None and vary != "row" and vary not in self.grid and not any(
                vary in r.overrides or vary.startswith("meta.") and vary[5:] in r.meta for r in self.rows):
            raise ValueError(f"vary = {vary!r}: must be 'row', a key of [grid] or [[rows]], or meta.<key> of the "
                             "rows' meta")
        return self

    @property
    def settings(self) -> dict:
        """The campaign settings (``kind`` ... ``batch_size``) as written, defaults filled in."""
        return {k: getattr(self, k) for k in _SETTINGS}


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _fmt_campaign_loc(loc) -> str:
    """A campaign key path as written in the file: ``rows[1]."lidar.prf_hz"``, ``grid.seed``."""
    out = ""
    for i, part in enumerate(loc):
        if isinstance(part, int):
            out += f"[{part}]"
        elif part == "overrides" and i == 2 and loc[0] == "rows":   # a row's own keys
            continue
        else:
            text = part if _BARE_KEY.fullmatch(str(part)) else json.dumps(str(part))
            out += ("." if out else "") + text
    return out or "<campaign>"


# ------------------------------------------------------------------ the resolved campaign

@dataclasses.dataclass(frozen=True)
class Campaign:
    """A parsed campaign file with its paths resolved and base scenes read.

    Attributes
    ----------
    name : str
    path : pathlib.Path or None
        The campaign file.
    out_dir : pathlib.Path
    settings : dict
        ``kind``, ``vary``, ``terrain``, ``terrain_seed``, ``crop``, ``crop_margin``,
        ``altitude_above_terrain``, ``follow_map``, ``independent_noise``, ``order``,
        ``batch_size``.
    bases : dict
        Base scene path -> its TOML dictionary.
    grid : dict
        Key -> list of values (``location`` already expanded to ``[along_px, cross_px]`` pairs).
    rows : list of dict
        ``label``, ``base``, ``meta``, ``overrides``.
    trn : dict
        TrnConfig overrides for every case.
    spec : CampaignFile or None
        The validated file itself.
    """

    name: str
    path: Path | None
    out_dir: Path
    settings: dict
    bases: dict
    grid: dict
    rows: list
    trn: dict
    spec: CampaignFile | None = None


def _read_toml(path: Path, what: str, noun: str) -> dict:
    return read_toml_file(path, noun=noun, error=CampaignError, prefix=f"{what}: ")


def parse_campaign(data: dict, *, base_dir: Path | None = None, path: Path | None = None) -> Campaign:
    """Validate a campaign dictionary (as read from TOML) into a :class:`Campaign`.

    The dictionary is validated by :class:`CampaignFile` (strict, unknown keys refused), then
    the base scenes are read and the paths resolved.

    Parameters
    ----------
    data : dict
    base_dir : pathlib.Path, optional
        Folder relative paths resolve against (the campaign file's folder; default cwd).
    path : pathlib.Path, optional
        The campaign file, for messages and records.

    Raises
    ------
    CampaignError
        Naming the file, the key, the bad value and what is allowed.
    """
    src = str(path) if path else "<campaign>"
    if not isinstance(data, dict):
        raise CampaignError(f"{src}: a campaign must be a TOML table")
    try:
        spec = CampaignFile.model_validate(data, strict=True)
    except ValidationError as err:
        raise CampaignError(format_errors(err, src, root=CampaignFile, fmt_loc=_fmt_campaign_loc)) from None
    base_dir = Path(base_dir) if base_dir is not None else Path.cwd()
    out_dir = (base_dir / spec.out_dir).resolve() if spec.out_dir else (base_dir / f"{spec.name}_results").resolve()
    bases: dict = {}

    def load_base(rel: str, where: str) -> str:
        p = (base_dir / rel).resolve()
        if str(p) not in bases:
            bases[str(p)] = _read_toml(p, f"{src}: {where}", "base scene")
        return str(p)

    default_base = load_base(spec.base, "base") if spec.base is not None else None
    rows = [{"label": r.label if r.label is not None else f"row{i}",
             "base": load_base(r.base, f"rows[{i}].base") if r.base is not None else default_base,
             "meta": r.meta, "overrides": r.overrides} for i, r in enumerate(spec.rows)]
    return Campaign(name=spec.name, path=path, out_dir=out_dir, settings=spec.settings, bases=bases,
                    grid=dict(spec.grid), rows=rows, trn=dict(spec.trn), spec=spec)


def load_campaign(path) -> Campaign:
    """Read and validate a campaign TOML file (:func:`parse_campaign`)."""
    path = Path(path).resolve()
    return parse_campaign(_read_toml(path, "campaign", "campaign"), base_dir=path.parent, path=path)


def _source(campaign: Campaign) -> str:
    """The campaign's file for messages (its name when it was not read from a file)."""
    return str(campaign.path) if campaign.path else campaign.name


def _set_dotted(d: dict, key: str, value) -> None:
    parts = key.split(".")
    for p in parts[:-1]:
        nxt = d.get(p)
        if not isinstance(nxt, dict):
            nxt = d[p] = {}
        d = nxt
    d[parts[-1]] = value


def expand_cases(campaign: Campaign, *, validate: bool = True) -> list[dict]:
    """All cases of a campaign, in run order (first grid key slowest, rows fastest).

    Parameters
    ----------
    campaign : Campaign
    validate : bool
        Parse the scene of the first case of every row and of every grid value
        (:func:`sim.scene.parse_scene`), so a bad key fails before any work.

    Returns
    -------
    list of dict
        Picklable case specs: ``case_id``, ``index``, ``campaign``, ``row``, ``meta``,
        ``params`` (column -> value), ``scene`` (merged scene dictionary), ``base_dir``,
        ``trn``, ``trn_return``, ``location``, ``settings``.

    Raises
    ------
    CampaignError
        A case's scene does not validate, or two cases are identical.
    """
    import itertools

    keys = list(campaign.grid)
    combos = list(itertools.product(*(campaign.grid[k] for k in keys))) if keys else [()]
    if campaign.settings["order"] == "shuffled":   # a fixed pseudo-random order: any prefix samples the grid
        combos.sort(key=lambda c: stable_hash([campaign.name, list(c)]))
    vary = campaign.settings["vary"] or "row"
    st = {k: campaign.settings[k] for k in ("terrain", "terrain_seed", "crop", "crop_margin", "altitude_above_terrain")}
    cases, seen = [], {}
    for combo in combos:
        for row in campaign.rows:
            values = {**row["overrides"], **dict(zip(keys, combo))}
            scene = copy.deepcopy(campaign.bases[row["base"]])
            trn = dict(campaign.trn)
            trn_return, location = "average", None
            for k, v in values.items():
                if k == "location":
                    location = v
                elif k == "trn.return":
                    trn_return = v
                elif k.startswith("trn."):
                    trn[k[4:]] = v
                else:
                    _set_dotted(scene, k, v)
            if campaign.settings["follow_map"]:
                _follow_map(scene, campaign.bases[row["base"]], values)
            if campaign.settings["independent_noise"]:   # noise seed of this case, paired across `vary`
                pair = {k: v for k, v in values.items() if k != vary and k not in row["overrides"]}
                if vary in campaign.grid:             # rows are something else: not paired across them
                    pair["row"] = row["label"]
                pair["seed"] = values.get("seed", scene.get("seed", 0))
                scene["seed"] = int(stable_hash(pair), 16) >> 2
            if trn_return not in _RETURNS:
                raise CampaignError(f"{_source(campaign)}: trn.return = {trn_return!r}: allowed {_RETURNS}")
            scene.setdefault("output", {}).update({"rerun": False, "exr": False, "per_ray": False, "waveforms": False})
            scene["output"].pop("dir", None)
            scene.setdefault("raycast", {})["threads"] = 1
            payload = {"scene": scene, "trn": trn, "trn_return": trn_return, "location": location, "settings": st}
            cid = stable_hash(payload)
            if cid in seen:
                raise CampaignError(f"{_source(campaign)}: cases {seen[cid]} and {len(cases)} are identical "
                                    f"(values {values}); every grid/row combination must differ")
            seen[cid] = len(cases)
            params = {}
            for k, v in values.items():
                if k == "location":
                    params["location_along_px"], params["location_cross_px"] = v
                else:
                    params[k] = v if isinstance(v, (int, float, str, bool)) else json.dumps(v)
            params["scene_seed"] = scene.get("seed", 0)
            cases.append({"case_id": cid, "index": len(cases), "campaign": campaign.name, "row": row["label"],
                          "meta": row["meta"], "params": params, "scene": scene,
                          "base_dir": str(Path(row["base"]).parent), "trn": trn, "trn_return": trn_return,
                          "location": location, "settings": st})
    if validate:
        _validate(campaign, cases)
    return cases


def _follow_map(scene: dict, base: dict, values: dict) -> None:
    """Move a linear trajectory's start with the synthetic map centre (unless it is set itself)."""
    syn, syn0 = scene.get("dem", {}).get("synthetic"), base.get("dem", {}).get("synthetic")
    traj = scene.get("trajectory", {})
    if not syn or not syn0 or traj.get("kind", "linear") != "linear":
        return
    for key, start in (("center_lat_deg", "start_lat_deg"), ("center_lon_deg", "start_lon_deg")):
        d = float(syn.get(key, 0.0)) - float(syn0.get(key, 0.0))
        if d and f"trajectory.{start}" not in values and start in traj:
            traj[start] = float(traj[start]) + d
            if start == "start_lon_deg" and traj[start] > 360.0:
                traj[start] -= 360.0


def _validate(campaign: Campaign, cases: list[dict]) -> None:
    firsts, picked = set(), []
    for c in cases:   # the first case of every row and of every (row, key, value)
        parts = {(c["row"],)} | {(c["row"], k, json.dumps(v)) for k, v in c["params"].items() if k != "scene_seed"}
        if parts - firsts:
            firsts |= parts
            picked.append(c)
    for c in picked:
        where = f"{_source(campaign)}: case {c['index']} (row {c['row']!r}, {c['params']})"
        try:
            parse_scene(c["scene"], base_dir=Path(c["base_dir"]), source=where)
        except SceneError as err:
            raise CampaignError(str(err)) from None
        try:
            TrnConfig(**c["trn"])
        except (ValueError, TypeError) as err:
            raise CampaignError(f"{where}: trn: {err}") from None

