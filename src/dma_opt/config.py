"""Configuration: one TOML file with tables ``[unit]``, ``[chain]``, ``[plant]``, ``[mpc]``.

Parsed at this edge into frozen, typed objects.  Every key is optional: the built-in default is the
default actuator of ``docs/actuator.md`` (assumed values, not the paper's).  Unknown keys, wrong
types and impossible values are :class:`~dma_opt.errors.ConfigError` naming the key and the file::

    [unit]                 # one actuation unit (UnitParams); each lobe value a number or a list
    n_motor_units = 6
    stiffness = 105.0      # N/m per lobe
    rest_active = 0.019    # m
    rest_inactive = 0.023  # m (mechanical stop)
    holding_force = 0.5    # N per active lobe (pull-out)
    failed = [false, false, false, false, false, false]

    [chain]
    n_units = 4
    # per-unit overrides of [unit], e.g. a failed motor unit on unit 2:
    # [[chain.units]]            (one table per unit, in order; keys as in [unit])

    [plant]
    load = "return_spring"       # or "antagonistic" or "hanging"
    mass = 0.5                   # kg    (default: the load's own, 0.1 for "hanging")
    return_stiffness = 100.0     # N/m   (return_spring)
    return_length = 0.100        # m     (return_spring)
    fixture_distance = 0.190     # m     (antagonistic)
    gravity = 9.80665            # m/s^2 (hanging)
    damping = 0.0                # N s/m
    disturbance = 0.0            # N, constant
    control_period = 0.01        # s
    switch_on_time = 0.030       # s
    switch_off_time = 0.015      # s

    [mpc]                        # MPCSettings fields, plus the solver name
    solver = "search"
    horizon = 10
    ...

    [budget]                     # resource limits (dma_opt.budget.Budget), checked up front
    memory_gib = 6.0
    max_patterns = 50000
    ...

Physical ranges are checked here too (:mod:`dma_opt.model.ranges`): the MPC window and
reference must be possible positions, the disturbance within a hundred times the actuator's
largest force, solenoid delays at most 1 s and the control period between 1 us and 10 s, each
with a hint when the value looks like a unit mistake (milliseconds for seconds).
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from dma_opt.budget import Budget
from dma_opt.control.mpc.problem import MPCSettings
from dma_opt.errors import ConfigError, DmaOptError
from dma_opt.io import write_text_atomic  # noqa: F401 - re-exported, moved to dma_opt.io
from dma_opt.model.chain import MAX_UNITS, Chain
from dma_opt.model.loads import GRAVITY, LOADS, Load, load_from_name, load_parameters
from dma_opt.model.prediction import PredictionModel
from dma_opt.model.ranges import (
    STRETCH,
    chain_scales,
    check_force,
    check_position,
    omega_max,
    position_range,
)
from dma_opt.model.unit import UnitParams
from dma_opt.sim.protocol import SWITCH_OFF_TIME, SWITCH_ON_TIME

_UNIT_KEYS: dict[str, tuple[type, ...]] = {
    "n_motor_units": (int,),
    "stiffness": (float, int, list),
    "rest_active": (float, int, list),
    "rest_inactive": (float, int, list),
    "holding_force": (float, int, list),
    "failed": (list,),
}
_CHAIN_KEYS: dict[str, tuple[type, ...]] = {"n_units": (int,), "units": (list,)}
_PLANT_KEYS: dict[str, tuple[type, ...]] = {
    "load": (str,),
    "mass": (float, int),
    "return_stiffness": (float, int),
    "return_length": (float, int),
    "fixture_distance": (float, int),
    "gravity": (float, int),
    "damping": (float, int),
    "disturbance": (float, int),
    "control_period": (float, int),
    "switch_on_time": (float, int),
    "switch_off_time": (float, int),
}


MIN_CONTROL_PERIOD = 1e-6
"""Shortest control period accepted (s)."""
MAX_CONTROL_PERIOD = 10.0
"""Longest control period accepted (s)."""
MAX_SWITCH_TIME = 1.0
"""Longest solenoid switching delay accepted (s); the default actuator's is 0.03 s."""
MAX_MASS = 1000.0
"""Largest load mass accepted (kg); the default load is 0.5 kg."""
MAX_STIFFNESS = 1e7
"""Largest return-spring stiffness accepted (N/m); the default is 100 N/m."""
MAX_LENGTH = 10.0
"""Largest load length (return-spring rest length, fixture distance) accepted (m)."""
DAMPING_FACTOR = 1e4
"""Largest damping accepted, as a multiple of the critical damping ``2 sqrt(K_max m)``."""


