"""The design specification: what to decide, what to aim for, what to respect.

A spec is parsed from TOML tables (read at the CLI edge) by :func:`spec_from_dict`, which checks
every key and value and names the key and the file in its errors.  The format::

    [design]
    n_units = [4]                 # candidate integers: a number or a list to enumerate
    n_chains = [1]                # identical chains in parallel (driven with the same pattern)
    n_motor_units = [6]
    stiffness = "per_unit"        # "shared", "per_unit" or "per_lobe": what the optimizer chooses
    stiffness_bounds = [60.0, 200.0]   # N/m per lobe
    rest_active = 0.019           # m, fixed; or rest_active_bounds = [lo, hi] to free it per unit
    stroke = 0.004                # m, fixed; or stroke_bounds = [lo, hi] to free it per unit
    holding_force = 0.5           # N per active lobe
    norm = "max"                  # "max" (largest weighted error) or "sum_squares"
    starts = 8                    # NLP multistarts per integer choice
    seed = 0

    [[critical]]                  # critical lengths of a pattern at target lengths (sorted)
    pattern = [4, 0, 1, 3]
    targets = [0.0865, 0.0935, 0.0975]
    weight = 1.0                  # errors measured in mm

    [[curve]]                     # a force- (or stiffness-) length curve of a pattern over a range
    pattern = [6, 6, 6, 6]
    lengths = [0.078, 0.086]      # range, sampled at n_points
    n_points = 9
    force = [[0.078, 0.2], [0.086, 1.9]]   # target points (linear between), or:
    # exponential = [amplitude_N, rate_per_m, onset_m]  F = A (exp(b (L - L0)) - 1), 0 below L0
    # stiffness = [[0.080, 40.0], [0.090, 130.0]]   or a stiffness-length target (N/m)
    weight = 1.0                  # errors measured in N

    [[curve]]                     # the envelope over every pattern of an activation level
    level = 8                     # instead of 'pattern': all patterns with 8 motor units on
    envelope = "max"              # "max" (strongest pattern at each length) or "min" (weakest)
    lengths = [0.080, 0.092]
    exponential = [0.05, 300.0, 0.080]   # target, as above (force, exponential or stiffness)
    # level envelopes need design.stiffness = "shared" and fixed rest lengths: every force is then
    # proportional to the one lobe stiffness k and the problem is solved exactly in k

    [constraints]
    operating_max = 0.092         # m: the largest commanded length
    pullout_margin = 0.0005       # m: every pullout pattern's ultimate length >= max + margin
    pullout_patterns = "targets"  # or a list of patterns
    blocked_force_min = 2.0       # N (all motor units on, at the all-off rest length)
    blocked_force_max = 4.0
    length_min = 0.080            # m: bounds on the all-off rest length sum_i l^o_i
    length_max = 0.100
    motor_unit_budget = 24        # total motor units n_chains * n_units * n_motor_units

    [stiffness_range]             # instead of targets: widest stiffness set at a length
    length = 0.090                # m, operating length
    force_window = [0.3, 1.5]     # N: a pattern counts if its force there lies in the window
    pullout_margin = 0.0005       # m: ... and it does not pull out up to length + margin
    min_ratio = 3.0               # required max/min stiffness (with design.minimize = "motor_units")

    [robust]                      # manufacturing variation (sample average / worst case)
    samples = 16
    stiffness_spread = 0.05       # relative, per lobe
    rest_spread = 0.0             # m, per unit (l^a and l^o shifted together)
    distribution = "uniform"      # "uniform" (+- spread) or "normal" (standard deviation)
    mode = "worst"                # "worst" or "expected"
    seed = 1
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

from dma_opt.errors import ConfigError


@dataclass(frozen=True)
class CriticalTarget:
    """Targets for the sorted critical lengths of one pattern.

    Parameters
    ----------
    pattern : tuple of int
        Active motor units per unit (in unit order; units may differ).
    targets : tuple of float
        One target length (m) per partially active unit, matched to the critical lengths in
        increasing order.
    weight : float
        Weight of the errors (measured in mm).
    """

    pattern: tuple[int, ...]
    targets: tuple[float, ...]
    weight: float = 1.0


@dataclass(frozen=True)
class CurveTarget:
    """A target force-length or stiffness-length curve for one pattern over a length range.

    Parameters
    ----------
    pattern : tuple of int
        The pattern whose force (or stiffness) is matched; empty for a level envelope.
    lengths : tuple of float
        Sample chain lengths (m).
    forces : tuple of float
        Target value at each sample length: bundle force (N), or bundle stiffness (N/m) when
        ``quantity == "stiffness"``.
    weight : float
        Weight of the errors (measured in N, or N/m).
    quantity : str
        ``"force"`` or ``"stiffness"`` (the right derivative ``dF/dL`` of the bundle, 0 while
        slack).
    level : int or None
        With ``envelope``: match ``max_p`` (or ``min_p``) over every pattern ``p`` with ``level``
        motor units on (in any arrangement over the units) instead of one pattern.
    envelope : {"max", "min"} or None
        Which envelope of the level's curves is matched.
    """

    pattern: tuple[int, ...]
    lengths: tuple[float, ...]
    forces: tuple[float, ...]
    weight: float = 1.0
    quantity: str = "force"
    level: int | None = None
    envelope: str | None = None

    @property
    def label(self) -> str:
        """``[4, 0, 1, 3]``, or ``level 8 (max)`` for an envelope."""
        if self.level is not None:
            return f"level {self.level} ({self.envelope})"
        return str(list(self.pattern))


@dataclass(frozen=True)
class Constraints:
    """Design constraints (``None``: not imposed).

    Parameters
    ----------
    operating_max : float or None
        Largest chain length the patterns are commanded at (m).
    pullout_margin : float
        Required distance (m) from ``operating_max`` to every pull-out pattern's ultimate length.
    pullout_patterns : tuple of tuple of int or None
        Patterns that must not pull out; ``None``: every pattern named by a target.
    blocked_force_min, blocked_force_max : float or None
        Bounds on the bundle's blocked force (N): all motor units on, held at the all-off rest
        length ``sum_i l^o_i``.
    length_min, length_max : float or None
        Bounds on the all-off rest length ``sum_i l^o_i`` (m).
    motor_unit_budget : int or None
        Largest total number of motor units ``C P N``.
    """

    operating_max: float | None = None
    pullout_margin: float = 0.0
    pullout_patterns: tuple[tuple[int, ...], ...] | None = None
    blocked_force_min: float | None = None
    blocked_force_max: float | None = None
    length_min: float | None = None
    length_max: float | None = None
    motor_unit_budget: int | None = None


@dataclass(frozen=True)
class StiffnessRange:
    """The stiffness values available at an operating length (objective or requirement).

    Parameters
    ----------
    length : float
        Operating chain length (m).
    force_window : tuple of float
        Bundle force a pattern must produce there to count (N).
    pullout_margin : float
        A counted pattern must not pull out up to ``length + pullout_margin`` (m).
    min_ratio : float or None
        Required ``max K / min K`` (a requirement for ``minimize = "motor_units"``, else a bound).
    """

    length: float
    force_window: tuple[float, float]
    pullout_margin: float = 0.0
    min_ratio: float | None = None


@dataclass(frozen=True)
class Robust:
    """Manufacturing variation for a robust design.

    Parameters
    ----------
    samples : int
        Number of sampled actuators (fixed by ``seed``: a sample-average / scenario design).
    stiffness_spread : float
        Relative lobe stiffness variation, per lobe.
    rest_spread : float
        Rest length variation per unit in m (active rest length and stop shift together).
    distribution : {"uniform", "normal"}
        ``uniform``: multipliers in ``[1 - s, 1 + s]``; ``normal``: standard deviation ``s``.
    mode : {"worst", "expected"}
        Objective over the samples: the largest or the mean.  Constraints hold for every sample.
    seed : int
        Seed of the sample generator.
    """

    samples: int = 16
    stiffness_spread: float = 0.05
    rest_spread: float = 0.0
    distribution: str = "uniform"
    mode: str = "worst"
    seed: int = 1


@dataclass(frozen=True)
class DesignSpec:
    """A whole design problem.  See the module docstring for the TOML form of every field.

    Parameters
    ----------
    n_units, n_chains, n_motor_units : tuple of int
        Candidate integers, enumerated.
    stiffness : {"shared", "per_unit", "per_lobe"}
        Which lobe stiffnesses the optimizer chooses.
    stiffness_bounds : tuple of float
        Lower and upper bound of every lobe stiffness (N/m).
    rest_active, stroke : float
        Fixed active rest length and stroke (m), used unless the bounds free them.
    rest_active_bounds, stroke_bounds : tuple of float or None
        Bounds that free the active rest length or the stroke, per unit.
    holding_force : float
        Holding force of an active lobe (N).
    critical, curves : tuple
        Objective terms (:class:`CriticalTarget`, :class:`CurveTarget`).
    norm : {"max", "sum_squares"}
        How the weighted errors are combined.
    constraints : Constraints
        The constraints.
    robust : Robust or None
        Manufacturing variation, or ``None`` for a nominal design.
    stiffness_range : StiffnessRange or None
        Widest stiffness set at an operating length (solved by exact enumeration,
        :mod:`dma_opt.design.stiffness`).
    minimize : {"error", "motor_units"}
        ``motor_units``: the fewest motor units meeting ``stiffness_range.min_ratio``.
    starts : int
        NLP starting points per integer choice.
    seed : int
        Seed of the starting points.
    source : str
        Where the spec came from.
    """

    n_units: tuple[int, ...] = (4,)
    n_chains: tuple[int, ...] = (1,)
    n_motor_units: tuple[int, ...] = (6,)
    stiffness: str = "per_unit"
    stiffness_bounds: tuple[float, float] = (60.0, 200.0)
    rest_active: float = 0.019
    stroke: float = 0.004
    rest_active_bounds: tuple[float, float] | None = None
    stroke_bounds: tuple[float, float] | None = None
    holding_force: float = 0.5
    critical: tuple[CriticalTarget, ...] = ()
    curves: tuple[CurveTarget, ...] = ()
    norm: str = "max"
    constraints: Constraints = field(default_factory=Constraints)
    robust: Robust | None = None
    stiffness_range: StiffnessRange | None = None
    minimize: str = "error"
    starts: int = 8
    seed: int = 0
    source: str = "<spec>"

    def target_patterns(self) -> list[tuple[int, ...]]:
        """Every pattern named by an objective term, in order, without repeats."""
        out: list[tuple[int, ...]] = []
        for t in (*self.critical, *self.curves):
            if getattr(t, "level", None) is not None:
                continue  # a level envelope names no single pattern
            if t.pattern not in out:
                out.append(t.pattern)
        return out

    def envelopes(self) -> list[CurveTarget]:
        """The level-envelope curve targets."""
        return [cv for cv in self.curves if cv.level is not None]

    def pullout_patterns(self) -> list[tuple[int, ...]]:
        """Patterns that must not pull out below ``operating_max + pullout_margin``."""
        c = self.constraints
        if c.operating_max is None:
            return []
        if c.pullout_patterns is None:
            return self.target_patterns()
        return list(c.pullout_patterns)


# --- parsing --------------------------------------------------------------------------------
_DESIGN_KEYS = {
    "n_units", "n_chains", "n_motor_units", "stiffness", "stiffness_bounds", "rest_active",
    "stroke", "rest_active_bounds", "stroke_bounds", "holding_force", "norm", "starts", "seed",
    "minimize",
}
_RANGE_KEYS = {"length", "force_window", "pullout_margin", "min_ratio"}
_CRITICAL_KEYS = {"pattern", "targets", "weight"}
_CURVE_KEYS = {"pattern", "level", "envelope", "lengths", "n_points", "force", "exponential",
               "stiffness", "weight"}
_CONSTRAINT_KEYS = {
    "operating_max", "pullout_margin", "pullout_patterns", "blocked_force_min",
    "blocked_force_max", "length_min", "length_max", "motor_unit_budget",
}
_ROBUST_KEYS = {"samples", "stiffness_spread", "rest_spread", "distribution", "mode", "seed"}


def _err(src: str, key: str, msg: str) -> ConfigError:
    return ConfigError(f"{src}: '{key}' {msg}")


def _table(data: Any, name: str, keys: set[str], src: str) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise ConfigError(f"{src}: [{name}] must be a table but is {type(data).__name__}")
    for k in data:
        if k not in keys:
            raise ConfigError(f"{src}: unknown key '{name}.{k}'; known keys: {', '.join(sorted(keys))}")
    return data


def _num(v: Any, key: str, src: str, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _err(src, key, f"must be a number but is {type(v).__name__} ({v!r})")
    x = float(v)
    if not math.isfinite(x):
        raise _err(src, key, f"must be finite but is {x!r}")
    if positive and x <= 0:
        raise _err(src, key, f"must be > 0 but is {x!r}")
    if nonneg and x < 0:
        raise _err(src, key, f"must be >= 0 but is {x!r}")
    return x


def _int(v: Any, key: str, src: str, minimum: int = 1) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise _err(src, key, f"must be an integer but is {type(v).__name__} ({v!r})")
    if v < minimum:
        raise _err(src, key, f"must be >= {minimum} but is {v}")
    return int(v)


def _ints(v: Any, key: str, src: str) -> tuple[int, ...]:
    vals = v if isinstance(v, list) else [v]
    if not vals:
        raise _err(src, key, "must list at least one candidate")
    out = tuple(_int(x, f"{key}[{i}]" if isinstance(v, list) else key, src) for i, x in enumerate(vals))
    if len(set(out)) != len(out):
        raise _err(src, key, f"lists a candidate twice: {list(out)}")
    return out


def _bounds(v: Any, key: str, src: str) -> tuple[float, float]:
    if not isinstance(v, list) or len(v) != 2:
        raise _err(src, key, f"must be [lower, upper] but is {v!r}")
    lo = _num(v[0], f"{key}[0]", src, positive=True)
    hi = _num(v[1], f"{key}[1]", src, positive=True)
    if hi < lo:
        raise _err(src, key, f"upper bound {hi} is below lower bound {lo}")
    return lo, hi


def _pattern(v: Any, key: str, src: str) -> tuple[int, ...]:
    if not isinstance(v, list) or not v:
        raise _err(src, key, f"must be a list of counts such as [4, 0, 1, 3] but is {v!r}")
    return tuple(_int(x, f"{key}[{i}]", src, minimum=0) for i, x in enumerate(v))


def _choice(v: Any, key: str, src: str, options: tuple[str, ...]) -> str:
    if v not in options:
        raise _err(src, key, f"must be one of {', '.join(repr(o) for o in options)} but is {v!r}")
    return str(v)


def _curve(row: Any, i: int, src: str) -> CurveTarget:
    name = f"curve[{i}]"
    t = _table(row, name, _CURVE_KEYS, src)
    if "lengths" not in t:
        raise ConfigError(f"{src}: [[curve]] table {i} needs 'lengths'")
    if ("pattern" in t) == ("level" in t):
        raise ConfigError(f"{src}: [[curve]] table {i} needs exactly one of 'pattern' (one pattern's "
                          "curve) or 'level' (the envelope over a level's patterns)")
    level = envelope = None
    if "level" in t:
        level = _int(t["level"], f"{name}.level", src, minimum=0)
        envelope = _choice(t.get("envelope", "max"), f"{name}.envelope", src, ("max", "min"))
        pat: tuple[int, ...] = ()
    else:
        if "envelope" in t:
            raise _err(src, f"{name}.envelope", "needs 'level' (an envelope is over a level's "
                       "patterns; a single 'pattern' has no envelope)")
        pat = _pattern(t["pattern"], f"{name}.pattern", src)
    lo, hi = _bounds(t["lengths"], f"{name}.lengths", src)
    n = _int(t.get("n_points", 9), f"{name}.n_points", src, minimum=1)
    lengths = [lo + (hi - lo) * s / max(1, n - 1) for s in range(n)] if n > 1 else [lo]
    given = [k for k in ("force", "exponential", "stiffness") if k in t]
    if len(given) != 1:
        raise ConfigError(f"{src}: [[curve]] table {i} needs exactly one of 'force', 'exponential' "
                          f"or 'stiffness' but has {given or 'none'}")
    quantity = "stiffness" if given[0] == "stiffness" else "force"
    if given[0] in ("force", "stiffness"):
        key = given[0]
        pts = t[key]
        if not isinstance(pts, list) or len(pts) < 2 or not all(isinstance(p, list) and len(p) == 2 for p in pts):
            raise _err(src, f"{name}.{key}", f"must list [length, {key}] points (at least 2) but is {pts!r}")
        xs = [_num(p[0], f"{name}.{key}[{j}][0]", src, positive=True) for j, p in enumerate(pts)]
        ys = [_num(p[1], f"{name}.{key}[{j}][1]", src, nonneg=True) for j, p in enumerate(pts)]
        if any(b <= a for a, b in itertools.pairwise(xs)):
            raise _err(src, f"{name}.{key}", f"lengths must increase but are {xs}")
        if lengths[0] < xs[0] or lengths[-1] > xs[-1]:
            raise _err(src, f"{name}.lengths", f"[{lo}, {hi}] must lie within the {key} points' "
                       f"range [{xs[0]}, {xs[-1]}]")
        import numpy as np

        forces = [float(v) for v in np.interp(lengths, xs, ys)]
    else:
        e = t["exponential"]
        if not isinstance(e, list) or len(e) != 3:
            raise _err(src, f"{name}.exponential", f"must be [amplitude, rate, onset] but is {e!r}")
        a = _num(e[0], f"{name}.exponential[0]", src, positive=True)
        b = _num(e[1], f"{name}.exponential[1]", src, positive=True)
        l0 = _num(e[2], f"{name}.exponential[2]", src, positive=True)
        forces = [a * (math.exp(b * (x - l0)) - 1.0) if x > l0 else 0.0 for x in lengths]
    w = _num(t.get("weight", 1.0), f"{name}.weight", src, positive=True)
    return CurveTarget(pat, tuple(lengths), tuple(forces), w, quantity, level, envelope)


def spec_from_dict(data: dict[str, Any], source: str = "<spec>") -> DesignSpec:
    """Build and validate a :class:`DesignSpec` from parsed TOML tables.

    Parameters
    ----------
    data : dict
        The parsed TOML document.
    source : str
        The file name, quoted in every error.

    Raises
    ------
    ConfigError
        Unknown tables or keys, wrong types, impossible values (naming key and file).
    """
    src = source
    for k in data:
        if k not in ("design", "critical", "curve", "constraints", "robust", "stiffness_range"):
            raise ConfigError(f"{src}: unknown table or key '{k}'; known tables: constraints, "
                              "critical, curve, design, robust, stiffness_range")
    d = _table(data.get("design", {}), "design", _DESIGN_KEYS, src)
    kw: dict[str, Any] = {"source": src}
    for key in ("n_units", "n_chains", "n_motor_units"):
        if key in d:
            kw[key] = _ints(d[key], f"design.{key}", src)
    if "stiffness" in d:
        kw["stiffness"] = _choice(d["stiffness"], "design.stiffness", src, ("shared", "per_unit", "per_lobe"))
    for key in ("stiffness_bounds", "rest_active_bounds", "stroke_bounds"):
        if key in d:
            kw[key] = _bounds(d[key], f"design.{key}", src)
    for key in ("rest_active", "stroke", "holding_force"):
        if key in d:
            kw[key] = _num(d[key], f"design.{key}", src, positive=True)
    if "norm" in d:
        kw["norm"] = _choice(d["norm"], "design.norm", src, ("max", "sum_squares"))
    if "starts" in d:
        kw["starts"] = _int(d["starts"], "design.starts", src)
    if "seed" in d:
        kw["seed"] = _int(d["seed"], "design.seed", src, minimum=0)

    crit_rows = data.get("critical", [])
    if not isinstance(crit_rows, list):
        raise ConfigError(f"{src}: 'critical' must be an array of tables ([[critical]])")
    crits = []
    for i, row in enumerate(crit_rows):
        name = f"critical[{i}]"
        t = _table(row, name, _CRITICAL_KEYS, src)
        for req in ("pattern", "targets"):
            if req not in t:
                raise ConfigError(f"{src}: [[critical]] table {i} needs '{req}'")
        pat = _pattern(t["pattern"], f"{name}.pattern", src)
        tg = t["targets"]
        if not isinstance(tg, list) or not tg:
            raise _err(src, f"{name}.targets", f"must list target lengths but is {tg!r}")
        targets = tuple(_num(v, f"{name}.targets[{j}]", src, positive=True) for j, v in enumerate(tg))
        if any(b < a for a, b in itertools.pairwise(targets)):
            raise _err(src, f"{name}.targets", f"must be in increasing order (they are matched to "
                       f"the sorted critical lengths) but are {list(targets)}")
        w = _num(t.get("weight", 1.0), f"{name}.weight", src, positive=True)
        crits.append(CriticalTarget(pat, targets, w))
    curve_rows = data.get("curve", [])
    if not isinstance(curve_rows, list):
        raise ConfigError(f"{src}: 'curve' must be an array of tables ([[curve]])")
    curves = [_curve(r, i, src) for i, r in enumerate(curve_rows)]
    if "minimize" in d:
        kw["minimize"] = _choice(d["minimize"], "design.minimize", src, ("error", "motor_units"))
    if "stiffness_range" in data:
        t = _table(data["stiffness_range"], "stiffness_range", _RANGE_KEYS, src)
        for req in ("length", "force_window"):
            if req not in t:
                raise ConfigError(f"{src}: [stiffness_range] needs '{req}'")
        rk: dict[str, Any] = {
            "length": _num(t["length"], "stiffness_range.length", src, positive=True),
            "force_window": _bounds(t["force_window"], "stiffness_range.force_window", src),
        }
        if "pullout_margin" in t:
            rk["pullout_margin"] = _num(t["pullout_margin"], "stiffness_range.pullout_margin", src, nonneg=True)
        if "min_ratio" in t:
            rk["min_ratio"] = _num(t["min_ratio"], "stiffness_range.min_ratio", src, positive=True)
        kw["stiffness_range"] = StiffnessRange(**rk)
        if crits or curves:
            raise ConfigError(f"{src}: [stiffness_range] is its own objective; it cannot be combined "
                              "with [[critical]] or [[curve]] tables")
        if d.get("stiffness", "shared") != "shared":
            raise ConfigError(f"{src}: [stiffness_range] needs design.stiffness = \"shared\" (identical "
                              f"units, solved exactly by enumeration) but it is {d.get('stiffness')!r}")
        if "rest_active_bounds" in d or "stroke_bounds" in d:
            raise ConfigError(f"{src}: [stiffness_range] needs fixed rest lengths and stroke "
                              "(remove design.rest_active_bounds / design.stroke_bounds)")
        if "robust" in data:
            raise ConfigError(f"{src}: [stiffness_range] does not support [robust] variation")
        kw["stiffness"] = "shared"
    elif not crits and not curves:
        raise ConfigError(f"{src}: the spec has no objective: add a [[critical]], [[curve]] or "
                          "[stiffness_range] table")
    if kw.get("minimize") == "motor_units" and ("stiffness_range" not in kw or kw["stiffness_range"].min_ratio is None):
        raise ConfigError(f"{src}: design.minimize = \"motor_units\" needs [stiffness_range] with "
                          "'min_ratio' (the requirement the fewest motor units must meet)")
    kw["critical"], kw["curves"] = tuple(crits), tuple(curves)

    c = _table(data.get("constraints", {}), "constraints", _CONSTRAINT_KEYS, src)
    ck: dict[str, Any] = {}
    for key in ("operating_max", "blocked_force_min", "blocked_force_max", "length_min", "length_max"):
        if key in c:
            ck[key] = _num(c[key], f"constraints.{key}", src, positive=True)
    if "pullout_margin" in c:
        ck["pullout_margin"] = _num(c["pullout_margin"], "constraints.pullout_margin", src, nonneg=True)
    if "pullout_patterns" in c:
        pp = c["pullout_patterns"]
        if pp == "targets":
            ck["pullout_patterns"] = None
        elif isinstance(pp, list) and pp:
            ck["pullout_patterns"] = tuple(
                _pattern(p, f"constraints.pullout_patterns[{i}]", src) for i, p in enumerate(pp))
        else:
            raise _err(src, "constraints.pullout_patterns", f"must be \"targets\" or a list of patterns but is {pp!r}")
    if "motor_unit_budget" in c:
        ck["motor_unit_budget"] = _int(c["motor_unit_budget"], "constraints.motor_unit_budget", src)
    for lo, hi in (("blocked_force_min", "blocked_force_max"), ("length_min", "length_max")):
        if lo in ck and hi in ck and ck[hi] < ck[lo]:
            raise ConfigError(f"{src}: 'constraints.{hi}' = {ck[hi]} is below 'constraints.{lo}' = {ck[lo]}")
    if ("pullout_margin" in ck or "pullout_patterns" in ck) and "operating_max" not in ck:
        raise ConfigError(f"{src}: 'constraints.pullout_margin' and 'pullout_patterns' need "
                          "'constraints.operating_max' (the largest commanded length)")
    kw["constraints"] = Constraints(**ck)

    if "robust" in data:
        r = _table(data["robust"], "robust", _ROBUST_KEYS, src)
        rk: dict[str, Any] = {}
        if "samples" in r:
            rk["samples"] = _int(r["samples"], "robust.samples", src)
        if "stiffness_spread" in r:
            rk["stiffness_spread"] = _num(r["stiffness_spread"], "robust.stiffness_spread", src, nonneg=True)
            if rk["stiffness_spread"] >= 0.5:
                raise _err(src, "robust.stiffness_spread", f"must be < 0.5 (relative) but is {rk['stiffness_spread']}")
        if "rest_spread" in r:
            rk["rest_spread"] = _num(r["rest_spread"], "robust.rest_spread", src, nonneg=True)
        if "distribution" in r:
            rk["distribution"] = _choice(r["distribution"], "robust.distribution", src, ("uniform", "normal"))
        if "mode" in r:
            rk["mode"] = _choice(r["mode"], "robust.mode", src, ("worst", "expected"))
        if "seed" in r:
            rk["seed"] = _int(r["seed"], "robust.seed", src, minimum=0)
        kw["robust"] = Robust(**rk)
    spec = DesignSpec(**kw)
    _check_consistency(spec)
    return spec


def _check_lengths(spec: DesignSpec) -> None:
    """Every length of the spec within the physical range of the chains it can design.

    A unit's rest length is at most ``l_a + stroke`` (their upper bounds when free) and each is
    at most 1 m (a configuration's limit for lobe rest lengths); a chain of ``P`` units then has
    possible lengths ``0 <= L <= 2 P (l_a + stroke)`` (:mod:`dma_opt.model.ranges`).  A length
    orders of magnitude beyond that but within it once divided by 1000 gets the mm hint.
    """
    from dma_opt.model.ranges import STRETCH, unit_hint

    src = spec.source
    unit_lengths = [("design.rest_active", spec.rest_active), ("design.stroke", spec.stroke)]
    for key in ("rest_active_bounds", "stroke_bounds"):
        b = getattr(spec, key)
        if b is not None:
            unit_lengths += [(f"design.{key}[0]", b[0]), (f"design.{key}[1]", b[1])]
    for key, v in unit_lengths:
        if v > 1.0:
            raise _err(src, key, f"= {v:g} m is not a possible lobe rest length (at most 1 m)"
                       f"{unit_hint(v, 0.0, 1.0, 'metre')}")
    la = spec.rest_active if spec.rest_active_bounds is None else spec.rest_active_bounds[1]
    st = spec.stroke if spec.stroke_bounds is None else spec.stroke_bounds[1]
    P = max(spec.n_units)
    hi = STRETCH * P * (la + st)
    lengths: list[tuple[str, float]] = []
    for i, t in enumerate(spec.critical):
        lengths += [(f"critical[{i}].targets[{j}]", v) for j, v in enumerate(t.targets)]
    for i, t in enumerate(spec.curves):
        lengths += [(f"curve[{i}].lengths", t.lengths[-1])]
    c = spec.constraints
    for key in ("operating_max", "length_min", "length_max"):
        if getattr(c, key) is not None:
            lengths.append((f"constraints.{key}", getattr(c, key)))
    lengths.append(("constraints.pullout_margin", c.pullout_margin))
    if spec.stiffness_range is not None:
        lengths += [("stiffness_range.length", spec.stiffness_range.length),
                    ("stiffness_range.pullout_margin", spec.stiffness_range.pullout_margin)]
    for key, v in lengths:
        if v > hi:
            raise _err(src, key, f"= {v:g} m is not a possible length of the chains this spec can "
                       f"design (0 to {hi:.4g} m: {STRETCH:g} x the longest rest length, {P} units "
                       f"x {la + st:.4g} m){unit_hint(v, 0.0, hi, 'metre')}")


def _check_consistency(spec: DesignSpec) -> None:
    src = spec.source
    _check_lengths(spec)
    for i, t in enumerate(spec.critical):
        if len(t.pattern) not in spec.n_units:
            raise ConfigError(f"{src}: 'critical[{i}].pattern' has {len(t.pattern)} units but "
                              f"design.n_units allows {list(spec.n_units)}")
    for i, t in enumerate(spec.curves):
        if t.level is not None:
            top = max(spec.n_units) * max(spec.n_motor_units)
            if t.level > top:
                raise ConfigError(f"{src}: 'curve[{i}].level' = {t.level} but an actuator has at most "
                                  f"{top} motor units per chain (design.n_units x design.n_motor_units)")
            if spec.stiffness != "shared":
                raise ConfigError(f"{src}: 'curve[{i}].level' (a level envelope) needs design.stiffness = "
                                  f"\"shared\" but it is {spec.stiffness!r}: with one lobe stiffness every "
                                  "pattern's force scales with it, which makes the envelope exactly solvable")
            if spec.rest_active_bounds is not None or spec.stroke_bounds is not None:
                raise ConfigError(f"{src}: 'curve[{i}].level' (a level envelope) needs fixed rest lengths "
                                  "and stroke (remove design.rest_active_bounds / design.stroke_bounds)")
            continue
        if len(t.pattern) not in spec.n_units:
            raise ConfigError(f"{src}: 'curve[{i}].pattern' has {len(t.pattern)} units but "
                              f"design.n_units allows {list(spec.n_units)}")
    for p in spec.pullout_patterns():
        if len(p) not in spec.n_units:
            raise ConfigError(f"{src}: pull-out pattern {list(p)} has {len(p)} units but "
                              f"design.n_units allows {list(spec.n_units)}")
    nmax = max(spec.n_motor_units)
    for name, pats in (("critical", [t.pattern for t in spec.critical]),
                       ("curve", [t.pattern for t in spec.curves])):  # () for an envelope
        for i, p in enumerate(pats):
            for j, m in enumerate(p):
                if m > nmax:
                    raise ConfigError(f"{src}: '{name}[{i}].pattern[{j}]' = {m} but a unit has at "
                                      f"most {nmax} motor units (design.n_motor_units)")
    for i, t in enumerate(spec.critical):
        n_partial = {sum(1 for m in t.pattern if 0 < m < n) for n in spec.n_motor_units if max(t.pattern) <= n}
        if len(t.targets) not in n_partial:
            counts = sorted(n_partial)
            has = " or ".join(str(n) for n in counts) if counts else "no"
            per = (f" (with design.n_motor_units = {list(spec.n_motor_units)})"
                   if len(counts) > 1 else "")
            raise ConfigError(
                f"{src}: 'critical[{i}].targets' lists {len(t.targets)} lengths but pattern "
                f"{list(t.pattern)} has {has} partially active units{per} (one critical "
                "length each)")
