r"""Pattern schedules: which motor units are on at every step, with where the schedule came from.

A :class:`Schedule` is a table of ``K`` steps.  Step ``k`` starts at ``times[k]`` (s, relative to
the start of the run) and holds the boolean solenoid state ``masks[k]`` of shape ``(C, P, N)``:
chain ``c`` (A = 0, B = 1), unit ``i``, motor unit ``j`` on or off, held until the next step (the
last step is held for one control period, after which the executor switches everything off).
Optional predicted states ``predicted_x[k], predicted_v[k]`` (m, m/s) are the load state the
controller (or the simulator) expected at ``times[k]``.

Provenance travels with every schedule: the actuator (:func:`describe_actuator`: every unit's
lobe parameters and failed motor units, the load, the solenoid switching times) and its hash, the
controller and its settings, the control period, the tool's version, and what made it.

The content checksum (:meth:`Schedule.checksum`) is the SHA-256 of the canonical JSON document
(:meth:`Schedule.canonical_bytes`: sorted keys, no whitespace, floats by their shortest exact
``repr``) of everything in the schedule; every file format stores it, and a file whose content
does not hash to it is refused (:mod:`dma_opt.hardware.formats`).

Validation (:func:`validate_schedule`), every failure naming the step and the rule:

* ``actuator``: the schedule was made for this actuator (same hash) and has its shape;
* ``healthy``: no failed or missing motor unit is on, so counts stay within the healthy ones;
* ``times``: ``times[0] >= 0``, strictly increasing, every time on the grid
  ``times[0] + n * control_period`` (within 1 ns);
* ``switching``: a motor unit toggled at ``t`` is not toggled again before its switch completed,
  i.e. before ``t + switch_on_time`` after an on-switch, ``t + switch_off_time`` after an off;
* ``pullout``: with predicted states, each chain's length at the start and the end of step ``k``
  (``lambda_c(x_k)``, ``lambda_c(x_{k+1})``) stays within the ultimate (pull-out) length of the
  pattern of step ``k`` (the last step is checked at its start only).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from dma_opt.errors import ParameterError
from dma_opt.hardware.errors import ScheduleError
from dma_opt.model.chain import Chain
from dma_opt.model.loads import AntagonisticLoad, Load, ReturnSpringLoad
from dma_opt.model.unit import UnitParams

__all__ = [
    "CHAIN_NAMES",
    "Schedule",
    "ScheduleIssue",
    "ValidationReport",
    "actuator_from_description",
    "actuator_hash",
    "check_schedule",
    "describe_actuator",
    "pack_masks",
    "unpack_masks",
    "validate_schedule",
]

CHAIN_NAMES = ("A", "B")
FORMAT_NAME = "dma_opt-schedule"
FORMAT_VERSION = 1
_TIME_TOL = 1e-9  # s: a time this close to the control-period grid is on it


def _canonical(obj: Any) -> bytes:
    """Canonical JSON bytes: sorted keys, no whitespace, no NaN, shortest exact float repr."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False,
                      ensure_ascii=True).encode("ascii")


# --- the actuator -------------------------------------------------------------------------------
def _num(v: float) -> float | str:
    """A float for JSON: ``inf`` (no pull-out) becomes the string ``"inf"``."""
    v = float(v)
    return "inf" if v == math.inf else v


def _unnum(v: Any) -> Any:
    if isinstance(v, list):
        return tuple(_unnum(x) for x in v)
    return math.inf if v == "inf" else v


def _unit_dict(u: UnitParams) -> dict[str, Any]:
    d: dict[str, Any] = {"n_motor_units": int(u.n_motor_units)}
    for f in fields(UnitParams):
        if f.name in ("n_motor_units", "failed"):
            continue
        v = getattr(u, f.name)
        d[f.name] = [_num(x) for x in v] if isinstance(v, tuple) else _num(v)
    d["failed"] = [bool(x) for x in u.failed]
    return d