@dataclass(frozen=True)
class PlantConfig:
    """The load, the control period and the solenoid timing.

    Attributes
    ----------
    load : {"return_spring", "antagonistic", "hanging"}
        Which load the actuator drives (paper Figure 7, Figure 13, or a mass hanging under
        gravity); any name of :data:`dma_opt.model.loads.LOADS`.
    mass : float or None
        Load mass in kg; None (the default) takes the load's own default (0.5 kg for the return
        spring and the antagonistic pair, 0.1 kg for the hanging mass).
    return_stiffness, return_length, fixture_distance, gravity, damping : float
        Load parameters (see :mod:`dma_opt.model.loads`); each load reads its own.
    disturbance : float
        Constant disturbance force in N.
    control_period : float
        Controller sample time in s.
    switch_on_time, switch_off_time : float
        Solenoid switching delays in s.
    """

    load: str = "return_spring"
    mass: float | None = None
    return_stiffness: float = 100.0
    return_length: float = 0.100
    fixture_distance: float = 0.190
    gravity: float = GRAVITY
    damping: float = 0.0
    disturbance: float = 0.0
    control_period: float = 0.01
    switch_on_time: float = SWITCH_ON_TIME
    switch_off_time: float = SWITCH_OFF_TIME

    def __post_init__(self) -> None:
        if self.load not in LOADS:
            raise ConfigError(
                f"plant.load must be one of {', '.join(repr(k) for k in LOADS)} but is "
                f"{self.load!r}"
            )
        if self.mass is None:
            default_mass = next(f.default for f in fields(LOADS[self.load]) if f.name == "mass")
            object.__setattr__(self, "mass", float(default_mass))
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "load":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(f"plant.{f.name} must be a number but is {v!r}")
            if not math.isfinite(v):
                raise ConfigError(f"plant.{f.name} must be finite but is {v!r}")
        cp = self.control_period
        if not cp > 0:
            raise ConfigError(f"plant.control_period must be > 0 (seconds) but is {cp!r}")
        if not MIN_CONTROL_PERIOD <= cp <= MAX_CONTROL_PERIOD:
            hint = " (did you give milliseconds?)" if cp > MAX_CONTROL_PERIOD else ""
            raise ConfigError(
                f"plant.control_period = {cp!r} s is outside [{MIN_CONTROL_PERIOD:g}, "
                f"{MAX_CONTROL_PERIOD:g}] s, the range of a solenoid controller{hint}")
        for name in ("switch_on_time", "switch_off_time", "damping"):
            v = getattr(self, name)
            if not v >= 0:
                raise ConfigError(f"plant.{name} must be >= 0 but is {v!r}")
        for name in ("switch_on_time", "switch_off_time"):
            v = getattr(self, name)
            if v > MAX_SWITCH_TIME:
                raise ConfigError(
                    f"plant.{name} = {v!r} s is beyond {MAX_SWITCH_TIME:g} s, not a solenoid's "
                    f"switching delay (the default is 0.03 s); did you give milliseconds? "
                    f"{v:g} ms = {v * 1e-3:g} s")
        for name in ("mass", "return_stiffness", "fixture_distance"):
            v = getattr(self, name)
            if not v > 0:
                raise ConfigError(f"plant.{name} must be > 0 but is {v!r}")
        if not self.return_length >= 0:
            raise ConfigError(f"plant.return_length must be >= 0 (m) but is {self.return_length!r}")
        for name, hi, unit, hint in (("mass", MAX_MASS, "kg", "grams"),
                                     ("return_stiffness", MAX_STIFFNESS, "N/m", ""),
                                     ("return_length", MAX_LENGTH, "m", "millimetres"),
                                     ("fixture_distance", MAX_LENGTH, "m", "millimetres")):
            v = getattr(self, name)
            if v > hi:
                extra = (f"; did you give {hint}? {v:g} -> {v * 1e-3:g} {unit}"
                         if hint and v * 1e-3 <= hi else "")
                raise ConfigError(f"plant.{name} = {v!r} {unit} is beyond any DMA load (at most "
                                  f"{hi:g} {unit}){extra}")

    @property
    def dwell_steps(self) -> int:
        """Control periods a switched solenoid needs: ``ceil(max(on, off) / period)``, >= 1."""
        slowest = max(self.switch_on_time, self.switch_off_time)
        return max(1, math.ceil(slowest / self.control_period - 1e-9))


