r"""Study specifications: a TOML file that names a sweep of closed-loop runs, validated up front.

A study is the Cartesian product

.. math::
    \text{runs} = \text{points}(\text{axes}) \times \text{scenarios} \times \text{controllers}
    \times \{0, \dots, \text{repeats} - 1\},

each run one closed loop on the exact plant (:func:`dma_opt.sim.run_loop`).  A spec file::

    [study]
    name = "codesign"            # required
    description = "..."
    seed = 1                     # study seed (random axes, per-run seeds)
    repeats = 1                  # runs per (point, scenario, controller), each its own seed
    t_final = 3.0                # s per run
    window = 0.75                # s: final window of the metrics (default min(0.75, t_final / 4))
    sample_dt = 0.001            # s: uniform samples for the metrics (0: events and instants only)
    steps = true                 # write the per-step table of every run
    metrics = ["radius", "toggles_per_second"]   # the report's metrics (every metric is recorded)

    [config]                     # the base configuration: a file and/or tables as in a config file
                                 # (its mpc.reference is replaced by each scenario's reference)
    file = "base.toml"           # relative to the spec (optional)
    [config.plant]
    mass = 0.5
    [config.budget]              # resource limits (dma_opt.budget.Budget), in force for every run
    max_joint_patterns = 100000

    [[axes]]                     # any configuration value, or a scenario field
    key = "unit.stiffness"       # table.key of the configuration, or scenario.<field>
    values = [80.0, 105.0]       # or linspace = [start, stop, num], range = [start, stop, step]
                                 # (integers, stop included) or random = {low, high, samples,
                                 # log = false, integer = false}
    with = {"scenario.reference" = [0.08, 0.09]}   # set together, one value per value (optional)

    [[scenarios]]
    name = "step"
    x0 = 0.095                   # m
    v0 = 0.0                     # m/s
    reference = 0.090            # m
    disturbance = 0.0            # N, added to plant.disturbance
    disturbance_schedule = [[1.5, 0.5]]   # [time s, force N]: piecewise-constant changes
    failures = [{time = 1.0, chain = 0, unit = 1, motor_unit = 0}]
    failed_count = 0             # motor units failing at failure_time, drawn from the run's seed
    failure_time = 0.0
    inform_controller = false    # tell the controller (HybridMPC.set_chains) when units fail
    position_noise = 0.0         # m, standard deviation of the measured position
    stiffness_spread = 0.0       # relative std of each lobe's stiffness in the plant (not the model)
    rest_active_spread = 0.0     # relative std of each lobe's active rest length (plant only)
    holding_force_spread = 0.0   # relative std of each lobe's holding force (plant only)

    [[controllers]]
    name = "baseline"            # unique
    type = "baseline"            # a key of dma_opt.studies.controllers.CONTROLLER_TYPES
    [controllers.settings]       # the type's settings (BaselineSettings / MPCSettings fields)
    method = "II"
    [controllers.options]        # the type's options (e.g. HybridMPC keyword arguments)

Seeds come from the run's identity, never from the order: ``seed = H(study seed, point, scenario,
repeat)`` with ``H`` the first 63 bits of a SHA-256 (the controller is left out on purpose, so every
controller meets the same spread, failures and noise at the same point).  A run's id is the
SHA-256 of everything that determines its result (resolved configuration, scenario, controller,
seed, durations), so a resumed or extended study recognises the runs it already has.

Every error (unknown key, axis over a missing key, a value the actuator cannot take, an empty
grid, an unknown controller type or setting) is a :class:`~dma_opt.errors.ConfigError` naming
the key and the file, raised by :func:`load_spec` before any run starts.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from dma_opt.config import Config, config_from_dict, default_config
from dma_opt.errors import ConfigError, DmaOptError

__all__ = [
    "Axis",
    "ControllerSpec",
    "Failure",
    "RunSpec",
    "Scenario",
    "StudySpec",
    "axis_label",
    "load_spec",
    "spec_from_dict",
]

_STUDY_KEYS = {"name", "description", "seed", "repeats", "t_final", "window", "sample_dt",
               "steps", "metrics"}
_TOP_KEYS = {"study", "config", "axes", "scenarios", "controllers"}
_CONFIG_TABLES = ("unit", "chain", "plant", "mpc", "budget")


def _canonical(obj: Any) -> str:
    """Canonical JSON (sorted keys, no spaces; floats by repr) used for hashes and ids."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def stable_hash(obj: Any, n: int = 16) -> str:
    """The first ``n`` hex digits of the SHA-256 of ``obj``'s canonical JSON.

    Parameters
    ----------
    obj : object
        JSON-serialisable (keys sorted; anything else by ``str``).
    n : int
        Hex digits to keep.
    """
    return hashlib.sha256(_canonical(obj).encode()).hexdigest()[:n]


