"""Tests of the campaign file model (sim.campaign.spec): case ids unchanged, strict types, error messages.

The case ids of the shipped campaigns are recomputed without the pydantic model, from the raw
TOML by the case-id definition documented in :mod:`sim.campaign.spec` (when the model replaced
the hand-written parser, every id of every shipped campaign was compared with that parser's:
identical).
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import tomllib
from pathlib import Path

import pytest
from conftest import tiny_campaign_scene

from sim.campaign.spec import CampaignError, CampaignFile, expand_cases, load_campaign, parse_campaign

REPO = Path(__file__).resolve().parents[1]
CAMPAIGNS = REPO / "scenes" / "campaigns"

SHIPPED = sorted(p.name for p in CAMPAIGNS.glob("*.toml"))


def _h(payload) -> str:
    """The documented hash: sha256 of sorted-key compact JSON (default=str), 16 hex digits."""
    blob = json.dumps(payload, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _documented_cases(path: Path) -> list[dict]:
    """Case ids, params and scene seeds from the raw TOML by the definition in sim.campaign.spec's
    docstring (no pydantic, no sim code): the independent check of the model's expansion."""
    raw = tomllib.loads(path.read_text())
    folder = path.parent
    defaults = {"terrain": "map", "terrain_seed": 0, "crop": True, "crop_margin": 2.0, "altitude_above_terrain": False}
    st = {k: raw.get(k, v) for k, v in defaults.items()}
    grid = dict(raw.get("grid", {}))
    if "location" in grid:
        loc = grid["location"]
        if isinstance(loc, dict):
            loc = [[a, c] for a in loc.get("along_px", [0.0]) for c in loc.get("cross_px", [0.0])]
        grid["location"] = [[float(a), float(c)] for a, c in loc]
    combos = list(itertools.product(*grid.values()))
    if raw.get("order", "grid") == "shuffled":
        combos.sort(key=lambda c: _h([raw["name"], list(c)]))
    vary = raw.get("vary") or "row"
    bases = {}
    out = []
    for combo in combos:
        for i, row in enumerate(raw.get("rows", [{}])):
            rel = row.get("base", raw.get("base"))
            base = bases.setdefault(rel, tomllib.loads((folder / rel).read_text()))
            over = {k: v for k, v in row.items() if k not in ("label", "base", "meta")}
            if "location" in over:
                over["location"] = [float(x) for x in over["location"]]
            values = {**over, **dict(zip(grid, combo))}
            scene, trn, ret, location = copy.deepcopy(base), dict(raw.get("trn", {})), "average", None
            for k, v in values.items():
                if k == "location":
                    location = v
                elif k == "trn.return":
                    ret = v
                elif k.startswith("trn."):
                    trn[k[4:]] = v
                else:
                    d = scene
                    for part in k.split(".")[:-1]:
                        d = d.setdefault(part, {})
                    d[k.split(".")[-1]] = v
            syn, syn0, traj = scene.get("dem", {}).get("synthetic"), base.get("dem", {}).get("synthetic"), \
                scene.get("trajectory", {})
            if raw.get("follow_map", True) and syn and syn0 and traj.get("kind", "linear") == "linear":
                for c_key, s_key in (("center_lat_deg", "start_lat_deg"), ("center_lon_deg", "start_lon_deg")):
                    d = float(syn.get(c_key, 0.0)) - float(syn0.get(c_key, 0.0))
                    if d and f"trajectory.{s_key}" not in values and s_key in traj:
                        traj[s_key] = float(traj[s_key]) + d
                        if s_key == "start_lon_deg" and traj[s_key] > 360.0:
                            traj[s_key] -= 360.0
            if raw.get("independent_noise", False):
                pair = {k: v for k, v in values.items() if k != vary and k not in over}
                if vary in grid:
                    pair["row"] = row.get("label", f"row{i}")
                pair["seed"] = values.get("seed", scene.get("seed", 0))
                scene["seed"] = int(_h(pair), 16) >> 2
            scene.setdefault("output", {}).update({"rerun": False, "exr": False, "per_ray": False, "waveforms": False})
            scene["output"].pop("dir", None)
            scene.setdefault("raycast", {})["threads"] = 1
            out.append({"case_id": _h({"scene": scene, "trn": trn, "trn_return": ret, "location": location,
                                       "settings": st}),
                        "row": row.get("label", f"row{i}"), "values": values, "scene_seed": scene.get("seed", 0)})
    return out


def _exact(v) -> str:
    """A value as JSON text: 2 and 2.0 differ (Python's == would call them equal)."""
    return json.dumps(v, sort_keys=True)


# ------------------------------------------------------------------------- case-id identity