@dataclass(frozen=True)
class Config:
    """A whole configuration: actuator, plant and MPC.

    Attributes
    ----------
    unit : UnitParams
        The unit of ``[unit]`` (every unit unless ``units`` overrides).
    n_units : int
        Units per chain.
    units : tuple of UnitParams or None
        Per-unit parameters when units differ (``[[chain.units]]``).
    plant : PlantConfig
        Load and timing.
    mpc : MPCSettings
        The canonical MPC problem's settings.
    mpc_solver : str
        Name of the MPC solver (``"search"`` or a backend name).
    source : str
        Where the configuration came from (a path or ``"<default>"``).
    budget : Budget
        Resource limits (``[budget]``), see :mod:`dma_opt.budget`.
    """

    unit: UnitParams = field(default_factory=UnitParams)
    n_units: int = 4
    units: tuple[UnitParams, ...] | None = None
    plant: PlantConfig = field(default_factory=PlantConfig)
    mpc: MPCSettings = field(default_factory=lambda: MPCSettings(min_dwell=3))
    mpc_solver: str = "search"
    source: str = "<default>"
    budget: Budget = field(default_factory=Budget)

    def chain(self) -> Chain:
        """The chain of the configuration (chain A of an antagonistic pair)."""
        if self.units is not None:
            return Chain(list(self.units))
        return Chain(self.unit, n_units=self.n_units)

    def chains(self) -> tuple[Chain, ...]:
        """One chain per chain of the load (identical chains for the antagonistic pair)."""
        return tuple(self.chain() for _ in range(self.load().n_chains))

    @property
    def warnings(self) -> tuple[str, ...]:
        """What makes this configuration useless though valid: a chain with no healthy motor
        unit (it can only ever be all off), or a controller with a single pattern to choose."""
        out = []
        names = ("A", "B")
        for c, ch in enumerate(self.chains()):
            if int(sum(ch.n_healthy)) == 0:
                which = f"chain {names[c]}" if len(self.chains()) > 1 else "the chain"
                out.append(f"{which} has no healthy motor unit (every motor unit has failed): "
                           "it can only be all off, so no controller can move it")
        if self.mpc.max_level == 0:
            out.append("mpc.max_level = 0 leaves the controller a single pattern (all off): "
                       "nothing to choose")
        return tuple(out)

    def load(self) -> Load:
        """The load object (its class from :data:`~dma_opt.model.loads.LOADS`)."""
        p = self.plant
        names = load_parameters(LOADS[p.load])
        return load_from_name(p.load, **{n: getattr(p, n) for n in names})

    def prediction_model(self) -> PredictionModel:
        """The canonical prediction model at the control period (the disturbance, ``plant.
        disturbance``, is data of each MPC problem)."""
        return PredictionModel(self.chains(), self.load(), self.plant.control_period)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """The configuration as TOML-ready tables."""
        def unit_dict(u: UnitParams) -> dict[str, Any]:
            d: dict[str, Any] = {}
            for f in fields(UnitParams):
                v = getattr(u, f.name)
                d[f.name] = list(v) if isinstance(v, tuple) else v
            return d

        chain: dict[str, Any] = {"n_units": self.n_units}
        if self.units is not None:
            chain["units"] = [unit_dict(u) for u in self.units]
        mpc = {f.name: getattr(self.mpc, f.name) for f in fields(MPCSettings)}
        mpc = {"solver": self.mpc_solver, **mpc}
        return {
            "unit": unit_dict(self.unit),
            "chain": chain,
            "plant": {f.name: getattr(self.plant, f.name) for f in fields(PlantConfig)},
            "mpc": mpc,
            "budget": {f.name: getattr(self.budget, f.name) for f in fields(Budget)},
        }

    def to_toml(self) -> str:
        """The configuration as a TOML document (what ``dma-opt config show`` prints)."""
        return dumps_toml(self.to_dict())