def derive_seed(*parts: Any) -> int:
    """A 63-bit seed from the canonical JSON of ``parts`` (order of runs plays no part)."""
    digest = hashlib.sha256(_canonical(list(parts)).encode()).digest()
    return int.from_bytes(digest[:8], "big") & ((1 << 63) - 1)


# --- scenarios ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Failure:
    """A motor unit that fails at ``time``: its solenoid never energises again.

    Attributes
    ----------
    time : float
        Failure time in s (>= 0).
    chain, unit, motor_unit : int
        Which motor unit (chain 0 is chain A, 1 chain B of an antagonistic pair).
    """

    time: float
    chain: int
    unit: int
    motor_unit: int


@dataclass(frozen=True)
class Scenario:
    """One closed-loop situation (see the module docstring for the fields' meaning).

    Attributes
    ----------
    name : str
        Unique name.
    x0, v0 : float
        Initial position (m) and velocity (m/s).
    reference : float
        Position reference (m).
    disturbance : float
        Constant disturbance (N) added to ``plant.disturbance``.
    disturbance_schedule : tuple of (float, float)
        ``(time, force)``: from ``time`` on the scheduled force replaces ``disturbance``.
    failures : tuple of Failure
        Motor units that fail at given times.
    failed_count : int
        Further motor units that fail at ``failure_time``, drawn from the run's seed among the
        healthy ones.
    failure_time : float
        When the ``failed_count`` motor units fail (s).
    inform_controller : bool
        Tell the controller of each failure (``set_chains``) when it has that method.
    position_noise : float
        Standard deviation (m) of zero-mean Gaussian noise on the measured position.
    stiffness_spread, rest_active_spread, holding_force_spread : float
        Relative standard deviation of each lobe's value in the *plant* (the controllers keep the
        nominal model): ``k_ij = k (1 + s z_ij)``, ``z_ij ~ N(0, 1)`` from the run's seed.
    """

    name: str
    x0: float = 0.095
    v0: float = 0.0
    reference: float = 0.090
    disturbance: float = 0.0
    disturbance_schedule: tuple[tuple[float, float], ...] = ()
    failures: tuple[Failure, ...] = ()
    failed_count: int = 0
    failure_time: float = 0.0
    inform_controller: bool = False
    position_noise: float = 0.0
    stiffness_spread: float = 0.0
    rest_active_spread: float = 0.0
    holding_force_spread: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (lists for tuples)."""
        d = asdict(self)
        d["disturbance_schedule"] = [list(p) for p in self.disturbance_schedule]
        d["failures"] = [asdict(f) for f in self.failures]
        return d

    @property
    def random(self) -> bool:
        """Whether the run's seed matters (spread, random failures or noise)."""
        return bool(self.failed_count or self.position_noise or self.stiffness_spread
                    or self.rest_active_spread or self.holding_force_spread)


_SCENARIO_TYPES: dict[str, tuple[type, ...]] = {
    "name": (str,), "x0": (float, int), "v0": (float, int), "reference": (float, int),
    "disturbance": (float, int), "disturbance_schedule": (list,), "failures": (list,),
    "failed_count": (int,), "failure_time": (float, int), "inform_controller": (bool,),
    "position_noise": (float, int), "stiffness_spread": (float, int),
    "rest_active_spread": (float, int), "holding_force_spread": (float, int),
}
_FAILURE_KEYS = {"time", "chain", "unit", "motor_unit"}


def _check_types(table: Any, where: str, allowed: dict[str, tuple[type, ...]], src: str) -> dict:
    if not isinstance(table, dict):
        raise ConfigError(f"{src}: {where} must be a table but is {type(table).__name__}")
    out = {}
    for k, v in table.items():
        if k not in allowed:
            raise ConfigError(f"{src}: unknown key '{where}.{k}'; known keys: "
                              + ", ".join(sorted(allowed)))
        types = allowed[k]
        if not isinstance(v, types) or (isinstance(v, bool) and bool not in types):
            want = " or ".join(t.__name__ for t in types)
            raise ConfigError(f"{src}: '{where}.{k}' must be {want} but is "
                              f"{type(v).__name__} ({v!r})")
        if isinstance(v, int) and not isinstance(v, bool) and float in types:
            v = float(v)
        out[k] = v
    return out