def test_shipped_campaign_case_ids_are_unique():
    assert len(SHIPPED) >= 5
    for name in SHIPPED:
        ids = [c["case_id"] for c in expand_cases(load_campaign(CAMPAIGNS / name), validate=False)]
        assert len(ids) == len(set(ids)) > 0, name


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_campaign_expansion_matches_the_documented_hash(name):
    """Model path vs the raw-TOML recomputation: ids, rows, parameter values (type-exact) and scene seeds."""
    cases = expand_cases(load_campaign(CAMPAIGNS / name), validate=False)
    want = _documented_cases(CAMPAIGNS / name)
    assert [c["case_id"] for c in cases] == [w["case_id"] for w in want]
    assert [c["row"] for c in cases] == [w["row"] for w in want]
    assert [c["params"]["scene_seed"] for c in cases] == [w["scene_seed"] for w in want]
    for c, w in zip(cases, want):
        params = dict(c["params"])
        params.pop("scene_seed")
        if "location" in w["values"]:
            assert [params.pop("location_along_px"), params.pop("location_cross_px")] == w["values"]["location"]
        assert _exact(params) == _exact({k: v if isinstance(v, (int, float, str, bool)) else json.dumps(v)
                                         for k, v in w["values"].items() if k != "location"})


def test_values_are_hashed_as_written_not_coerced(tmp_path):
    """An integer where a float is meant (crop_margin = 2, a grid value 1) stays an integer: the
    ids are those of the documented hash of the file as written, not of 2.0 / 1.0."""
    (tmp_path / "tiny.toml").write_text(tiny_campaign_scene("tiny"))
    text = ('name = "verbatim"\nbase = "tiny.toml"\ncrop_margin = 2\nterrain_seed = 5\nindependent_noise = true\n'
            'vary = "lidar.range_noise_m"\n[grid]\nseed = [0, 1]\n"lidar.range_noise_m" = [1, 0.5]\n'
            'location = {cross_px = [-5, 5]}\n[trn]\nmin_peak_ratio = 1\n')
    (tmp_path / "c.toml").write_text(text)
    camp = load_campaign(tmp_path / "c.toml")
    assert type(camp.settings["crop_margin"]) is int and type(camp.spec.crop_margin) is int
    assert type(camp.trn["min_peak_ratio"]) is int
    cases = expand_cases(camp, validate=False)
    assert [c["case_id"] for c in cases] == [w["case_id"] for w in _documented_cases(tmp_path / "c.toml")]
    assert _exact([c["params"]["lidar.range_noise_m"] for c in cases[0:4:2]]) == "[1, 0.5]"
    assert cases[0]["settings"]["crop_margin"] == 2 and _exact(cases[0]["settings"]["crop_margin"]) == "2"
    assert cases[0]["location"] == [0.0, -5.0] and _exact(cases[0]["location"]) == "[0.0, -5.0]"
    # written as floats, the same campaign is other cases (as before the model)
    (tmp_path / "c.toml").write_text(text.replace("crop_margin = 2\n", "crop_margin = 2.0\n"))
    floats = expand_cases(load_campaign(tmp_path / "c.toml"), validate=False)
    assert not {c["case_id"] for c in floats} & {c["case_id"] for c in cases}


def test_model_is_frozen_and_keeps_the_defaults(tmp_path):
    spec = CampaignFile.model_validate({"name": "d", "base": "x.toml"}, strict=True)
    assert spec.settings == {"kind": "sensitivity", "vary": None, "terrain": "map", "terrain_seed": 0, "crop": True,
                             "crop_margin": 2.0, "altitude_above_terrain": False, "follow_map": True,
                             "independent_noise": False, "order": "grid", "batch_size": 8}
    assert type(spec.crop_margin) is float and len(spec.rows) == 1 and spec.rows[0].overrides == {}
    with pytest.raises(Exception, match="frozen"):
        spec.kind = "table6_1"
    (tmp_path / "tiny.toml").write_text(tiny_campaign_scene("tiny"))
    camp = parse_campaign({"name": "d", "base": "tiny.toml", "rows": [{"label": "a", "seed": 4}, {}]},
                          base_dir=tmp_path)
    assert [r["label"] for r in camp.rows] == ["a", "row1"]
    assert camp.rows[0]["overrides"] == {"seed": 4} and camp.out_dir == (tmp_path / "d_results").resolve()


# ------------------------------------------------------------------------------ messages

def _error(tmp_path: Path, text: str) -> str:
    (tmp_path / "tiny.toml").write_text(tiny_campaign_scene("tiny"))
    path = tmp_path / "bad.toml"
    path.write_text('name = "bad"\nbase = "tiny.toml"\n' + text)
    with pytest.raises(CampaignError) as info:
        expand_cases(load_campaign(path))
    msg = str(info.value)
    assert msg.startswith(str(path.resolve()) + ": "), msg   # names the file
    return msg


