"""Nonsense spec values: `load_spec` accepts a spec or raises a `SpecError` naming the file and the
key."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from riskprep.spec import SpecError, load_spec, spec_from_dict

MINI = Path(__file__).resolve().parents[1] / "cache_specs" / "mini.toml"
RESOLVED = load_spec(MINI).to_dict()
DELETE = object()


def _keys(data, prefix=""):
    """Every dotted key of the resolved spec: tables, values and list items (``key[i]``)."""
    for k, v in data.items():
        key = prefix + k
        yield key
        if isinstance(v, dict):
            yield from _keys(v, key + ".")
        elif isinstance(v, list):
            yield from (f"{key}[{i}]" for i in range(len(v)))


KEYS = list(_keys(RESOLVED))


def _toml(v) -> str:
    """A TOML literal: inline tables, mixed arrays, ``nan``/``inf``."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, list):
        return "[" + ", ".join(map(_toml, v)) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {_toml(x)}" for k, x in v.items()) + "}"


def _mutate(data: dict, key: str, value) -> dict:
    """A deep copy of ``data`` with ``key`` (dotted, maybe ending in ``[i]``) set to ``value`` or
    deleted."""
    out = json.loads(json.dumps(data))
    *path, last = key.split(".")
    node = out
    for k in path:
        node = node[k]
    name, _, index = last.partition("[")
    if index:
        node, name = node[name], int(index.rstrip("]"))
    if value is DELETE:
        del node[name]
    else:
        node[name] = value
    return out


def _names(msg: str, key: str) -> bool:
    """Whether ``msg`` names ``key`` (or the list holding the item ``key``) as a whole dotted
    key."""
    return re.search(rf"(?<![\w.]){re.escape(key.split('[')[0])}(?!\w)", msg) is not None


SCALARS = st.sampled_from(
    [
        0,
        -1,
        1,
        0.0,
        -0.5,
        1e-300,
        5e-324,
        math.nan,
        math.inf,
        -math.inf,
        1e308,
        -1e308,
        2**63 - 1,
        2**63,
        -(2**64),
        10**30,
        True,
        False,
        "",
        "x",
        "nan",
        "occupancy",
    ]
)
NUMBERS = st.one_of(SCALARS, st.integers(-(10**6), 10**6), st.floats())
OTHERS = st.one_of(
    st.just(DELETE),
    # TOML strings hold no lone surrogates
    st.text(st.characters(exclude_categories=["Cs"]), max_size=4),
    st.lists(st.one_of(SCALARS, st.floats(-20, 20)), max_size=4),
    st.dictionaries(st.sampled_from(["a", "sigma"]), SCALARS, max_size=2),
)
# most keys are numeric ranges
VALUES = st.sampled_from([NUMBERS, NUMBERS, OTHERS]).flatmap(lambda s: s)