def describe_actuator(
    chains: Chain | Sequence[Chain],
    load: Load,
    switch_on_time: float,
    switch_off_time: float,
) -> dict[str, Any]:
    """The actuator as plain data: every unit's parameters, the load and the solenoid timing.

    Parameters
    ----------
    chains : Chain or sequence of Chain
        Chain A, or chains A and B (antagonistic load).
    load : ReturnSpringLoad or AntagonisticLoad
        The load.
    switch_on_time, switch_off_time : float
        Solenoid switching delays in s (>= 0).

    Returns
    -------
    dict
        ``{"chains": [[unit, ...], ...], "load": {...}, "switch_on_time", "switch_off_time"}``;
        each unit holds ``n_motor_units, stiffness, rest_active, rest_inactive, holding_force,
        failed`` (numbers or per-lobe lists).  :func:`actuator_hash` hashes it.
    """
    chs = (chains,) if isinstance(chains, Chain) else tuple(chains)
    for i, c in enumerate(chs):
        if not isinstance(c, Chain):
            raise ParameterError(f"chains[{i}] must be a Chain but is {type(c).__name__}")
    if isinstance(load, ReturnSpringLoad):
        ld: dict[str, Any] = {"type": "return_spring", "mass": float(load.mass),
                              "return_stiffness": float(load.return_stiffness),
                              "return_length": float(load.return_length),
                              "damping": float(load.damping)}
    elif isinstance(load, AntagonisticLoad):
        ld = {"type": "antagonistic", "mass": float(load.mass),
              "fixture_distance": float(load.fixture_distance), "damping": float(load.damping)}
    else:
        raise ParameterError(f"load must be a ReturnSpringLoad or AntagonisticLoad but is "
                             f"{type(load).__name__}")
    if len(chs) != load.n_chains:
        raise ParameterError(f"chains: the {type(load).__name__} needs {load.n_chains} chain(s) "
                             f"but {len(chs)} given")
    for name, v in (("switch_on_time", switch_on_time), ("switch_off_time", switch_off_time)):
        if not (math.isfinite(float(v)) and float(v) >= 0):
            raise ParameterError(f"{name} must be a finite number >= 0 (s) but is {v!r}")
    return {
        "chains": [[_unit_dict(u) for u in c.units] for c in chs],
        "load": ld,
        "switch_on_time": float(switch_on_time),
        "switch_off_time": float(switch_off_time),
    }


def actuator_hash(description: dict[str, Any]) -> str:
    """SHA-256 (hex) of the canonical JSON of an actuator description.

    Parameters
    ----------
    description : dict
        From :func:`describe_actuator`.
    """
    return hashlib.sha256(_canonical(description)).hexdigest()


def actuator_from_description(description: dict[str, Any]) -> tuple[tuple[Chain, ...], Load]:
    """Rebuild the chains and the load from :func:`describe_actuator`'s output.

    Parameters
    ----------
    description : dict
        From :func:`describe_actuator`.

    Raises
    ------
    ScheduleError
        The description is malformed (names the field).
    """
    try:
        chains = tuple(
            Chain([UnitParams(**{k: (tuple(v) if k == "failed" else _unnum(v))
                                 for k, v in u.items()}) for u in c])
            for c in description["chains"]
        )
        ld = dict(description["load"])
        kind = ld.pop("type")
        load: Load = ReturnSpringLoad(**ld) if kind == "return_spring" else AntagonisticLoad(**ld)
    except (KeyError, TypeError, ValueError) as exc:
        raise ScheduleError(f"actuator description is malformed: {exc}") from None
    return chains, load


# --- bit packing (shared with the wire protocol and the C header) -------------------------------
def pack_masks(masks: np.ndarray) -> bytes:
    """Pack one solenoid state ``(C, P, N)`` into bytes: bit ``b = (c P + i) N + j`` of the
    state is bit ``b % 8`` (least significant first) of byte ``b // 8``; ``ceil(C P N / 8)``
    bytes, unused high bits zero.

    Parameters
    ----------
    masks : array_like of bool, shape (C, P, N)
        One solenoid state.
    """
    flat = np.asarray(masks, dtype=bool).reshape(-1)
    return np.packbits(flat, bitorder="little").tobytes()