@pytest.mark.parametrize("text, key, allowed", [
    # unknown top-level key, with the close match and every allowed key
    ('colour = 1\n', "colour: unknown key", "allowed keys in the top level: name, description, base"),
    ('batchsize = 1\n', "batchsize: unknown key; did you mean 'batch_size'?", "grid, rows, trn"),
    # unknown keys of [grid], [[rows]], [trn]
    ('[grid]\n"lidr.prf_hz" = [1.0]\n', 'grid."lidr.prf_hz": not a scene key; did you mean \'lidar\'?',
     "allowed: seed, location, trn.return"),
    ('[[rows]]\nlabel = "a"\n[[rows]]\nlabel = "b"\ncolour = 3\n', "rows[1].colour: not a scene key",
     "allowed: label, base, meta, seed, location"),
    ('[[rows]]\n"trn.min_peak_ratoi" = 1.1\n', 'rows[0]."trn.min_peak_ratoi": unknown TrnConfig field; '
     "did you mean 'trn.min_peak_ratio'?", "min_peak_ratio"),
    ('[trn]\nsearch_radius = 3.0\n', "trn.search_radius: unknown TrnConfig field; did you mean 'search_radius_m'?",
     "search_radius_m"),
    ('[grid]\n"lidar.no_such_key" = [1.0]\n', "lidar.no_such_key: unknown key", "allowed keys in lidar: prf_hz"),
    # wrong types: no coercion
    ('terrain_seed = "1"\n', "terrain_seed: Input should be a valid integer (got '1')", "allowed: an integer >= 0"),
    ('batch_size = 4.0\n', "batch_size: Input should be a valid integer (got 4.0)", "allowed: an integer >= 1"),
    ('crop = 1\n', "crop: Input should be a valid boolean (got 1)", "allowed: true or false"),
    ('crop_margin = true\n', "crop_margin: Input should be a valid number (got True)", "a finite number >= 0"),
    ('crop_margin = nan\n', "crop_margin: Input should be a finite number", "a finite number >= 0"),
    ('[[rows]]\nlabel = 60\n', "rows[0].label: Input should be a valid string (got 60)", "allowed: a string"),
    ('[[rows]]\nmeta = 3\n', "rows[0].meta: Input should be a valid dictionary (got 3)", "allowed: a table"),
    ('[grid]\nseed = 3\n', "grid.seed: Input should be a valid list (got 3)", "allowed: an array"),
    ('[grid]\nseed = []\n', "grid.seed: List should have at least 1 item", "at least 1 long"),
    ('grid = 3\n', "grid: Input should be a valid dictionary (got 3)", "allowed: a table"),
    ('rows = []\n', "rows: List should have at least 1 item", "allowed: an array"),
    ('[grid]\nlocation = [[1, 2, 3]]\n', "grid.location[0] = [1, 2, 3]", "allowed: a pair [along_px, cross_px]"),
    ('[grid]\nlocation = {along = [1]}\n', "grid.location: unknown key(s) ['along']", "along_px = [...]"),
    ('[[rows]]\nlocation = [1, true]\n', "rows[0].location = [1, True]", "a pair [along_px, cross_px] of numbers"),
    # bad enum values
    ('kind = "x"\n', "kind: Input should be 'table6_1' or 'sensitivity' (got 'x')", ""),
    ('order = "x"\n', "order: Input should be 'grid' or 'shuffled' (got 'x')", ""),
    ('terrain = "x"\n', "terrain: Input should be 'map' or 'scene' (got 'x')", ""),
    ('[grid]\n"trn.return" = ["average", "x"]\n', 'grid."trn.return": value \'x\'', "allowed: 'average' or 'first'"),
    ('[[rows]]\n"trn.return" = "x"\n', 'rows[0]."trn.return" = \'x\'', "allowed: 'average' or 'first'"),
    # cross-key checks
    ('vary = "lidar.prf_hz"\n', "vary = 'lidar.prf_hz': must be 'row', a key of [grid] or [[rows]]", ""),
    ('[grid]\nseed = [1]\n[[rows]]\nseed = 2\n', "rows[0]: 'seed' is both in [grid] and in a row", ""),
])
def test_bad_campaign_file_names_file_and_key(tmp_path, text, key, allowed):
    msg = _error(tmp_path, text)
    assert key in msg, msg
    assert allowed in msg, msg