# --- TOML output ----------------------------------------------------------------------------
# Written here rather than with tomli-w: tomli-w puts every array element on its own line, and a
# configuration is mostly short per-unit and per-lobe lists that a reader wants on one line.  The
# writer is checked against the standard library's parser (tests/test_config.py, a hypothesis
# round trip over keys and values of every kind it accepts).
_BARE_KEY = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-")


def _toml_string(v: str) -> str:
    out = []
    for ch in v:
        if ch in ('"', "\\"):
            out.append("\\" + ch)
        elif ch == "\n":
            out.append("\\n")
        elif ch == "\t":
            out.append("\\t")
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_key(k: str) -> str:
    if not isinstance(k, str):
        raise ConfigError(f"cannot write a key of type {type(k).__name__} to TOML: {k!r}")
    return k if k and _BARE_KEY.issuperset(k) else _toml_string(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        if math.isnan(v):
            return "nan"
        return repr(v)
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()
                               if x is not None) + "}"
    raise ConfigError(f"cannot write a value of type {type(v).__name__} to TOML")


def dumps_toml(tables: dict[str, dict[str, Any]]) -> str:
    """Write tables of scalars and lists (and arrays of tables one level down) as TOML.

    Parameters
    ----------
    tables : dict
        ``{table name: {key: value}}``.  Values are booleans, integers, floats (``inf`` and
        ``nan`` included), strings, lists of these, inline tables (dicts), or lists of dicts
        (written as ``[[name.key]]`` arrays of tables).  ``None`` is written as a comment
        (``# key is unset``).  Keys that are not bare TOML keys are quoted.
    """
    out: list[str] = []
    for name, table in tables.items():
        out.append(f"[{_toml_key(name)}]")
        subtables = []
        for k, v in table.items():
            if v is None:
                out.append(f"# {k} is unset")
            elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
                subtables.append((k, v))
            else:
                out.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, rows in subtables:
            for row in rows:
                out.append("")
                out.append(f"[[{_toml_key(name)}.{_toml_key(k)}]]")
                out.extend(f"{_toml_key(kk)} = {_toml_value(vv)}" for kk, vv in row.items()
                           if vv is not None)
        out.append("")
    return "\n".join(out)


# --- parsing --------------------------------------------------------------------------------
def _check_table(
    table: Any, name: str, allowed: dict[str, tuple[type, ...]], src: str
) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise ConfigError(f"{src}: [{name}] must be a table but is {type(table).__name__}")
    out: dict[str, Any] = {}
    for key, value in table.items():
        if key not in allowed:
            raise ConfigError(
                f"{src}: unknown key '{name}.{key}'; known keys: {', '.join(sorted(allowed))}"
            )
        types = allowed[key]
        ok = isinstance(value, types) and not (isinstance(value, bool) and bool not in types)
        if not ok:
            want = " or ".join(t.__name__ for t in types)
            raise ConfigError(
                f"{src}: '{name}.{key}' must be {want} but is {type(value).__name__} ({value!r})"
            )
        if isinstance(value, list):
            value = _check_list(value, f"{name}.{key}", key, src)
        if isinstance(value, int) and not isinstance(value, bool) and float in types:
            value = float(value)
        out[key] = value
    return out


