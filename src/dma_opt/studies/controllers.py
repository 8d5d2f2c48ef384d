"""The controllers a study can run: one entry of :data:`CONTROLLER_TYPES` per kind.

A :class:`ControllerType` checks a spec's ``[controllers.settings]`` and ``[controllers.options]``
against a run's configuration and scenario before anything runs (:meth:`ControllerType.validate`)
and builds the controller for a run (:meth:`ControllerType.build`).  Another controller is added with one more entry::

    CONTROLLER_TYPES["my_controller"] = ControllerType(
        "my_controller", "one line", validate=..., build=...)

Types here:

* ``baseline``: the paper's SEA observer + state feedback + quantizer,
  :class:`~dma_opt.control.baseline.BaselineController`; ``settings`` are
  :class:`~dma_opt.control.baseline.BaselineSettings` fields (``reference`` and
  ``control_period`` come from the scenario and ``plant.control_period``; complex poles are
  written ``[re, im]``); no options.  Method II tables are built once per chain and worker.
* ``mpc``: the hybrid MPC, :class:`~dma_opt.control.mpc.controller.HybridMPC` built like the
  MPC study's controller (delay compensation of the mean solenoid delay); ``settings`` override
  the configuration's ``[mpc]`` (so an axis over ``mpc.r_toggle`` reaches it; ``reference`` comes
  from the scenario); ``options`` are HybridMPC keyword arguments (:data:`MPC_OPTIONS`).  The
  search's offline cut tables are cached per (actuator, settings) inside each worker process, so
  only the first run of a group pays for them.
* ``linear_mpc``: the continuous-input peer, :class:`~dma_opt.control.linear_mpc.LinearMPC`
  (linear MPC on the SEA model with OSQP, then Method II); ``settings`` are
  :class:`~dma_opt.control.linear_mpc.LinearMPCSettings` fields (``horizon``, ``x_min`` and
  ``x_max`` default to the configuration's ``[mpc]``; ``reference`` comes from the scenario);
  ``options`` are its keyword arguments (:data:`LINEAR_MPC_OPTIONS`; ``delay_steps`` defaults to
  the mean solenoid delay, as for the hybrid MPC).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from dma_opt.config import Config
from dma_opt.errors import ConfigError, DmaOptError
from dma_opt.studies.spec import ControllerSpec, Scenario

__all__ = ["CONTROLLER_TYPES", "LINEAR_MPC_OPTIONS", "MPC_OPTIONS", "ControllerType",
           "build_controller", "validate_controller"]

MPC_OPTIONS = ("solver", "solver_options", "estimate_disturbance", "observer_poles",
               "delay_steps", "fallback", "pullout_margin", "fallback_wn", "fallback_zeta")


@dataclass(frozen=True)
class ControllerType:
    """A kind of controller a study can run.

    Attributes
    ----------
    name : str
        The ``type`` of a ``[[controllers]]`` table.
    description : str
        One line for the docs and the report.
    validate : callable
        ``validate(spec, config, scenario, where)``; raises ConfigError naming ``where``.
    build : callable
        ``build(spec, config, scenario, chains, load, cache) -> controller`` (``reset()`` and
        ``step(measurement)``); ``cache`` is a per-worker dict for tables shared between runs.
    """

    name: str
    description: str
    validate: Callable[[ControllerSpec, Config, Scenario, str], None]
    build: Callable[..., Any]


# --- baseline ---------------------------------------------------------------------------------
def _baseline_settings(spec: ControllerSpec, cfg: Config, sc: Scenario, where: str):
    from dma_opt.control.baseline import BaselineSettings

    names = {f.name: f for f in dataclasses.fields(BaselineSettings)}
    kw: dict[str, Any] = {}
    for k, v in spec.settings.items():
        if k in ("reference", "control_period"):
            raise ConfigError(f"{where}: settings.{k} is set by the scenario / plant.control_period"
                              " and cannot be given here")
        if k not in names:
            raise ConfigError(f"{where}: unknown key 'settings.{k}' of a baseline controller; "
                              f"known: {', '.join(sorted(set(names) - {'reference', 'control_period'}))}")
        if k in ("controller_poles", "observer_poles"):
            if not isinstance(v, list):
                raise ConfigError(f"{where}: settings.{k} must be a list of poles (numbers or "
                                  f"[re, im]) but is {v!r}")
            poles = []
            for p in v:
                if isinstance(p, list) and len(p) == 2:
                    poles.append(complex(float(p[0]), float(p[1])))
                elif isinstance(p, (int, float)) and not isinstance(p, bool):
                    poles.append(float(p))
                else:
                    raise ConfigError(f"{where}: settings.{k} holds {p!r}; a pole is a number or "
                                      "[re, im]")
            v = tuple(poles)
        elif isinstance(v, list):
            v = tuple(v)
        kw[k] = v
    try:
        return BaselineSettings(reference=sc.reference, control_period=cfg.plant.control_period,
                                **kw)
    except (DmaOptError, TypeError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _validate_baseline(spec: ControllerSpec, cfg: Config, sc: Scenario, where: str) -> None:
    if spec.options:
        raise ConfigError(f"{where}: a baseline controller takes no options but has "
                          f"{', '.join(sorted(spec.options))}")
    _baseline_settings(spec, cfg, sc, where)


def _build_baseline(spec: ControllerSpec, cfg: Config, sc: Scenario, chains, load,
                    cache: dict) -> Any:
    from dma_opt.control.baseline import BaselineController
    from dma_opt.control.quantize import LookupTable

    s = _baseline_settings(spec, cfg, sc, f"controllers[{spec.name}]")
    tables = None
    if s.method == "II":
        tables = []
        for ch in chains:
            key = ("lookup", repr(ch), s.n_grid)
            if key not in cache:
                cache[key] = LookupTable.build(ch, n_points=s.n_grid)
            tables.append(cache[key])
        tables = tuple(tables)
    return BaselineController(chains, load, s, tables=tables)


# --- hybrid MPC ---------------------------------------------------------------------------------
def _mpc_settings(spec: ControllerSpec, cfg: Config, sc: Scenario, where: str):
    from dma_opt.control.mpc.problem import MPCSettings

    names = {f.name for f in dataclasses.fields(MPCSettings)}
    for k in spec.settings:
        if k == "reference":
            raise ConfigError(f"{where}: settings.reference is set by the scenario")
        if k not in names:
            raise ConfigError(f"{where}: unknown key 'settings.{k}' of an mpc controller; known: "
                              f"{', '.join(sorted(names - {'reference'}))}")
    try:
        return dataclasses.replace(cfg.mpc, **spec.settings, reference=sc.reference)
    except (DmaOptError, TypeError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _mpc_options(spec: ControllerSpec, cfg: Config, where: str) -> dict[str, Any]:
    from dma_opt.control.mpc import solver_names

    opts = dict(spec.options)
    for k in opts:
        if k not in MPC_OPTIONS:
            raise ConfigError(f"{where}: unknown key 'options.{k}' of an mpc controller; known: "
                              + ", ".join(MPC_OPTIONS))
    opts.setdefault("solver", cfg.mpc_solver)
    if opts["solver"] not in solver_names():
        raise ConfigError(f"{where}: options.solver = {opts['solver']!r}; known solvers: "
                          + ", ".join(solver_names()))
    if "observer_poles" in opts:
        opts["observer_poles"] = tuple(float(p) for p in opts["observer_poles"])
    if opts.get("fallback", "quantizer") not in ("quantizer", "all_off"):
        raise ConfigError(f"{where}: options.fallback must be 'quantizer' or 'all_off' but is "
                          f"{opts['fallback']!r}")
    pm = opts.get("pullout_margin", 0.1)
    if not isinstance(pm, (int, float)) or not 0 <= pm < 1:
        raise ConfigError(f"{where}: options.pullout_margin must be in [0, 1) but is {pm!r}")
    return opts


def _validate_mpc(spec: ControllerSpec, cfg: Config, sc: Scenario, where: str) -> None:
    _mpc_settings(spec, cfg, sc, where)
    _mpc_options(spec, cfg, where)


def _build_mpc(spec: ControllerSpec, cfg: Config, sc: Scenario, chains, load, cache: dict) -> Any:
    from dma_opt.control.mpc.controller import HybridMPC, HybridMPCOptions, make_mpc

    where = f"controllers[{spec.name}]"
    s = _mpc_settings(spec, cfg, sc, where)
    opts = _mpc_options(spec, cfg, where)
    p = cfg.plant
    ref = opts.pop("reference", None)
    # a study's plans must not depend on the clock: the search's tail tables for a new
    # disturbance bin are built inside the solve that needs them, not in a background thread
    # whose finishing time would decide which solves use them (a spec may still ask for it)
    solver_options = dict(opts.pop("solver_options", {}))
    if opts["solver"] == "search":
        solver_options.setdefault("tail_background", False)
    options = HybridMPCOptions(control_period=p.control_period, solver_options=solver_options,
                               **opts)
    if "delay_steps" in opts:
        return HybridMPC(tuple(chains), load, s, options, reference=ref)
    return make_mpc(tuple(chains), load, s, options, switch_on_time=p.switch_on_time,
                    switch_off_time=p.switch_off_time, reference=ref)


# --- continuous-input MPC peer -----------------------------------------------------------------
LINEAR_MPC_OPTIONS = ("estimate_disturbance", "observer_poles", "delay_steps", "n_grid",
                      "pullout_margin", "tie_tol")


def _linear_settings(spec: ControllerSpec, cfg: Config, sc: Scenario, where: str):
    from dma_opt.control.linear_mpc import LinearMPCSettings

    names = {f.name for f in dataclasses.fields(LinearMPCSettings)}
    for k in spec.settings:
        if k == "reference":
            raise ConfigError(f"{where}: settings.reference is set by the scenario")
        if k not in names:
            raise ConfigError(f"{where}: unknown key 'settings.{k}' of a linear_mpc controller; "
                              f"known: {', '.join(sorted(names - {'reference'}))}")
    kw = {"horizon": cfg.mpc.horizon, "x_min": cfg.mpc.x_min, "x_max": cfg.mpc.x_max,
          **spec.settings, "reference": sc.reference}
    try:
        return LinearMPCSettings(**kw)
    except (DmaOptError, TypeError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _linear_options(spec: ControllerSpec, where: str) -> dict[str, Any]:
    opts = dict(spec.options)
    for k in opts:
        if k not in LINEAR_MPC_OPTIONS:
            raise ConfigError(f"{where}: unknown key 'options.{k}' of a linear_mpc controller; "
                              "known: " + ", ".join(LINEAR_MPC_OPTIONS))
    if "observer_poles" in opts:
        opts["observer_poles"] = tuple(float(p) for p in opts["observer_poles"])
    return opts


def _validate_linear(spec: ControllerSpec, cfg: Config, sc: Scenario, where: str) -> None:
    _linear_settings(spec, cfg, sc, where)
    _linear_options(spec, where)


def _build_linear(spec: ControllerSpec, cfg: Config, sc: Scenario, chains, load,
                  cache: dict) -> Any:
    from dma_opt.control.linear_mpc import LinearMPC
    from dma_opt.control.mpc.controller import delay_steps_for

    where = f"controllers[{spec.name}]"
    p = cfg.plant
    opts = _linear_options(spec, where)
    opts.setdefault("delay_steps", delay_steps_for(p.switch_on_time, p.switch_off_time,
                                                   p.control_period))
    return LinearMPC(chains if len(chains) > 1 else chains[0], load,
                     _linear_settings(spec, cfg, sc, where), control_period=p.control_period,
                     **opts)


CONTROLLER_TYPES: dict[str, ControllerType] = {
    "baseline": ControllerType("baseline", "the paper's SEA observer + feedback + quantizer",
                               _validate_baseline, _build_baseline),
    "mpc": ControllerType("mpc", "hybrid MPC (exact search or a MIP backend)", _validate_mpc,
                          _build_mpc),
    "linear_mpc": ControllerType("linear_mpc", "continuous-input MPC peer (OSQP) + Method II",
                                 _validate_linear, _build_linear),
}


def validate_controller(spec: ControllerSpec, cfg: Config, sc: Scenario, where: str) -> None:
    """Check a controller spec against a run's configuration and scenario.

    Parameters
    ----------
    spec : ControllerSpec
        The ``[[controllers]]`` entry.
    cfg : Config
        The run's configuration.
    sc : Scenario
        The run's scenario.
    where : str
        Named in the error (file and controller).

    Raises
    ------
    ConfigError
        Unknown type, setting or option, or a value the type rejects.
    """
    if spec.type not in CONTROLLER_TYPES:
        raise ConfigError(f"{where}: type = {spec.type!r} is unknown; known types: "
                          + ", ".join(CONTROLLER_TYPES))
    CONTROLLER_TYPES[spec.type].validate(spec, cfg, sc, where)


def build_controller(spec: ControllerSpec, cfg: Config, sc: Scenario, chains, load,
                     cache: dict) -> Any:
    """Build the controller of a run.

    Parameters
    ----------
    spec : ControllerSpec
        The ``[[controllers]]`` entry (already validated).
    cfg : Config
        The run's configuration (the controller's nominal model).
    sc : Scenario
        The run's scenario (reference).
    chains : tuple of Chain
        The nominal chains.
    load : Load
        The load.
    cache : dict
        Tables shared by a worker's runs (kept as long as the worker process).

    Returns
    -------
    object
        A controller with ``reset()`` and ``step(measurement)``.
    """
    return CONTROLLER_TYPES[spec.type].build(spec, cfg, sc, chains, load, cache)