def test_every_error_of_the_file_is_reported(tmp_path):
    msg = _error(tmp_path, 'kind = "x"\norder = "y"\ncolour = 1\n[[rows]]\nlabel = 3\n')
    assert len(msg.splitlines()) == 4
    for key in ("kind:", "order:", "colour:", "rows[0].label:"):
        assert key in msg


def test_bad_or_missing_name_and_base(tmp_path):
    (tmp_path / "a.toml").write_text('base = "x.toml"\n')
    with pytest.raises(CampaignError, match="name: required key is missing; allowed: a string"):
        load_campaign(tmp_path / "a.toml")
    (tmp_path / "n.toml").write_text('name = "a b"\nbase = "x.toml"\n')
    with pytest.raises(CampaignError, match=r"name: letters, digits and _ \. - only \(got 'a b'\)"):
        load_campaign(tmp_path / "n.toml")
    (tmp_path / "b.toml").write_text('name = "b"\n[[rows]]\nlabel = "r"\n')
    with pytest.raises(CampaignError, match=r"rows\[0\]: no base scene"):
        load_campaign(tmp_path / "b.toml")
    (tmp_path / "c.toml").write_text('name = "c"\nbase = "nope.toml"\n')
    with pytest.raises(CampaignError, match=r"base: .*nope\.toml: base scene file not found"):
        load_campaign(tmp_path / "c.toml")


@pytest.mark.parametrize("command", ["expand", "run"])
def test_cli_bad_campaign_file_exits_2_naming_file_and_key(tmp_path, capsys, command):
    from sim.cli import main

    (tmp_path / "tiny.toml").write_text(tiny_campaign_scene("tiny"))
    (tmp_path / "c.toml").write_text('name = "c"\nbase = "tiny.toml"\norder = "x"\n[[rows]]\nbogus = 1\n')
    extra = ["--out", str(tmp_path / "o")] if command == "run" else []
    assert main(["campaign", command, str(tmp_path / "c.toml"), *extra]) == 2
    err = capsys.readouterr().err
    assert str((tmp_path / "c.toml").resolve()) in err
    assert "order: Input should be 'grid' or 'shuffled' (got 'x')" in err and "rows[0].bogus: not a scene key" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("path", sorted((Path(__file__).resolve().parents[1] / "scenes" / "campaigns").glob("*.toml")),
                         ids=lambda p: p.stem)
def test_every_shipped_campaign_expands(path):
    """Each shipped campaign file loads and expands (small ones validated as scenes), with unique case ids
    and, for a sensitivity study, its varied key set on every row."""
    camp = load_campaign(path)
    cases = expand_cases(camp, validate=False)
    assert cases and len({c["case_id"] for c in cases}) == len(cases)
    if len(cases) <= 64:  # the sensitivity studies: every case validated as a scene
        expand_cases(camp, validate=True)
    if camp.settings["kind"] == "sensitivity" and str(camp.settings["vary"]).startswith("meta."):
        key = camp.settings["vary"][len("meta."):]
        assert all(key in c["meta"] for c in cases)


def test_campaign_and_base_files_get_the_scene_files_guards(tmp_path):
    """Campaign files and their base scenes are read like scene files (sim.tomlfile): a FIFO or
    device is refused before it is opened, as are oversized, non-UTF-8 and too deeply nested files."""
    import os

    from sim.tomlfile import MAX_TOML_BYTES

    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    with pytest.raises(CampaignError, match=r"fifo\.toml: the campaign path is a FIFO; allowed: a regular TOML file"):
        load_campaign(fifo)
    (tmp_path / "c.toml").write_text('name = "c"\nbase = "fifo.toml"\n')
    with pytest.raises(CampaignError, match=r"base: .*fifo\.toml: the base scene path is a FIFO"):
        load_campaign(tmp_path / "c.toml")
    with pytest.raises(CampaignError, match=r"the campaign path is a directory"):
        load_campaign(tmp_path)
    (tmp_path / "latin1.toml").write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    with pytest.raises(CampaignError, match=r"latin1\.toml: cannot read campaign file .*allowed: a readable UTF-8"):
        load_campaign(tmp_path / "latin1.toml")
    (tmp_path / "deep.toml").write_text("x = " + "[" * 50000 + "]" * 50000 + "\n")
    with pytest.raises(CampaignError, match=r"deep\.toml: not valid TOML"):
        load_campaign(tmp_path / "deep.toml")
    (tmp_path / "big.toml").write_text('name = "big"\nbase = "tiny.toml"\n' + "#" * MAX_TOML_BYTES + "\n")
    with pytest.raises(CampaignError, match=rf"big\.toml: campaign file of \d+ bytes; allowed: at most {MAX_TOML_BYTES} bytes"):
        load_campaign(tmp_path / "big.toml")
