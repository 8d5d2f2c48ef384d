r"""Simulation results: :class:`Trajectory`, :class:`Event`, :class:`ControlStep`.

A trajectory stores the exact state at every recorded instant (start, every event, every control
instant and, optionally, a uniform sample grid), the pattern the plant had there, and an energy
ledger.  Derived quantities (chain forces, unit classes, stored energies) are evaluated exactly
from the chain tables on demand.

Energy balance (exact up to rounding; see :meth:`Trajectory.energy_balance_error`)::

    E(t) - E(0) = W_switch + W_pullout + W_disturbance - W_damping

with ``E = m v^2/2 + E_spring(x) + sum_c E_chain_c(L_c; p_c)``, ``W_switch`` the energy the
solenoid switches add to the lobes (a switch at chain length ``L`` changes the stored energy by
``E(L; p_new) - E(L; p_old)`` while the mass does not move), ``W_pullout`` the same for pull-outs
(always <= 0: the released lobe energy is lost in the plunger), ``W_disturbance = int d v dt`` and
``W_damping = int c v^2 dt``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dma_opt.model.chain import Chain
from dma_opt.model.loads import Load
from dma_opt.sim.energy import chain_elastic_energy

CHAIN_NAMES = ("A", "B")


@dataclass(frozen=True)
class Event:
    """Something that happened at an instant.

    Attributes
    ----------
    t : float
        Time (s).
    kind : str
        ``"class"`` (a unit changed class: the chain crossed a breakpoint of its table),
        ``"taut"`` / ``"slack"`` (the chain crossed its slack length), ``"pullout"`` (active motor
        units were pulled out and dropped to inactive), ``"switch"`` (solenoids completed a switch:
        the effective pattern changed), ``"latch_failed"`` (a solenoid switched on against a lobe
        force above its holding force and was pulled out at once).
    chain : int
        Chain index (0 = A, 1 = B).
    x, v : float
        State at the event.
    detail : dict
        Kind-specific: ``breakpoint`` (table index) and ``length`` for class/taut/slack;
        ``motor_units`` (list of (unit, motor unit)) and ``energy`` (J, the stored energy change)
        for switch/pullout.
    """

    t: float
    kind: str
    chain: int
    x: float
    v: float
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ControlStep:
    """One call of the controller in closed loop.

    Attributes
    ----------
    t : float
        Control instant (s).
    x, v : float
        True state at the instant.
    measured_velocity : float or None
        What the controller was given as velocity.
    commanded : tuple of ndarray
        Counts per unit commanded now, one per chain.
    effective : tuple of ndarray
        Counts per unit the plant had at the instant (before the new command acts).
    info : Any
        ``controller.last_info`` after the step if the controller has one (the MPC's and the
        baseline's typed step records; a copy if mutable), else None.
    wall_time : float
        Wall-clock seconds spent in ``controller.step``.
    """

    t: float
    x: float
    v: float
    measured_velocity: float | None
    commanded: tuple[np.ndarray, ...]
    effective: tuple[np.ndarray, ...]
    info: Any
    wall_time: float


@dataclass(frozen=True, eq=False)
class Trajectory:
    """The recorded motion.  Arrays share the row axis (one row per recorded instant).

    Attributes
    ----------
    chains : tuple of Chain
        The chains (A, or A and B).
    load : Load
        The load.
    t, x, v : ndarray, shape (n,)
        Time (s), position (m), velocity (m/s).
    row_kind : ndarray of str, shape (n,)
        ``"start"``, ``"event"``, ``"control"``, ``"sample"``, ``"end"``, or ``"switch"`` (two rows
        at a pattern change: before and after).
    effective_masks : list of tuple of ndarray
        Distinct effective solenoid states, each one (P, N) boolean mask per chain.
    effective_id, commanded_id : ndarray of int, shape (n,)
        Index into ``effective_masks`` / ``commanded_masks`` for each row.
    commanded_masks : list of tuple of ndarray
        Distinct commanded solenoid states.
    work_switch, work_pullout, work_disturbance, work_damping : ndarray, shape (n,)
        Cumulative energy ledger (J) at each row.
    disturbance : ndarray, shape (n,)
        Disturbance force in effect at each row (N).
    events : list of Event
        Every event in time order.
    steps : list of ControlStep
        Every controller call (empty in open loop).
    command_times : ndarray, command_masks_seq : list
        Times at which the command changed and the commanded masks from then on.
    """

    chains: tuple[Chain, ...]
    load: Load
    t: np.ndarray
    x: np.ndarray
    v: np.ndarray
    row_kind: np.ndarray
    effective_masks: list[tuple[np.ndarray, ...]]
    effective_id: np.ndarray
    commanded_masks: list[tuple[np.ndarray, ...]]
    commanded_id: np.ndarray
    work_switch: np.ndarray
    work_pullout: np.ndarray
    work_disturbance: np.ndarray
    work_damping: np.ndarray
    disturbance: np.ndarray
    events: list[Event]
    steps: list[ControlStep]
    command_times: np.ndarray
    command_masks_seq: list[tuple[np.ndarray, ...]]

    # --- basic views ----------------------------------------------------------------------
    @property
    def n_chains(self) -> int:
        """Number of chains."""
        return len(self.chains)

    def chain_lengths(self) -> list[np.ndarray]:
        """Length of each chain at every row."""
        return [np.asarray(a, dtype=float) * np.ones_like(self.x)
                for a in self.load.form.chain_lengths(self.x)]

    def effective_counts(self, chain: int = 0) -> np.ndarray:
        """Active motor units per unit (effective), shape (n, P)."""
        per = np.array([m[chain].sum(axis=-1) for m in self.effective_masks])
        return per[self.effective_id]

    def commanded_counts(self, chain: int = 0) -> np.ndarray:
        """Commanded motor units per unit, shape (n, P)."""
        per = np.array([m[chain].sum(axis=-1) for m in self.commanded_masks])
        return per[self.commanded_id]

    def _per_pattern(self, chain: int, fn_name: str) -> np.ndarray:
        """Evaluate a table query row by row, grouped by effective pattern."""
        L = np.maximum(self.chain_lengths()[chain], 0.0)
        out: np.ndarray | None = None
        for pid in np.unique(self.effective_id):
            rows = np.flatnonzero(self.effective_id == pid)
            tab = self.chains[chain].table(self.effective_masks[pid][chain])
            if fn_name == "energy":
                val = chain_elastic_energy(tab, L[rows])[0]
            elif fn_name == "force":
                val = tab.force(L[rows])[0]
            elif fn_name == "classes":
                val = tab.unit_classes(L[rows])[0]
            else:  # pragma: no cover - internal
                raise KeyError(fn_name)
            if out is None:
                out = np.zeros((len(self.t), *val.shape[1:]), dtype=val.dtype)
            out[rows] = val
        if out is None:  # only with no rows at all; a Trajectory always has its initial sample
            raise RuntimeError(
                f"Trajectory._per_pattern({fn_name!r}): the trajectory has no samples "
                f"(len(t) = {len(self.t)}); every Trajectory must hold at least its initial state")
        return out

    def chain_force(self, chain: int = 0) -> np.ndarray:
        """Tension of each chain (N) at every row."""
        return self._per_pattern(chain, "force")

    def unit_classes(self, chain: int = 0) -> np.ndarray:
        """:class:`~dma_opt.model.UnitClass` of every unit at every row, shape (n, P)."""
        return self._per_pattern(chain, "classes")

    def chain_energy(self, chain: int = 0) -> np.ndarray:
        """Elastic energy stored in each chain's lobes (J) at every row."""
        return self._per_pattern(chain, "energy")

    def lobe_energies(self, chain: int = 0) -> np.ndarray:
        """Elastic energy of every lobe, ``F_j^2 / (2 k_j)`` (J), shape (n, P, N)."""
        L = np.maximum(self.chain_lengths()[chain], 0.0)
        ch = self.chains[chain]
        out = np.zeros((len(self.t), *ch._k.shape))
        for pid in np.unique(self.effective_id):
            rows = np.flatnonzero(self.effective_id == pid)
            tab = ch.table(self.effective_masks[pid][chain])
            lf = tab.lobe_forces(L[rows])[0]  # (n, P, N)
            out[rows] = np.where(ch._valid, lf**2 / (2.0 * np.where(ch._valid, ch._k, 1.0)), 0.0)
        return out

    def kinetic_energy(self) -> np.ndarray:
        """``m v^2 / 2`` (J)."""
        return 0.5 * self.load.form.mass * self.v**2

    def spring_energy(self) -> np.ndarray:
        """Potential energy of the load's own force ``s(x)`` (J): the return spring's
        ``k (x - x_r)^2 / 2``, a hanging mass's ``-m g x``, 0 for the antagonistic load."""
        return np.asarray(self.load.form.spring_energy(self.x), dtype=float) * np.ones_like(self.x)

    def total_energy(self) -> np.ndarray:
        """Kinetic + spring + every chain's elastic energy (J)."""
        e = self.kinetic_energy() + self.spring_energy()
        for c in range(self.n_chains):
            e = e + self.chain_energy(c)
        return e

    def energy_balance_error(self) -> np.ndarray:
        """``E(t) - E(0) - (W_switch + W_pullout + W_disturbance - W_damping)`` (J); ~ rounding."""
        e = self.total_energy()
        return e - e[0] - (self.work_switch + self.work_pullout + self.work_disturbance
                           - self.work_damping)

    def events_of(self, kind: str) -> list[Event]:
        """The events of one kind."""
        return [e for e in self.events if e.kind == kind]

    def solenoid_on_time(self, chain: int = 0) -> np.ndarray:
        """Electrical on-time (s) of every solenoid: time commanded on (coil energised), (P, N)."""
        ts = np.append(self.command_times, self.t[-1])
        total = np.zeros(self.chains[chain]._k.shape)
        for k, masks in enumerate(self.command_masks_seq):
            total += masks[chain] * max(0.0, ts[k + 1] - ts[k])
        return total

    # --- tables ---------------------------------------------------------------------------
    def to_frame(self) -> Any:
        """A pandas DataFrame with one row per recorded instant.

        Columns: ``t, x, v, kind, d`` (disturbance), per chain ``X`` in A/B: ``pattern_X``
        (effective counts as text), ``commanded_X``, ``level_X``, ``classes_X`` (unit classes as
        text), ``u<i>_X`` (effective count of unit i), ``class<i>_X``, ``force_X``,
        ``energy_chain_X``; and ``energy_kinetic, energy_spring, energy_total, work_switch,
        work_pullout, work_disturbance, work_damping``.
        """
        import pandas as pd

        cols: dict[str, Any] = {
            "t": self.t, "x": self.x, "v": self.v, "kind": self.row_kind, "d": self.disturbance,
        }
        for c in range(self.n_chains):
            nm = CHAIN_NAMES[c]
            eff = self.effective_counts(c)
            cmd = self.commanded_counts(c)
            cls = self.unit_classes(c)
            cols[f"pattern_{nm}"] = [",".join(map(str, r)) for r in eff]
            cols[f"commanded_{nm}"] = [",".join(map(str, r)) for r in cmd]
            cols[f"level_{nm}"] = eff.sum(axis=1)
            cols[f"classes_{nm}"] = [",".join(map(str, r)) for r in cls]
            for i in range(eff.shape[1]):
                cols[f"u{i}_{nm}"] = eff[:, i]
            for i in range(cls.shape[1]):
                cols[f"class{i}_{nm}"] = cls[:, i]
            cols[f"force_{nm}"] = self.chain_force(c)
            cols[f"energy_chain_{nm}"] = self.chain_energy(c)
        cols["energy_kinetic"] = self.kinetic_energy()
        cols["energy_spring"] = self.spring_energy()
        cols["energy_total"] = self.total_energy()
        cols["work_switch"] = self.work_switch
        cols["work_pullout"] = self.work_pullout
        cols["work_disturbance"] = self.work_disturbance
        cols["work_damping"] = self.work_damping
        return pd.DataFrame(cols)

    def events_frame(self) -> Any:
        """A pandas DataFrame of the events: ``t, kind, chain, x, v, detail``.

        ``detail`` is the event's details as one strict JSON object (``json.loads`` reads it).
        """
        import pandas as pd

        from dma_opt.io import dumps_json

        return pd.DataFrame(
            {
                "t": [e.t for e in self.events],
                "kind": [e.kind for e in self.events],
                "chain": [CHAIN_NAMES[e.chain] for e in self.events],
                "x": [e.x for e in self.events],
                "v": [e.v for e in self.events],
                "detail": [dumps_json(e.detail, default=str) for e in self.events],
            }
        )

    def steps_frame(self) -> Any:
        """A pandas DataFrame of the controller calls: ``t, x, v, measured_velocity,
        commanded_X, effective_X, wall_time`` and the fields of ``info`` (a typed step record or
        a dict) as ``info_<field>``."""
        import pandas as pd

        rows = []
        for s in self.steps:
            r: dict[str, Any] = {"t": s.t, "x": s.x, "v": s.v,
                                 "measured_velocity": s.measured_velocity,
                                 "wall_time": s.wall_time}
            for c in range(self.n_chains):
                r[f"commanded_{CHAIN_NAMES[c]}"] = ",".join(map(str, s.commanded[c]))
                r[f"effective_{CHAIN_NAMES[c]}"] = ",".join(map(str, s.effective[c]))
            info = s.info.to_dict() if hasattr(s.info, "to_dict") else s.info
            if isinstance(info, dict):
                for k, val in info.items():
                    r[f"info_{k}"] = val
            elif s.info is not None:
                r["info"] = s.info
            rows.append(r)
        return pd.DataFrame(rows)