@pytest.fixture(scope="module")
def fuzz_path(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz") / "fuzz.toml"


@pytest.mark.slow
@settings(max_examples=400, deadline=None, derandomize=True)
@given(key=st.sampled_from(KEYS), value=VALUES)
def test_one_mutated_key_loads_or_names_file_and_key(fuzz_path, key, value):
    data = _mutate(RESOLVED, key, value)
    fuzz_path.write_text("\n".join(f"{k} = {_toml(v)}" for k, v in data.items()) + "\n")
    try:
        spec = load_spec(fuzz_path)
    except SpecError as exc:
        assert str(exc).startswith(f"{fuzz_path}: ") and _names(str(exc), key), str(exc)
    else:  # accepted as written: nothing was coerced, clipped or dropped
        assert spec.to_dict() == data


CASES = [
    ("[grid]\nresolution = -1.0", "grid.resolution"),
    ("[grid]\nresolution = 0.0", "grid.resolution"),
    ("[grid]\nresolution = 1e300", "grid.resolution"),
    ("[grid]\nx_max = 32.5", "grid.x_max"),
    ("[grid]\ny_min = -inf", "grid.y_min"),
    ("[time]\nhistory = 0", "time.history"),
    ("[time]\nhistory = 1", "time.history"),
    ("[time]\nkeyframe_interval = 0.0", "time.keyframe_interval"),
    ("[candidates]\ncount = 0", "candidates.count"),
    ("[candidates]\nslow_factors = [1.5, 0.0]", "candidates.slow_factors"),
    ('[channels]\nrisk = ["static_map", "speed"]', "channels.risk"),
    ('[channels]\nrisk_future = ["ttc", "occupancy"]', "channels.risk_future"),
    ("[motion]\neps = nan", "motion.eps"),
    ("[ttc]\nhorizon = inf", "ttc.horizon"),
    ("[codebook]\nspeed_bins = [0.0, nan]", "codebook.speed_bins"),
    ("[actors]\nradius = -5.0", "actors.radius"),
    ("[actors]\nbox_radius = 0.0", "actors.box_radius"),
    ("[ego]\nwidth = -1.85", "ego.width"),
    (
        "[static]\nroad_edge = { amplitude = 1.0, sigma = -0.75, truncation = 3.0 }",
        "static.road_edge.sigma",
    ),
    ("[interaction]\nsigma = 0.0", "interaction.sigma"),
    ("[interaction]\ncyclist = -0.9", "interaction.cyclist"),
    ("[motion.vehicle]\noffroad_weight = 1.5", "motion.vehicle.offroad_weight"),
    ("[motion]\ndirectional_gain = 1.0", "motion.directional_gain"),
    ("[normalize]\npercentile_low = 95.0", "normalize.percentile_low"),
    ("[normalize]\npercentile_high = 100.5", "normalize.percentile_high"),
    ("[store]\nzstd_level = 0", "store.zstd_level"),
    ("[store]\nzstd_level = 23", "store.zstd_level"),
    ("[store]\nshard_size = 0", "store.shard_size"),
    ("[store]\nshard_size = 100000000000000000000", "store.shard_size"),
    ("[codebook]\nseed = -1", "codebook.seed"),
    ("[codebook]\nprototypes = 11", "codebook.prototypes"),
    ('name = "../mini"', "name"),
]


@pytest.mark.parametrize(
    "text,key", CASES, ids=[key + ":" + text.split("=")[-1].strip() for text, key in CASES]
)
def test_invalid_value_names_file_and_key(tmp_path, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(f'inherit = "{MINI}"\n{text}\n')
    with pytest.raises(SpecError) as err:
        load_spec(path)
    assert str(err.value).startswith(f"{path}: ") and _names(str(err.value), key), str(err.value)


@pytest.mark.parametrize(
    "text",
    [
        "[store]\nzstd_level = 22",
        "[time]\nhistory = 2",
        "[motion]\ndirectional_gain = 0.0",
        "[normalize]\npercentile_low = 0\npercentile_high = 100",
        "[static]\nstatic_object = 0.0",
        "[candidates]\nslow_factors = [1.0, 0.0]",
    ],
)
def test_boundary_values_load(tmp_path, text):
    """The ranges are closed where the docs say so: a boundary value loads and changes the hash."""
    path = tmp_path / "edge.toml"
    path.write_text(f'inherit = "{MINI}"\n{text}\n')
    assert load_spec(path).hash12 != load_spec(MINI).hash12


def test_plain_data_is_checked_like_a_file():
    data = _mutate(RESOLVED, "motion.pedestrian.amplitude", -0.8)
    with pytest.raises(
        SpecError, match=r"^manifest\.json: motion\.pedestrian\.amplitude must be >= 0"
    ):
        spec_from_dict(data, "manifest.json")


def test_a_folder_or_binary_garbage_as_spec_is_a_spec_error(tmp_path):
    with pytest.raises(SpecError, match=f"{tmp_path}: a folder, not a spec file"):
        load_spec(tmp_path)
    garbage = tmp_path / "garbage.toml"
    garbage.write_bytes(bytes(range(256)))
    with pytest.raises(SpecError, match="garbage.toml: not valid TOML"):
        load_spec(garbage)