def unpack_masks(data: bytes, shape: tuple[int, int, int]) -> np.ndarray:
    """Inverse of :func:`pack_masks`.

    Parameters
    ----------
    data : bytes
        Packed state.
    shape : tuple of int
        ``(C, P, N)``.

    Raises
    ------
    ScheduleError
        Wrong number of bytes, or a set bit beyond ``C P N``.
    """
    n = int(np.prod(shape))
    nbytes = (n + 7) // 8
    if len(data) != nbytes:
        raise ScheduleError(f"packed masks must be {nbytes} bytes for shape {shape} but are "
                            f"{len(data)}")
    bits = np.unpackbits(np.frombuffer(data, dtype=np.uint8), bitorder="little")
    if bits[n:].any():
        raise ScheduleError(f"packed masks set bits beyond the {n} motor units of shape {shape}")
    return bits[:n].astype(bool).reshape(shape)


# --- the schedule ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Schedule:
    """A pattern schedule (see the module docstring).

    Parameters
    ----------
    times : ndarray, shape (K,)
        Step start times in s.
    masks : ndarray of bool, shape (K, C, P, N)
        Which motor units are on during each step.
    control_period : float
        The control period in s (> 0).
    actuator : dict
        :func:`describe_actuator` of the actuator the schedule is for.
    controller : str
        What chose the patterns (``"mpc"``, ``"baseline"``, ``"hand"``, ...).
    controller_settings : dict
        Its settings (JSON-able).
    source : str
        How the schedule was made (``"closed-loop"``, ``"plan"``, ``"table"``).
    tool_version : str
        ``dma_opt`` version that made it.
    predicted_x, predicted_v : ndarray, shape (K,), optional
        Predicted load state at each step's start (m, m/s).
    notes : dict
        Free JSON-able provenance (e.g. the command line).
    """

    times: np.ndarray
    masks: np.ndarray
    control_period: float
    actuator: dict[str, Any]
    controller: str = "hand"
    controller_settings: dict[str, Any] = field(default_factory=dict)
    source: str = "table"
    tool_version: str = ""
    predicted_x: np.ndarray | None = None
    predicted_v: np.ndarray | None = None
    notes: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = np.asarray(self.times, dtype=float)
        m = np.asarray(self.masks)
        if t.ndim != 1:
            raise ScheduleError(f"times must have shape (K,) but has shape {t.shape}")
        if m.dtype != bool:
            raise ScheduleError(f"masks must be boolean (K, C, P, N) but have dtype {m.dtype}")
        if m.ndim != 4 or m.shape[0] != t.shape[0]:
            raise ScheduleError(f"masks must have shape ({t.shape[0]}, C, P, N) but have shape "
                                f"{m.shape}")
        if t.shape[0] == 0:
            raise ScheduleError("a schedule needs at least one step but has none")
        if not np.all(np.isfinite(t)):
            k = int(np.flatnonzero(~np.isfinite(t))[0])
            raise ScheduleError(f"step {k}: rule 'times': time is {t[k]!r}, not finite")
        cp = float(self.control_period)
        if not (math.isfinite(cp) and cp > 0):
            raise ScheduleError(f"control_period must be > 0 (s) but is {self.control_period!r}")
        if not self.tool_version:
            from dma_opt import __version__

            object.__setattr__(self, "tool_version", __version__)
        object.__setattr__(self, "times", t.copy())
        object.__setattr__(self, "masks", m.copy())
        object.__setattr__(self, "control_period", cp)
        for name in ("predicted_x", "predicted_v"):
            v = getattr(self, name)
            if v is not None:
                a = np.asarray(v, dtype=float)
                if a.shape != t.shape:
                    raise ScheduleError(f"{name} must have shape {t.shape} but has {a.shape}")
                if not np.all(np.isfinite(a)):
                    raise ScheduleError(f"{name} must be finite")
                object.__setattr__(self, name, a.copy())
        if (self.predicted_x is None) != (self.predicted_v is None):
            raise ScheduleError("predicted_x and predicted_v come together or not at all")
        shape = self.shape
        want = (len(self.actuator.get("chains", [])),
                max((len(c) for c in self.actuator.get("chains", [])), default=0),
                max((u["n_motor_units"] for c in self.actuator.get("chains", []) for u in c),
                    default=0))
        if shape != want:
            raise ScheduleError(f"rule 'actuator': masks have shape (C, P, N) = {shape} but the "
                                f"actuator described has {want}")
        for name in ("actuator", "controller_settings", "notes"):
            try:
                _canonical(getattr(self, name))
            except (TypeError, ValueError) as exc:
                raise ScheduleError(f"{name} must be plain JSON data (finite numbers, strings, "
                                    f"lists, dicts; see dma_opt.hardware.build.jsonable) but: "
                                    f"{exc}") from None

    # --- views ------------------------------------------------------------------------------
    @property
    def n_steps(self) -> int:
        """Number of steps ``K``."""
        return int(self.times.shape[0])

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(C, P, N)``: chains, units per chain, motor units per unit (the widest)."""
        return tuple(int(s) for s in self.masks.shape[1:])  # type: ignore[return-value]

    @property
    def actuator_hash(self) -> str:
        """:func:`actuator_hash` of the actuator."""
        return actuator_hash(self.actuator)

    @property
    def has_predicted(self) -> bool:
        """True when predicted states are present."""
        return self.predicted_x is not None

    def counts(self) -> np.ndarray:
        """Motor units on per unit, shape (K, C, P)."""
        return self.masks.sum(axis=-1)

    def toggles(self) -> np.ndarray:
        """Solenoid toggles into each step (from all-off before step 0), shape (K,)."""
        prev = np.concatenate([np.zeros_like(self.masks[:1]), self.masks[:-1]])
        return (self.masks != prev).reshape(self.n_steps, -1).sum(axis=1)

    def chains_and_load(self) -> tuple[tuple[Chain, ...], Load]:
        """The actuator rebuilt as chains and load (:func:`actuator_from_description`)."""
        return actuator_from_description(self.actuator)

    # --- canonical content and checksum ---------------------------------------------------
    def meta(self) -> dict[str, Any]:
        """Everything but the per-step table, as JSON-able data."""
        return {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "control_period": self.control_period,
            "shape": list(self.shape),
            "n_steps": self.n_steps,
            "actuator": self.actuator,
            "actuator_hash": self.actuator_hash,
            "controller": self.controller,
            "controller_settings": self.controller_settings,
            "source": self.source,
            "tool_version": self.tool_version,
            "has_predicted": self.has_predicted,
            "notes": self.notes,
        }

    def mask_strings(self, k: int) -> list[list[str]]:
        """Step ``k``'s masks as one ``"0"/"1"`` string per unit (motor unit 0 first), per chain.

        Parameters
        ----------
        k : int
            Step index.
        """
        return [["".join("1" if b else "0" for b in unit) for unit in chain]
                for chain in self.masks[k]]

    def to_document(self) -> dict[str, Any]:
        """The whole schedule as one JSON-able document (without the checksum)."""
        steps = []
        for k in range(self.n_steps):
            s: dict[str, Any] = {"t": float(self.times[k]), "masks": self.mask_strings(k)}
            if self.has_predicted:
                s["x"] = float(self.predicted_x[k])  # type: ignore[index]
                s["v"] = float(self.predicted_v[k])  # type: ignore[index]
            steps.append(s)
        return {**self.meta(), "steps": steps}

    def canonical_bytes(self) -> bytes:
        """Canonical JSON of :meth:`to_document` (what :meth:`checksum` hashes)."""
        return _canonical(self.to_document())

    def checksum(self) -> str:
        """``"sha256:<hex>"`` of :meth:`canonical_bytes`."""
        return "sha256:" + hashlib.sha256(self.canonical_bytes()).hexdigest()

    @classmethod
    def from_document(cls, doc: dict[str, Any], source: str = "<document>") -> Schedule:
        """Rebuild a schedule from :meth:`to_document` (the checksum is checked by the caller).

        Parameters
        ----------
        doc : dict
            The document (JSON data).
        source : str
            What to call it in error messages.

        Raises
        ------
        ScheduleFileError
            A field is missing or malformed (names it and ``source``).
        """
        from dma_opt.hardware.errors import ScheduleFileError

        try:
            if doc.get("format") != FORMAT_NAME:
                raise ScheduleFileError(f"{source}: not a {FORMAT_NAME} document (format = "
                                        f"{doc.get('format')!r})")
            if doc.get("format_version") != FORMAT_VERSION:
                raise ScheduleFileError(f"{source}: format_version {doc.get('format_version')!r}"
                                        f" is not supported (this tool reads {FORMAT_VERSION})")
            shape = tuple(int(s) for s in doc["shape"])
            steps = doc["steps"]
            masks = np.zeros((len(steps), *shape), dtype=bool)
            times = np.zeros(len(steps))
            has_pred = bool(doc["has_predicted"])
            px = np.zeros(len(steps)) if has_pred else None
            pv = np.zeros(len(steps)) if has_pred else None
            for k, s in enumerate(steps):
                times[k] = float(s["t"])
                masks[k] = parse_mask_strings(s["masks"], shape, f"{source}: step {k}")
                if has_pred:
                    px[k] = float(s["x"])  # type: ignore[index]
                    pv[k] = float(s["v"])  # type: ignore[index]
            sched = cls(times=times, masks=masks, control_period=float(doc["control_period"]),
                        actuator=doc["actuator"], controller=str(doc["controller"]),
                        controller_settings=dict(doc["controller_settings"]),
                        source=str(doc["source"]), tool_version=str(doc["tool_version"]),
                        predicted_x=px, predicted_v=pv, notes=dict(doc["notes"]))
        except ScheduleFileError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise ScheduleFileError(f"{source}: malformed schedule: {type(exc).__name__}: "
                                    f"{exc}") from None
        if int(doc.get("n_steps", -1)) != sched.n_steps:
            raise ScheduleFileError(f"{source}: n_steps = {doc.get('n_steps')!r} but "
                                    f"{sched.n_steps} steps are present")
        if doc.get("actuator_hash") != sched.actuator_hash:
            raise ScheduleFileError(f"{source}: actuator_hash {doc.get('actuator_hash')!r} does "
                                    f"not match the actuator described ({sched.actuator_hash})")
        return sched

    def equals(self, other: Schedule) -> bool:
        """Exact equality of content (what a round trip must preserve).

        Parameters
        ----------
        other : Schedule
            The schedule to compare with.
        """
        return self.canonical_bytes() == other.canonical_bytes()


def parse_mask_strings(rows: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    """Parse ``[["101000", ...], ...]`` (one string per unit, per chain) into a (C, P, N) mask.

    Parameters
    ----------
    rows : list of list of str
        One string per unit, per chain.
    shape : tuple of int
        ``(C, P, N)``.
    where : str
        Where the rows came from, for messages.
    """
    from dma_opt.hardware.errors import ScheduleFileError

    C, P, N = shape
    if not isinstance(rows, list) or len(rows) != C:
        raise ScheduleFileError(f"{where}: masks must list {C} chain(s) but are {rows!r}")
    out = np.zeros(shape, dtype=bool)
    for c, chain in enumerate(rows):
        if not isinstance(chain, list) or len(chain) != P:
            raise ScheduleFileError(f"{where}: chain {c} must list {P} unit masks but is "
                                    f"{chain!r}")
        for i, s in enumerate(chain):
            if not isinstance(s, str) or len(s) != N or set(s) - {"0", "1"}:
                raise ScheduleFileError(f"{where}: chain {c} unit {i} mask must be {N} characters"
                                        f" '0'/'1' but is {s!r}")
            out[c, i] = [ch == "1" for ch in s]
    return out


# --- validation ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class ScheduleIssue:
    """One broken rule.

    Attributes
    ----------
    step : int or None
        The step (None: the whole schedule).
    rule : str
        ``"actuator"``, ``"healthy"``, ``"times"``, ``"switching"`` or ``"pullout"``.
    message : str
        What is wrong, with the numbers.
    """

    step: int | None
    rule: str
    message: str

    def __str__(self) -> str:
        where = "schedule" if self.step is None else f"step {self.step}"
        return f"{where}: rule '{self.rule}': {self.message}"


@dataclass(frozen=True)
class ValidationReport:
    """The result of :func:`validate_schedule`.

    Attributes
    ----------
    issues : tuple of ScheduleIssue
        Every broken rule, in step order per rule (at most ``max_issues`` per rule).
    checked : tuple of str
        The rules checked (``pullout`` only with predicted states).
    """

    issues: tuple[ScheduleIssue, ...]
    checked: tuple[str, ...]

    @property
    def ok(self) -> bool:
        """True when no rule is broken."""
        return not self.issues

    def raise_if_failed(self) -> None:
        """Raise :class:`ScheduleError` with the first issue (and how many more) if any."""
        if self.issues:
            more = f" (and {len(self.issues) - 1} more)" if len(self.issues) > 1 else ""
            raise ScheduleError(f"{self.issues[0]}{more}")


def validate_schedule(
    schedule: Schedule,
    chains: Chain | Sequence[Chain] | None = None,
    load: Load | None = None,
    *,
    switch_on_time: float | None = None,
    switch_off_time: float | None = None,
    max_issues: int = 20,
) -> ValidationReport:
    """Check a schedule against the rules of the module docstring before anything runs.

    Parameters
    ----------
    schedule : Schedule
        The schedule.
    chains, load : optional
        The actuator it is to run on; default: the one it describes.  When given, rule
        ``actuator`` requires the hashes of both descriptions to match.
    switch_on_time, switch_off_time : float, optional
        Solenoid switching delays in s; default: the schedule's actuator's.
    max_issues : int
        Stop reporting a rule after this many failures.

    Returns
    -------
    ValidationReport
    """
    issues: list[ScheduleIssue] = []
    act = schedule.actuator
    ton = float(act["switch_on_time"] if switch_on_time is None else switch_on_time)
    toff = float(act["switch_off_time"] if switch_off_time is None else switch_off_time)
    if chains is not None:
        if load is None:
            raise ParameterError("validate_schedule: load is required with chains")
        want = describe_actuator(chains, load, ton, toff)
        if actuator_hash(want) != schedule.actuator_hash:
            diff = _first_difference(schedule.actuator, want)
            issues.append(ScheduleIssue(None, "actuator", (
                f"the schedule is for actuator {schedule.actuator_hash[:12]} but this one is "
                f"{actuator_hash(want)[:12]} (first difference: {diff})")))
            return ValidationReport(tuple(issues), ("actuator",))
    chs, ld = actuator_from_description(act)
    C, P, N = schedule.shape
    valid = np.zeros((C, P, N), dtype=bool)
    failed = np.zeros((C, P, N), dtype=bool)
    for c, ch in enumerate(chs):
        for i, u in enumerate(ch.units):
            valid[c, i, : u.n_motor_units] = True
            failed[c, i, : u.n_motor_units] = u.failed_mask
    masks = schedule.masks
    # healthy
    bad = masks & ~(valid & ~failed)
    for k, c, i, j in np.argwhere(bad)[:max_issues]:
        why = "has failed" if failed[c, i, j] else \
            f"does not exist (unit has {chs[c].units[i].n_motor_units} motor units)"
        issues.append(ScheduleIssue(int(k), "healthy", (
            f"chain {CHAIN_NAMES[c]} unit {i} motor unit {j} is on but {why}; unit {i} has "
            f"{int(chs[c].n_healthy[i])} healthy motor units")))
    # times
    t = schedule.times
    cp = schedule.control_period
    n = 0
    if t[0] < 0:
        issues.append(ScheduleIssue(0, "times", f"t = {t[0]!r} s but times must be >= 0"))
        n += 1
    for k in range(1, len(t)):
        if n >= max_issues:
            break
        if not t[k] > t[k - 1]:
            issues.append(ScheduleIssue(k, "times", (
                f"t = {t[k]!r} s does not increase on step {k - 1} (t = {t[k - 1]!r} s)")))
            n += 1
    grid = (t - t[0]) / cp
    off = np.abs(grid - np.round(grid)) * cp
    for k in np.flatnonzero(off > _TIME_TOL)[: max(0, max_issues - n)]:
        issues.append(ScheduleIssue(int(k), "times", (
            f"t = {t[k]!r} s is not on the control-period grid {t[0]!r} + n * {cp!r} s "
            f"(off by {off[k]:.3g} s)")))
    # switching: per motor unit, time since its previous toggle >= that toggle's switch time
    n = 0
    prev = np.zeros((C, P, N), dtype=bool)
    last_t = np.full((C, P, N), -np.inf)
    last_dur = np.zeros((C, P, N))
    for k in range(len(t)):
        ch = masks[k] != prev
        if ch.any():
            too_soon = ch & (t[k] - last_t < last_dur - _TIME_TOL)
            for c, i, j in np.argwhere(too_soon):
                if n >= max_issues:
                    break
                was = "on" if prev[c, i, j] else "off"
                issues.append(ScheduleIssue(k, "switching", (
                    f"chain {CHAIN_NAMES[c]} unit {i} motor unit {j} toggles at t = {t[k]:.6g} s"
                    f" but was switched {was} at t = {last_t[c, i, j]:.6g} s and needs "
                    f"{last_dur[c, i, j]:.6g} s to complete")))
                n += 1
            last_t = np.where(ch, t[k], last_t)
            last_dur = np.where(ch, np.where(masks[k], ton, toff), last_dur)
        prev = masks[k]
    checked = ["actuator", "healthy", "times", "switching"]
    # pull-out
    if schedule.has_predicted:
        checked.append("pullout")
        n = 0
        x = schedule.predicted_x
        for k in range(len(t)):
            if n >= max_issues:
                break
            xs = [x[k]] if k + 1 == len(t) else [x[k], x[k + 1]]  # type: ignore[index]
            for c, chn in enumerate(chs):
                if bad[k, c].any():
                    continue
                ult = float(chn.ultimate_length(masks[k, c, :, : chn.max_motor_units]))
                lengths = [float(ld.chain_lengths(xx)[c]) for xx in xs]
                L = max(lengths)
                if L > ult + 1e-12:
                    issues.append(ScheduleIssue(k, "pullout", (
                        f"chain {CHAIN_NAMES[c]} length {L:.6g} m exceeds the ultimate "
                        f"(pull-out) length {ult:.6g} m of its pattern "
                        f"{masks[k, c].sum(axis=-1).tolist()}")))
                    n += 1
    issues.sort(key=lambda s: (-1 if s.step is None else s.step))
    return ValidationReport(tuple(issues), tuple(checked))


def check_schedule(schedule: Schedule, chains: Chain | Sequence[Chain] | None = None,
                   load: Load | None = None, **kwargs: Any) -> Schedule:
    """:func:`validate_schedule` and raise :class:`ScheduleError` on the first issue.

    Parameters
    ----------
    schedule, chains, load, kwargs
        As in :func:`validate_schedule`.

    Returns
    -------
    Schedule
        ``schedule`` itself when it passes.
    """
    validate_schedule(schedule, chains, load, **kwargs).raise_if_failed()
    return schedule


def _first_difference(a: Any, b: Any, path: str = "actuator") -> str:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return f"{path}.{k} only in one"
            if a[k] != b[k]:
                return _first_difference(a[k], b[k], f"{path}.{k}")
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{path} has {len(a)} entries here, {len(b)} there"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            if x != y:
                return _first_difference(x, y, f"{path}[{i}]")
    return f"{path} = {a!r} in the schedule, {b!r} here"