def _scenario_from(table: Any, where: str, src: str) -> Scenario:
    t = _check_types(table, where, _SCENARIO_TYPES, src)
    if "name" not in t:
        raise ConfigError(f"{src}: {where} needs a 'name'")
    sched = []
    for i, item in enumerate(t.pop("disturbance_schedule", [])):
        ok = (isinstance(item, list) and len(item) == 2
              and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in item))
        if not ok:
            raise ConfigError(f"{src}: '{where}.disturbance_schedule[{i}]' must be [time, force] "
                              f"but is {item!r}")
        sched.append((float(item[0]), float(item[1])))
    fails = []
    for i, item in enumerate(t.pop("failures", [])):
        ft = _check_types(item, f"{where}.failures[{i}]",
                          {"time": (float, int), "chain": (int,), "unit": (int,),
                           "motor_unit": (int,)}, src)
        missing = _FAILURE_KEYS - set(ft)
        if missing:
            raise ConfigError(f"{src}: '{where}.failures[{i}]' lacks {', '.join(sorted(missing))}")
        fails.append(Failure(**ft))
    sc = Scenario(**t, disturbance_schedule=tuple(sched), failures=tuple(fails))
    _check_scenario_values(sc, where, src)
    return sc


def _check_scenario_values(sc: Scenario, where: str, src: str) -> None:
    for name in ("x0", "v0", "reference", "disturbance", "failure_time", "position_noise",
                 "stiffness_spread", "rest_active_spread", "holding_force_spread"):
        v = getattr(sc, name)
        if not math.isfinite(v):
            raise ConfigError(f"{src}: '{where}.{name}' must be finite but is {v!r}")
    for name in ("failure_time", "position_noise", "stiffness_spread", "rest_active_spread",
                 "holding_force_spread"):
        if getattr(sc, name) < 0:
            raise ConfigError(f"{src}: '{where}.{name}' must be >= 0 but is {getattr(sc, name)!r}")
    if sc.failed_count < 0:
        raise ConfigError(f"{src}: '{where}.failed_count' must be >= 0 but is {sc.failed_count}")
    times = [t for t, _ in sc.disturbance_schedule]
    if any(not math.isfinite(t) or t < 0 for t in times) or times != sorted(times):
        raise ConfigError(f"{src}: '{where}.disturbance_schedule' times must be finite, >= 0 and "
                          f"increasing but are {times}")
    for i, f in enumerate(sc.failures):
        if not (math.isfinite(f.time) and f.time >= 0):
            raise ConfigError(f"{src}: '{where}.failures[{i}].time' must be >= 0 but is {f.time!r}")


def check_scenario_against(sc: Scenario, cfg: Config, where: str, src: str) -> None:
    """Raise ConfigError if ``sc`` asks what the actuator of ``cfg`` cannot do.

    Parameters
    ----------
    sc : Scenario
        The scenario (its start state, failures and reference).
    cfg : Config
        The run's configuration.
    where, src : str
        Named in the error (the scenario and the spec file).
    """
    chains = cfg.chains()
    for i, f in enumerate(sc.failures):
        w = f"{where}.failures[{i}]"
        if not 0 <= f.chain < len(chains):
            raise ConfigError(f"{src}: '{w}.chain' = {f.chain} but the load has "
                              f"{len(chains)} chain(s)")
        ch = chains[f.chain]
        if not 0 <= f.unit < ch.n_units:
            raise ConfigError(f"{src}: '{w}.unit' = {f.unit} but a chain has {ch.n_units} units")
        n_mu = ch.units[f.unit].n_motor_units
        if not 0 <= f.motor_unit < n_mu:
            raise ConfigError(f"{src}: '{w}.motor_unit' = {f.motor_unit} but unit {f.unit} has "
                              f"{n_mu} motor units")
    healthy = sum(int(u.n_healthy) for ch in chains for u in ch.units)
    if sc.failed_count + len(sc.failures) > healthy:
        raise ConfigError(f"{src}: '{where}.failed_count' = {sc.failed_count} (+ "
                          f"{len(sc.failures)} listed failures) but the actuator has only "
                          f"{healthy} healthy motor units")
    from dma_opt.errors import ParameterError
    from dma_opt.model.ranges import check_position, check_velocity

    load = cfg.load()
    for name in ("x0", "reference"):  # a possible position at all (with the mm hint), first
        try:
            check_position(chains, load, getattr(sc, name), f"'{where}.{name}'")
        except ParameterError as exc:
            raise ConfigError(f"{src}: {exc}") from None
    try:
        check_velocity(chains, load, sc.v0, f"'{where}.v0'")
    except ParameterError as exc:
        raise ConfigError(f"{src}: {exc}") from None
    m = cfg.mpc
    if not (m.x_min <= sc.reference <= m.x_max):
        raise ConfigError(f"{src}: '{where}.reference' = {sc.reference} m lies outside the "
                          f"position bounds [mpc.x_min, mpc.x_max] = [{m.x_min}, {m.x_max}]")