def _check_list(value: list, where: str, key: str, src: str) -> list:
    """Elements of a list value: booleans for ``failed``, tables for ``units``, else numbers."""
    for i, v in enumerate(value):
        if key == "failed":
            ok, want = isinstance(v, bool), "a boolean (true/false)"
        elif key == "units":
            ok, want = isinstance(v, dict), "a table ([[chain.units]])"
        else:
            ok = isinstance(v, (int, float)) and not isinstance(v, bool)
            want = "a number"
        if not ok:
            raise ConfigError(
                f"{src}: '{where}[{i}]' must be {want} but is {type(v).__name__} ({v!r})")
    return value


def _unit_from(table: dict[str, Any], where: str, src: str, base: UnitParams | None) -> UnitParams:
    t = _check_table(table, where, _UNIT_KEYS, src)
    kwargs: dict[str, Any] = {}
    if base is not None:
        kwargs = {f.name: getattr(base, f.name) for f in fields(UnitParams)}
        if "n_motor_units" in t and t["n_motor_units"] != base.n_motor_units:
            kwargs["failed"] = None  # a different size cannot inherit the failure mask
    for k, v in t.items():
        kwargs[k] = tuple(v) if isinstance(v, list) else v
    try:
        return UnitParams(**kwargs)
    except DmaOptError as exc:
        raise ConfigError(f"{src}: [{where}]: {exc}") from None


def config_from_dict(data: dict[str, Any], source: str = "<dict>") -> Config:
    """Build a :class:`Config` from parsed TOML tables, validating every key."""
    allowed_tables = {"unit", "chain", "plant", "mpc", "budget"}
    for key in data:
        if key not in allowed_tables:
            raise ConfigError(
                f"{source}: unknown table or key '{key}'; known tables: "
                + ", ".join(sorted(allowed_tables))
            )
    unit = _unit_from(data.get("unit", {}), "unit", source, None)
    chain_t = _check_table(data.get("chain", {}), "chain", _CHAIN_KEYS, source)
    units: tuple[UnitParams, ...] | None = None
    n_units = chain_t.get("n_units", 4)
    if n_units < 1:
        raise ConfigError(f"{source}: 'chain.n_units' must be >= 1 but is {n_units}")
    if n_units > MAX_UNITS:
        raise ConfigError(f"{source}: 'chain.n_units' = {n_units} is beyond any chain (at most "
                          f"{MAX_UNITS} units in series; the paper's chain has 4)")
    if "units" in chain_t:
        rows = chain_t["units"]
        if "n_units" in chain_t and len(rows) != n_units:
            raise ConfigError(
                f"{source}: 'chain.n_units' = {n_units} but {len(rows)} [[chain.units]] tables"
            )
        units = tuple(
            _unit_from(r, f"chain.units[{i}]", source, unit) for i, r in enumerate(rows)
        )
        n_units = len(units)
    plant_t = _check_table(data.get("plant", {}), "plant", _PLANT_KEYS, source)
    try:
        plant = PlantConfig(**plant_t)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    mpc_allowed: dict[str, tuple[type, ...]] = {"solver": (str,)}
    for f in fields(MPCSettings):
        mpc_allowed[f.name] = {
            "horizon": (int,), "min_dwell": (int,), "max_level": (int,), "pullout": (bool,),
            "cost": (str,), "window": (str,),
        }.get(f.name, (float, int))
    mpc_t = _check_table(data.get("mpc", {}), "mpc", mpc_allowed, source)
    solver = mpc_t.pop("solver", "search")
    mpc_t.setdefault("min_dwell", plant.dwell_steps)
    try:
        mpc = MPCSettings(**mpc_t)
    except DmaOptError as exc:
        raise ConfigError(f"{source}: [mpc]: {exc}") from None
    budget_allowed = {f.name: ((float, int) if f.type == "float" else (int,))
                      for f in fields(Budget)}
    budget_t = _check_table(data.get("budget", {}), "budget", budget_allowed, source)
    try:
        bud = Budget(**budget_t)
    except DmaOptError as exc:
        raise ConfigError(f"{source}: [budget]: {exc}") from None
    from dma_opt.control.mpc import solver_names

    if solver not in solver_names():
        raise ConfigError(f"{source}: 'mpc.solver' must be one of {', '.join(solver_names())} "
                          f"but is {solver!r}")
    cfg = Config(unit=unit, n_units=n_units, units=units, plant=plant, mpc=mpc,
                 mpc_solver=solver, source=source, budget=bud)
    try:
        chains = cfg.chains()
        load = cfg.load()
        check_force(chains, load, plant.disturbance, "plant.disturbance")
        if plant.load == "return_spring":
            la = chain_scales(chains[0])[0]
            if not plant.return_length > la:
                raise ConfigError(
                    f"plant.return_length = {plant.return_length:g} m is not beyond the chain's "
                    f"fully contracted length {la:.4g} m: the return spring, unloaded there, "
                    f"never pulls the chain taut (it pushes the load into the chain's fixture); "
                    f"give a position beyond {la:.4g} m (the default is 0.1 m)")
        lo, hi = position_range(chains, load)
        if lo > hi:
            raise ConfigError(
                f"plant.fixture_distance = {plant.fixture_distance:g} m: the two chains cannot "
                f"span it (each reaches at most {STRETCH:g} x its rest length, together "
                f"{sum(STRETCH * chain_scales(c)[1] for c in chains):.4g} m)")
        k_max = omega_max(chains, load) ** 2 * plant.mass
        c_crit = 2.0 * (k_max * plant.mass) ** 0.5
        if plant.damping > DAMPING_FACTOR * c_crit:
            raise ConfigError(
                f"plant.damping = {plant.damping:g} N s/m is {plant.damping / c_crit:.3g} times "
                f"the critical damping 2 sqrt(K m) = {c_crit:.3g} N s/m of this load; beyond "
                f"{DAMPING_FACTOR:g} x it nothing moves")
        for key in ("x_min", "x_max", "reference"):  # the window, where the file sets it
            if key in mpc_t:
                check_position(chains, load, getattr(mpc, key), f"mpc.{key}")
        _check_mpc_size(chains, mpc, solver, bud)
    except DmaOptError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    return cfg


