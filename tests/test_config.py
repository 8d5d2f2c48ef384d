"""Configuration: defaults match docs/actuator.md, TOML round-trips, bad files name the key."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hst

from dma_opt.config import config_from_dict, default_config, load_config, write_text_atomic
from dma_opt.errors import ConfigError
from dma_opt.model.loads import AntagonisticLoad, ReturnSpringLoad


def test_defaults_are_model_md_section_5() -> None:
    cfg = default_config()
    u = cfg.unit
    assert (u.n_motor_units, u.stiffness, u.rest_active, u.rest_inactive, u.holding_force) == (
        6, 105.0, 0.019, 0.023, 0.5)
    assert cfg.n_units == 4
    # blocked force N k l_t of the platform is 2.51 N; the defaults give 2.52 N
    assert u.n_motor_units * u.stiffness * (u.rest_inactive - u.rest_active) == pytest.approx(2.52)
    load = cfg.load()
    assert isinstance(load, ReturnSpringLoad)
    assert (load.mass, load.return_stiffness, load.return_length) == (0.5, 100.0, 0.100)
    assert cfg.plant.control_period == 0.01
    # 30 ms switch-on at a 10 ms period: a pattern must be held 3 steps
    assert cfg.plant.dwell_steps == 3 and cfg.mpc.min_dwell == 3


def test_toml_round_trip(tmp_path: Path) -> None:
    cfg = config_from_dict({
        "unit": {"stiffness": [100.0, 101, 102, 103, 104, 105], "failed": [False] * 5 + [True]},
        "chain": {"n_units": 3},
        "plant": {"load": "antagonistic", "fixture_distance": 0.15, "disturbance": 0.2},
        "mpc": {"horizon": 5, "cost": "quadratic", "max_level": 12, "window": "soft"},
    }, "mem")
    path = write_text_atomic(tmp_path / "c.toml", cfg.to_toml())
    back = load_config(path)
    assert back.unit == cfg.unit and back.plant == cfg.plant and back.mpc == cfg.mpc
    assert back.mpc.window == "soft"
    assert back.n_units == 3 and isinstance(back.load(), AntagonisticLoad)
    assert len(back.chains()) == 2
    assert back.unit.n_healthy == 5


def test_per_unit_overrides_inherit_the_unit_table() -> None:
    cfg = config_from_dict({
        "unit": {"stiffness": 90.0},
        "chain": {"units": [{}, {"failed": [True, False, False, False, False, False]}, {}, {}]},
    }, "mem")
    chain = cfg.chain()
    assert chain.n_units == 4 and not chain.identical
    assert chain.units[1].stiffness == 90.0 and chain.n_healthy.tolist() == [6, 5, 6, 6]
    # TOML written and read back keeps the overrides
    back = config_from_dict(tomllib.loads(cfg.to_toml()), "rt")
    assert back.units == cfg.units


@pytest.mark.parametrize(
    ("data", "words"),
    [
        ({"unit": {"stifness": 1.0}}, ["unit.stifness", "f.toml"]),
        ({"units": {}}, ["'units'", "f.toml"]),
        ({"unit": {"stiffness": -3.0}}, ["stiffness[0] = -3.0", "f.toml"]),
        ({"unit": {"rest_active": 0.03}}, ["rest_inactive", "rest_active", "f.toml"]),
        ({"plant": {"mass": "heavy"}}, ["plant.mass", "str", "f.toml"]),
        ({"plant": {"mass": 0.0}}, ["mass", "f.toml"]),
        ({"plant": {"load": "elastic"}}, ["plant.load", "elastic"]),
        ({"chain": {"n_units": 0}}, ["chain.n_units", "0"]),
        ({"mpc": {"horizon": 0}}, ["horizon", "f.toml"]),
        ({"mpc": {"x_min": 0.1, "x_max": 0.09}}, ["x_min", "contradictory"]),
        ({"mpc": {"pullout": 1}}, ["mpc.pullout", "bool"]),
        ({"mpc": {"window": "elastic"}}, ["window must be 'hard' or 'soft'", "f.toml"]),
        ({"mpc": {"window": 1}}, ["mpc.window", "str"]),
        ({"chain": {"n_units": 3, "units": [{}, {}]}}, ["n_units", "3", "2"]),
    ],
)
def test_bad_configuration_names_the_key(data: dict, words: list[str]) -> None:
    with pytest.raises(ConfigError) as err:
        config_from_dict(data, "f.toml")
    for w in words:
        assert w in str(err.value)


def test_missing_and_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[unit\nstiffness = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_prediction_model_from_config_uses_the_plant() -> None:
    cfg = config_from_dict({"plant": {"disturbance": 0.3, "control_period": 0.005}}, "mem")
    m = cfg.prediction_model()
    assert m.dt == 0.005 and cfg.plant.disturbance == 0.3  # d is data of each prediction
    # one step from rest, all off, at the return spring's unloaded length: only the chain and d act
    x0 = 0.100
    F = cfg.chain().force(x0, np.zeros(4, int))
    x1, v1 = m.step(x0, 0.0, np.zeros(4, int), cfg.plant.disturbance)
    assert v1 == pytest.approx(0.005 / 0.5 * (0.3 - F), rel=1e-14)
    assert x1 == pytest.approx(x0 + 0.005 * v1, rel=1e-14)


# --- the TOML writer against the standard library's parser ------------------------------------

_keys = hst.text(min_size=1, max_size=12)  # any text: bare keys stay bare, the rest is quoted
_scalars = (hst.booleans() | hst.integers(-2**63, 2**63 - 1)
            | hst.floats(allow_nan=False) | hst.text(max_size=20))
_values = _scalars | hst.lists(_scalars, max_size=5) | hst.dictionaries(_keys, _scalars,
                                                                        max_size=3)


@settings(max_examples=200, deadline=None)
@given(hst.dictionaries(_keys, hst.dictionaries(_keys, _values, max_size=5), max_size=4),
       hst.lists(hst.dictionaries(_keys, _scalars, min_size=1, max_size=3), min_size=1,
                 max_size=3))
def test_dumps_toml_round_trips_through_tomllib(tables, rows) -> None:
    """Every table, key (quoted where not bare: dots, spaces, quotes, control characters,
    non-ASCII) and value (inf included) reads back equal with the standard library's parser;
    a list of dicts becomes an array of tables."""
    from dma_opt.config import dumps_toml

    tables = {k: dict(v) for k, v in tables.items()}
    first = next(iter(tables), None)
    if first is not None and "rows" not in tables[first]:
        tables[first]["rows"] = rows
    back = tomllib.loads(dumps_toml(tables))
    assert back == tables


def test_dumps_toml_writes_nan_inf_none_and_numpy_scalars() -> None:
    import math

    import numpy as np

    from dma_opt.config import dumps_toml

    text = dumps_toml({"t": {"a": math.inf, "b": -math.inf, "c": math.nan, "d": None,
                             "e": np.float64(0.5), "f": np.int64(3), "g": np.array([1, 2]),
                             "h": np.bool_(True)}})
    assert "# d is unset" in text
    back = tomllib.loads(text)["t"]
    assert back["a"] == math.inf and back["b"] == -math.inf and math.isnan(back["c"])
    assert back["e"] == 0.5 and back["f"] == 3 and back["g"] == [1, 2] and back["h"] is True
    assert "d" not in back