# --- controllers --------------------------------------------------------------------------------
@dataclass(frozen=True)
class ControllerSpec:
    """One controller of the study.

    Attributes
    ----------
    name : str
        Unique name (a column of the results).
    type : str
        A key of :data:`dma_opt.studies.controllers.CONTROLLER_TYPES`.
    settings : dict
        The type's settings (validated by the type).
    options : dict
        The type's options (validated by the type).
    """

    name: str
    type: str
    settings: dict[str, Any] = field(default_factory=dict)
    options: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict."""
        return {"name": self.name, "type": self.type, "settings": dict(self.settings),
                "options": dict(self.options)}


# --- axes ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Axis:
    """One swept value.

    Attributes
    ----------
    key : str
        ``table.key`` of the configuration (``unit.stiffness``, ``chain.n_units``,
        ``plant.mass``, ``mpc.r_toggle``, ...) or ``scenario.<field>``.
    values : tuple
        The values, in order (after expanding a linspace, range or random sample).
    label : str
        Name for plots (default: the key).
    linked : tuple of (str, tuple)
        Further keys set together with this one (``with = {key = [values]}``, one value per
        value of the axis), e.g. the reference and bounds that scale with ``chain.n_units``.
    """

    key: str
    values: tuple[Any, ...]
    label: str = ""
    linked: tuple[tuple[str, tuple[Any, ...]], ...] = ()

    @property
    def keys(self) -> tuple[str, ...]:
        """The axis key and its linked keys."""
        return (self.key, *(k for k, _ in self.linked))

    def point(self, i: int) -> dict[str, Any]:
        """The values the axis sets at its ``i``-th value (its key and the linked keys).

        Parameters
        ----------
        i : int
            Index into :attr:`values`.
        """
        return {self.key: self.values[i], **{k: v[i] for k, v in self.linked}}

    @property
    def is_scenario(self) -> bool:
        """The axis sets a scenario field rather than a configuration value."""
        return self.key.startswith("scenario.")


_AXIS_KEYS = {"key", "values", "linspace", "range", "random", "label", "with"}
_RANDOM_KEYS = {"low", "high", "samples", "log", "integer"}


def _clean(v: float) -> float:
    return float(f"{float(v):.12g}")


def _check_key(key: Any, where: str, src: str, known: dict[str, set[str]]) -> None:
    """Raise ConfigError unless ``key`` is ``table.key`` of a configuration or a scenario field."""
    if not isinstance(key, str):
        raise ConfigError(f"{src}: {where} must be a string like 'unit.stiffness' but is {key!r}")
    table_name, _, name = key.partition(".")
    if table_name == "scenario":
        allowed = set(_SCENARIO_TYPES) - {"name", "failures", "disturbance_schedule"}
        if name not in allowed:
            raise ConfigError(f"{src}: {where} = {key!r} is not a scenario field; sweepable "
                              "fields: " + ", ".join(sorted(allowed)))
    elif table_name not in known or name not in known[table_name]:
        if table_name not in known:
            raise ConfigError(f"{src}: {where} = {key!r}: no table {table_name!r} in a "
                              f"configuration; known: {', '.join(known)} or scenario")
        raise ConfigError(f"{src}: {where} = {key!r} is not a configuration key; known "
                          f"keys of [{table_name}]: {', '.join(sorted(known[table_name]))}")


def _axis_from(table: Any, i: int, src: str, seed: int, known: dict[str, set[str]]) -> Axis:
    where = f"axes[{i}]"
    if not isinstance(table, dict):
        raise ConfigError(f"{src}: {where} must be a table but is {type(table).__name__}")
    for k in table:
        if k not in _AXIS_KEYS:
            raise ConfigError(f"{src}: unknown key '{where}.{k}'; known keys: "
                              + ", ".join(sorted(_AXIS_KEYS)))
    key = table.get("key")
    _check_key(key, f"'{where}.key'", src, known)
    forms = [f for f in ("values", "linspace", "range", "random") if f in table]
    if len(forms) != 1:
        raise ConfigError(f"{src}: {where} ({key}) needs exactly one of values, linspace, range, "
                          f"random but has {forms or 'none'}")
    form = forms[0]
    spec = table[form]
    if form == "values":
        if not isinstance(spec, list):
            raise ConfigError(f"{src}: '{where}.values' must be a list but is {spec!r}")
        values = tuple(spec)
    elif form == "linspace":
        ok = (isinstance(spec, list) and len(spec) == 3
              and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in spec)
              and isinstance(spec[2], int))
        if not ok:
            raise ConfigError(f"{src}: '{where}.linspace' must be [start, stop, num] (num an "
                              f"integer) but is {spec!r}")
        values = tuple(_clean(v) for v in np.linspace(spec[0], spec[1], spec[2]))
    elif form == "range":
        ok = (isinstance(spec, list) and len(spec) == 3
              and all(isinstance(x, int) and not isinstance(x, bool) for x in spec))
        if not ok or spec[2] == 0:
            raise ConfigError(f"{src}: '{where}.range' must be three integers [start, stop, step] "
                              f"(step != 0, stop included) but is {spec!r}")
        stop = spec[1] + (1 if spec[2] > 0 else -1)
        values = tuple(range(spec[0], stop, spec[2]))
    else:
        if not isinstance(spec, dict):
            raise ConfigError(f"{src}: '{where}.random' must be a table {{low, high, samples}} "
                              f"but is {spec!r}")
        for k in spec:
            if k not in _RANDOM_KEYS:
                raise ConfigError(f"{src}: unknown key '{where}.random.{k}'; known keys: "
                                  + ", ".join(sorted(_RANDOM_KEYS)))
        try:
            low, high, n = float(spec["low"]), float(spec["high"]), spec["samples"]
        except KeyError as exc:
            raise ConfigError(f"{src}: '{where}.random' lacks {exc.args[0]!r}") from None
        if not isinstance(n, int) or isinstance(n, bool) or not (low < high):
            raise ConfigError(f"{src}: '{where}.random' needs low < high and an integer samples "
                              f"but is {spec!r}")
        rng = np.random.default_rng(derive_seed("axis", seed, key))
        if spec.get("log", False):
            if low <= 0:
                raise ConfigError(f"{src}: '{where}.random' with log = true needs low > 0")
            raw = np.exp(rng.uniform(math.log(low), math.log(high), n))
        else:
            raw = rng.uniform(low, high, n)
        if spec.get("integer", False):
            values = tuple(int(v) for v in np.floor(raw + 0.5).astype(int))
        else:
            values = tuple(_clean(v) for v in raw)
    if len(values) == 0:
        raise ConfigError(f"{src}: axis '{key}' ({where}) is empty: it would give no runs")
    if len(set(map(_canonical, values))) != len(values):
        raise ConfigError(f"{src}: axis '{key}' ({where}) repeats a value: {list(values)}")
    label = table.get("label", key)
    if not isinstance(label, str):
        raise ConfigError(f"{src}: '{where}.label' must be a string but is {label!r}")
    linked = []
    with_t = table.get("with", {})
    if not isinstance(with_t, dict):
        raise ConfigError(f"{src}: '{where}.with' must be a table of key = [values] but is "
                          f"{with_t!r}")
    for k, vals in with_t.items():
        _check_key(k, f"a key of '{where}.with'", src, known)
        if k == key:
            raise ConfigError(f"{src}: '{where}.with' repeats the axis key {key!r}")
        if not isinstance(vals, list) or len(vals) != len(values):
            raise ConfigError(f"{src}: '{where}.with.{k}' must list one value per value of "
                              f"'{key}' ({len(values)}) but is {vals!r}")
        linked.append((k, tuple(vals)))
    return Axis(key, values, label, tuple(linked))


# --- runs ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunSpec:
    """One closed-loop run of a study, everything a worker needs (picklable, self-contained).

    Attributes
    ----------
    run_id : str
        Content hash (16 hex digits) of everything that determines the result.
    study : str
        Study name.
    point : dict
        Axis key -> value of this run.
    config : dict
        The resolved configuration's tables (:meth:`dma_opt.config.Config.to_dict`).
    config_hash : str
        Hash (12 hex digits) of ``config``.
    scenario : Scenario
        The scenario with the point's scenario fields applied.
    controller : ControllerSpec
        The controller.
    repeat : int
        Repeat index.
    seed : int
        The run's seed (from its identity).
    t_final, window, sample_dt : float
        Run length, metric window and sampling step in s.
    record_steps : bool
        Return the per-step table.
    """

    run_id: str
    study: str
    point: dict[str, Any]
    config: dict[str, Any]
    config_hash: str
    scenario: Scenario
    controller: ControllerSpec
    repeat: int
    seed: int
    t_final: float
    window: float
    sample_dt: float
    record_steps: bool = True

    @property
    def group(self) -> tuple[str, str, float]:
        """Runs sharing solver tables: same configuration, controller and reference."""
        return (self.config_hash, self.controller.name, self.scenario.reference)


@dataclass(frozen=True)
class StudySpec:
    """A validated study (see the module docstring).

    Attributes
    ----------
    name, description : str
    seed, repeats : int
    t_final, window, sample_dt : float
    record_steps : bool
    metrics : tuple of str
        Metrics the report shows.
    base : dict
        The base configuration's tables.
    axes : tuple of Axis
    scenarios : tuple of Scenario
    controllers : tuple of ControllerSpec
    source : str
        Path of the spec (or ``"<dict>"``).
    text : str
        The spec file's text (stored beside the results).
    """

    name: str
    description: str
    seed: int
    repeats: int
    t_final: float
    window: float
    sample_dt: float
    record_steps: bool
    metrics: tuple[str, ...]
    base: dict[str, Any]
    axes: tuple[Axis, ...]
    scenarios: tuple[Scenario, ...]
    controllers: tuple[ControllerSpec, ...]
    source: str = "<dict>"
    text: str = ""

    @property
    def n_points(self) -> int:
        """Number of axis points (1 without axes)."""
        return math.prod(len(a.values) for a in self.axes) if self.axes else 1

    @property
    def n_runs(self) -> int:
        """Number of runs."""
        return self.n_points * len(self.scenarios) * len(self.controllers) * self.repeats

    def points(self) -> list[dict[str, Any]]:
        """Every axis point (key -> value), first axis slowest."""
        if not self.axes:
            return [{}]
        out = []
        for combo in itertools.product(*(range(len(a.values)) for a in self.axes)):
            pt: dict[str, Any] = {}
            for a, i in zip(self.axes, combo, strict=True):
                pt.update(a.point(i))
            out.append(pt)
        return out

    def config_for(self, point: dict[str, Any]) -> Config:
        """The configuration of a point (base tables with the point's configuration values).

        Parameters
        ----------
        point : dict
            Axis key -> value (scenario keys are ignored here).

        Raises
        ------
        ConfigError
            A value the actuator cannot take, naming the key and the point.
        """
        data = copy.deepcopy(self.base)
        for key, value in point.items():
            if key.startswith("scenario."):
                continue
            table, _, name = key.partition(".")
            data.setdefault(table, {})[name] = copy.deepcopy(value)
        _reference_within_bounds(data)
        where = ", ".join(f"{k} = {v!r}" for k, v in point.items() if not k.startswith("scenario."))
        src = f"{self.source} (point {where})" if where else self.source
        return config_from_dict(data, src)

    def runs(self) -> list[RunSpec]:
        """Every run, validated: a ConfigError names the key before anything runs."""
        from dma_opt.studies.controllers import validate_controller

        out: list[RunSpec] = []
        for point in self.points():
            cfg = self.config_for(point)
            cfg_dict = config_tables(cfg)
            cfg_hash = stable_hash(cfg_dict, 12)
            sc_over = {k.partition(".")[2]: v for k, v in point.items()
                       if k.startswith("scenario.")}
            for sc0 in self.scenarios:
                where = f"scenarios[{sc0.name}]"
                try:
                    sc = replace(sc0, **sc_over) if sc_over else sc0
                except TypeError as exc:  # pragma: no cover - keys checked in _axis_from
                    raise ConfigError(f"{self.source}: {exc}") from None
                if sc_over:
                    _check_types({k: getattr(sc, k) for k in sc_over}, where, _SCENARIO_TYPES,
                                 self.source)
                    _check_scenario_values(sc, where, self.source)
                check_scenario_against(sc, cfg, where, self.source)
                for ctl in self.controllers:
                    validate_controller(ctl, cfg, sc, f"{self.source}: controllers[{ctl.name}]")
                    for rep in range(self.repeats):
                        seed = derive_seed(self.seed, point, sc0.name, rep)
                        ident = {"config": cfg_dict, "scenario": sc.to_dict(),
                                 "controller": ctl.to_dict(), "seed": seed,
                                 "t_final": self.t_final, "window": self.window,
                                 "sample_dt": self.sample_dt}
                        out.append(RunSpec(
                            run_id=stable_hash(ident), study=self.name, point=dict(point),
                            config=cfg_dict, config_hash=cfg_hash, scenario=sc, controller=ctl,
                            repeat=rep, seed=seed, t_final=self.t_final, window=self.window,
                            sample_dt=self.sample_dt, record_steps=self.record_steps))
        ids = [r.run_id for r in out]
        if len(set(ids)) != len(ids):
            raise ConfigError(f"{self.source}: two runs of the study are identical (same "
                              "configuration, scenario, controller and seed); remove the duplicate "
                              "scenario or controller")
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (for the store and the report)."""
        return {
            "name": self.name, "description": self.description, "seed": self.seed,
            "repeats": self.repeats, "t_final": self.t_final, "window": self.window,
            "sample_dt": self.sample_dt, "record_steps": self.record_steps,
            "metrics": list(self.metrics), "base": self.base,
            "axes": [{"key": a.key, "values": list(a.values), "label": a.label,
                      "with": {k: list(v) for k, v in a.linked}} for a in self.axes],
            "scenarios": [s.to_dict() for s in self.scenarios],
            "controllers": [c.to_dict() for c in self.controllers],
            "n_runs": self.n_runs, "source": self.source,
        }


def _reference_within_bounds(data: dict[str, Any]) -> None:
    """The scenarios give the reference: keep ``[mpc] reference`` (unused) within new bounds."""
    mpc = data.get("mpc")
    if isinstance(mpc, dict) and "reference" not in mpc and ("x_min" in mpc or "x_max" in mpc):
        lo, hi = mpc.get("x_min", 0.076), mpc.get("x_max", 0.100)
        if isinstance(lo, (int, float)) and isinstance(hi, (int, float)):
            mpc["reference"] = 0.5 * (lo + hi)


def config_tables(cfg: Config) -> dict[str, Any]:
    """``cfg.to_dict()`` without unset (None) values: tables ``config_from_dict`` reads back.

    Parameters
    ----------
    cfg : Config
        A configuration.
    """
    def strip(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: strip(x) for k, x in v.items() if x is not None}
        if isinstance(v, list):
            return [strip(x) for x in v]
        return v

    return strip(cfg.to_dict())


KEY_UNITS: dict[str, str] = {
    "unit.stiffness": "N/m", "unit.rest_active": "m", "unit.rest_inactive": "m",
    "unit.holding_force": "N",
    "plant.mass": "kg", "plant.return_stiffness": "N/m", "plant.return_length": "m",
    "plant.fixture_distance": "m", "plant.gravity": "m/s^2", "plant.damping": "N s/m",
    "plant.disturbance": "N", "plant.control_period": "s", "plant.switch_on_time": "s",
    "plant.switch_off_time": "s",
    "mpc.reference": "m", "mpc.x_min": "m", "mpc.x_max": "m", "mpc.time_limit": "s",
    "scenario.x0": "m", "scenario.v0": "m/s", "scenario.reference": "m",
    "scenario.disturbance": "N", "scenario.failure_time": "s", "scenario.position_noise": "m",
}
"""SI unit of each axis key that has one (counts, weights, flags and relative spreads have none)."""


def axis_label(key: str) -> str:
    """The label of an axis without its own ``label``: the key and its unit.

    Parameters
    ----------
    key : str
        The axis key (``"unit.stiffness"``, ``"scenario.x0"``).

    Returns
    -------
    str
        ``"unit.stiffness (N/m)"``; the key alone where it has no unit (``"chain.n_units"``).
    """
    unit = KEY_UNITS.get(key)
    return f"{key} ({unit})" if unit else key


def _known_config_keys() -> dict[str, set[str]]:
    d = default_config().to_dict()
    d["chain"]["units"] = []
    return {t: set(v) for t, v in d.items()}


def metric_names() -> tuple[str, ...]:
    """Names of every recorded metric (TrajectoryMetrics fields and the solve statistics)."""
    from dma_opt.control.metrics import TrajectoryMetrics
    from dma_opt.studies.engine import SOLVE_COLUMNS

    return tuple(f.name for f in fields(TrajectoryMetrics)) + SOLVE_COLUMNS


def spec_from_dict(data: dict[str, Any], source: str = "<dict>", *, base_dir: Path | None = None,
                   text: str = "") -> StudySpec:
    """Build and validate a :class:`StudySpec` from parsed TOML.

    Parameters
    ----------
    data : dict
        The parsed spec.
    source : str
        Where it came from (named in every error).
    base_dir : pathlib.Path, optional
        Folder that ``config.file`` is relative to (default: the current folder).
    text : str
        The spec's text, kept for the store.

    Raises
    ------
    ConfigError
        Anything wrong, naming the key and ``source``; also when any run's configuration,
        scenario or controller is invalid (every run is resolved here).
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: a study spec must be a table")
    for k in data:
        if k not in _TOP_KEYS:
            raise ConfigError(f"{source}: unknown table or key '{k}'; known: "
                              + ", ".join(sorted(_TOP_KEYS)))
    st = data.get("study")
    if not isinstance(st, dict) or "name" not in st:
        raise ConfigError(f"{source}: a [study] table with a 'name' is required")
    st = _check_types(st, "study", {
        "name": (str,), "description": (str,), "seed": (int,), "repeats": (int,),
        "t_final": (float, int), "window": (float, int), "sample_dt": (float, int),
        "steps": (bool,), "metrics": (list,)}, source)
    name = st["name"]
    if not name or any(c in name for c in "/\\\n"):
        raise ConfigError(f"{source}: 'study.name' must be a non-empty name without slashes "
                          f"but is {name!r}")
    repeats = st.get("repeats", 1)
    if repeats < 1:
        raise ConfigError(f"{source}: 'study.repeats' must be >= 1 but is {repeats}")
    t_final = st.get("t_final", 3.0)
    if not (math.isfinite(t_final) and t_final > 0):
        raise ConfigError(f"{source}: 'study.t_final' must be > 0 (s) but is {t_final!r}")
    window = st.get("window", min(0.75, t_final / 4))
    if not (0 < window <= t_final):
        raise ConfigError(f"{source}: 'study.window' must be in (0, t_final = {t_final}] but is "
                          f"{window!r}")
    sample_dt = st.get("sample_dt", 1e-3)
    if not (math.isfinite(sample_dt) and sample_dt >= 0):
        raise ConfigError(f"{source}: 'study.sample_dt' must be >= 0 (s) but is {sample_dt!r}")
    known_metrics = metric_names()
    metrics = st.get("metrics", ["radius", "position_radius", "toggles_per_second",
                                 "coil_on_time", "settling_time"])
    for m in metrics:
        if m not in known_metrics:
            raise ConfigError(f"{source}: 'study.metrics' names {m!r}, which is no metric; known: "
                              + ", ".join(known_metrics))
    # base configuration
    cfg_t = data.get("config", {})
    if not isinstance(cfg_t, dict):
        raise ConfigError(f"{source}: [config] must be a table")
    base: dict[str, Any] = {}
    for k in cfg_t:
        if k not in (*_CONFIG_TABLES, "file"):
            raise ConfigError(f"{source}: unknown key 'config.{k}'; known: file, "
                              + ", ".join(_CONFIG_TABLES))
    if "file" in cfg_t:
        if not isinstance(cfg_t["file"], str):
            raise ConfigError(f"{source}: 'config.file' must be a path string")
        p = Path(cfg_t["file"])
        if not p.is_absolute():
            p = (base_dir or Path.cwd()) / p
        if not p.is_file():
            raise ConfigError(f"{source}: 'config.file' = {cfg_t['file']!r}: no such file ({p})")
        try:
            base = tomllib.loads(p.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    for t in _CONFIG_TABLES:
        if t in cfg_t:
            if not isinstance(cfg_t[t], dict):
                raise ConfigError(f"{source}: [config.{t}] must be a table")
            base.setdefault(t, {}).update(copy.deepcopy(cfg_t[t]))
    try:
        checked = copy.deepcopy(base)
        _reference_within_bounds(checked)
        config_from_dict(checked, f"{source} [config]")
    except DmaOptError as exc:
        raise ConfigError(str(exc)) from None
    seed = st.get("seed", 0)
    known = _known_config_keys()
    axes_t = data.get("axes", [])
    if not isinstance(axes_t, list):
        raise ConfigError(f"{source}: 'axes' must be an array of tables ([[axes]])")
    axes = tuple(_axis_from(a, i, source, seed, known) for i, a in enumerate(axes_t))
    keys = [k for a in axes for k in a.keys]
    dup = {k for k in keys if keys.count(k) > 1}
    if dup:
        raise ConfigError(f"{source}: axis key(s) {', '.join(sorted(dup))} appear twice")
    sc_t = data.get("scenarios")
    if not isinstance(sc_t, list) or not sc_t:
        raise ConfigError(f"{source}: at least one [[scenarios]] table is required")
    scenarios = tuple(_scenario_from(s, f"scenarios[{i}]", source) for i, s in enumerate(sc_t))
    names = [s.name for s in scenarios]
    if len(set(names)) != len(names):
        raise ConfigError(f"{source}: scenario names must be unique but are {names}")
    ct = data.get("controllers")
    if not isinstance(ct, list) or not ct:
        raise ConfigError(f"{source}: at least one [[controllers]] table is required")
    controllers = []
    for i, c in enumerate(ct):
        c = _check_types(c, f"controllers[{i}]", {"name": (str,), "type": (str,),
                                                  "settings": (dict,), "options": (dict,)}, source)
        if "name" not in c or "type" not in c:
            raise ConfigError(f"{source}: controllers[{i}] needs a 'name' and a 'type'")
        controllers.append(ControllerSpec(c["name"], c["type"], dict(c.get("settings", {})),
                                          dict(c.get("options", {}))))
    cnames = [c.name for c in controllers]
    if len(set(cnames)) != len(cnames):
        raise ConfigError(f"{source}: controller names must be unique but are {cnames}")
    spec = StudySpec(name=name, description=st.get("description", ""), seed=seed,
                     repeats=repeats, t_final=float(t_final), window=float(window),
                     sample_dt=float(sample_dt), record_steps=st.get("steps", True),
                     metrics=tuple(metrics), base=base, axes=axes, scenarios=scenarios,
                     controllers=tuple(controllers), source=source, text=text)
    spec.runs()  # resolve and validate every run now, before anything runs
    return spec


def load_spec(path: str | Path) -> StudySpec:
    """Read and validate a study spec file (TOML); see the module docstring.

    Parameters
    ----------
    path : path-like
        The spec file.

    Raises
    ------
    ConfigError
        The file is missing or not TOML, or anything in it is invalid (naming the key).
    """
    from dma_opt.io import check_input_file

    p = check_input_file(path, "study spec", ConfigError)
    text = p.read_text(encoding="utf-8")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return spec_from_dict(data, str(p), base_dir=p.parent, text=text)