def _check_mpc_size(chains: list[Chain], mpc: MPCSettings, solver: str, bud: Budget) -> None:
    """Refuse ``[mpc] horizon`` when the configured solver's problem is over the file's budget.

    The exact search branches over ``horizon x prod(patterns per chain)`` nodes per depth and a
    MIP carries ``horizon x sum(patterns per chain)`` binaries (:mod:`dma_opt.budget`); such a
    configuration can never run an MPC step, so it is refused when it is read, naming the key.
    Chains whose pattern count alone is over the budget are left to the command that enumerates
    them (``force`` and ``simulate`` need no enumeration).
    """
    from math import comb, prod

    from dma_opt import budget
    from dma_opt.errors import BudgetError
    from dma_opt.model.pattern_sets import chain_patterns

    counts = []
    for ch in chains:
        if ch.identical:
            n = comb(ch.units[0].n_healthy + ch.n_units, ch.n_units)
        else:
            n = prod(int(v) + 1 for v in ch.n_healthy)
        if n > bud.max_patterns:
            return
        counts.append(len(chain_patterns(ch, mpc.max_level)) if mpc.max_level is not None
                      else n)
    with budget.use(bud):
        try:
            if solver == "search":
                budget.check_search(counts, mpc.horizon)
            else:
                budget.check_mip(counts, mpc.horizon)
        except BudgetError as exc:
            raise ConfigError(f"mpc.horizon = {mpc.horizon} is too long for solver "
                              f"{solver!r}: {exc}") from None


def default_config() -> Config:
    """The built-in default actuator and plant (``docs/actuator.md``)."""
    return config_from_dict({}, "<default>")


def load_config(path: str | os.PathLike[str] | None) -> Config:
    """Read a TOML configuration file, or return the default configuration for ``None``."""
    if path is None:
        return default_config()
    from dma_opt.io import check_input_file

    p = check_input_file(path, "config file", ConfigError)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return config_from_dict(data, str(p))
