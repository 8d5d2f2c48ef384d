r"""The fast exact engine: branch and bound over pattern sequences with certified bounds.

The canonical problem (:mod:`dma_opt.control.mpc.problem`) has two states, a deterministic
prediction and the same linear dynamics in every mode: a pattern only selects the force
``F_p(x)`` at the current length.  :class:`SearchSolver` exploits that directly.

Method
------
Depth-first branch and bound over the joint pattern ``p_t`` (one pattern per chain) of each step
``t = 0..T-1``.  A node at depth ``t`` is a prefix ``p_0..p_{t-1}`` with its exact cost ``g`` and
state ``(x_t, v_t)``.  Expanding it evaluates every child pattern at once (compiled, numba):

1. *Feasibility*: ``x_{t+1}`` within bounds, no pull-out (``max(x_t, x_{t+1}) <= ult(p)``), the
   minimum dwell (a change is only allowed once the current pattern has been held
   ``min_dwell`` steps), the level cap (in the pattern set).
2. *Dominance at the current length* (only without a dwell constraint): children with the same
   force give the same next state.  ``p`` dominates ``q`` if
   ``c(p) + r_toggle * tog(p, q) <= c(q)``, ``c = r_level * level + r_toggle * tog(prev, .)``:
   by the triangle inequality of the toggle metric (sorted L1 distance), any completion after
   ``q`` costs at least as much after ``p``.  This is exact (forces are compared to 1e-12 N).
3. *Lower bound* ``lb = g + stage(p) + V_{T-t-1}(x_{t+1}, v_{t+1}, level(p))``, ``V_k`` the
   cuts of the convex relaxation of the remaining ``k`` steps
   (:mod:`dma_opt.control.mpc.bounds`): hull of (length, force, level) per chain, which prices
   force in level and toggle terms; affine cuts computed once per solver on a sample grid.
   With a minimum dwell, a child that starts (or continues) a run must be held ``h`` more
   steps: those steps are deterministic, so a second bound ``g + stage(p) + (their exact
   cost) + V_{T-t-1-h}(state after them)`` is valid too and the larger one counts; a child
   whose forced hold leaves the window or pulls out is removed at once (*hold lookahead*, only
   for children the first bound keeps).  A node whose only child is the held pattern
   evaluates that pattern's force alone.
   With ``tail_steps = K > 0`` the last ``K`` steps of a tail are also bounded by the *tail
   value tables* (:mod:`~dma_opt.control.mpc._kernels_tail`): the exact cost-to-go over the
   finitely many patterns, bounded below over cells of a state grid by interval arithmetic, so
   valid anywhere in a cell; they price what the cuts cannot, that the force comes in finitely
   many levels and that a new pattern is held for the dwell.  The larger bound counts, for the
   child and after its forced hold.
   The relaxation's position window is elastic (priced ``rho`` per metre, see
   :class:`~dma_opt.control.mpc.bounds.TailRelaxation`), so a state the window cannot hold
   gets a large bound instead of no cut.
4. Children with ``lb >= incumbent (1 - mip_gap)`` are pruned, the rest visited in increasing
   ``lb`` (the first dive is the greedy heuristic).  The first incumbent is the cheaper of the
   warm start (if feasible) and a few cheap plans (the previous pattern held, every constant
   plan after the dwell, rollouts of PD force laws through the nearest feasible pattern); so a
   solve stopped by a limit has a plan whenever one of those is feasible.  Without any
   incumbent the search prunes at the *cutoff*, an upper bound on the cost of every feasible
   plan (:func:`~dma_opt.control.mpc.bounds.plan_cost_bound`): a node whose bound reaches it
   has no feasible completion, which proves infeasibility in a few nodes where the relaxation
   sees that the window cannot be kept.  Before all of this, :meth:`SearchSolver.reachability`
   (interval bounds on the positions of every plan, :func:`~._kernels_soft.tail_bounds`)
   proves infeasibility in microseconds when even those intervals leave the window.

The result's ``bound`` is ``min(incumbent, every pruned lb, every unexplored lb)``, a proven lower
bound on the optimum, and ``gap = (objective - bound) / max(|objective|, 1e-9)``.  With a time
limit (node limit) the search stops and reports ``time_limit`` (``node_limit``) with the best
plan found and its gap; a
completed search without any feasible plan reports ``infeasible`` with the constraints that cut
every branch.

Parallel search
---------------
With ``threads > 1`` a solve first runs ``serial_nodes`` expansions in the calling thread (most
solves end there); if it has not finished, it restarts from its best plan in ``threads`` parts,
each a call of the same kernel (it releases the GIL) in its own thread.  The parts expand the
same tree in the same order: children are sorted stably by their bound and a part keeps those
below its threshold, a prefix of the same sorted list whatever its incumbent, so a child's
position names it in every part.  The subtrees below the first ``split_levels`` *free* choices
(nodes where the dwell allows a change; the forced holds in between have one child) are the units
of work, named by the child positions at those choices: the first part to descend into one claims
it (an atomic exchange on a shared table) and the others skip it.  Each part publishes its
incumbent's cost and prunes against the least of all of them, which is the cost of a plan that
exists, so every subtree is either searched by exactly one part or pruned validly.  The result is
the best plan of all parts and the least of their bounds; a time limit stops every part, a node
limit is split between them.

Soft window
-----------
With ``settings.window = "soft"`` the problem is the lexicographic one of
:mod:`dma_opt.control.mpc.problem` (least window violation ``V``, then least cost).  The solve
first runs the hard search above, unchanged: a plan it finds keeps the window (``V = 0``, the
least possible), so where the hard problem is feasible the soft solve returns exactly the hard
result.  Only when the hard search ends without a plan (infeasibility proven, or a limit) does a
second search, :func:`~._kernels_soft.search_soft`, order plans by ``(V, J)``: prefix violation
plus a reachability lower bound on the violation still to come (interval propagation of the
dynamics with force envelopes, :mod:`~dma_opt.control.mpc._kernels_soft`), and the relaxation
cuts for the completions that keep the window.  A completed second search whose best plan has
``V > 0`` reports ``window_violated`` (the hard problem is infeasible, proven, and the plan is the
least-violating one, the cheapest among those to ``mip_gap``).
"""

from __future__ import annotations

import dataclasses
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from itertools import product
from typing import Any

import numpy as np

from dma_opt import interrupt
from dma_opt.budget import check_search
from dma_opt.errors import ParameterError, PatternError
from dma_opt.model.pattern_sets import chain_patterns, toggle_matrix
from dma_opt.model.prediction import PredictionModel

from . import _kernels_tail as KT
from .bounds import CutTable, TailRelaxation, build_cut_table, chain_hull, plan_cost_bound
from .cache import cached_cut_table, cached_tail_table, cut_table_key, tail_table_key
from .problem import HELD_LONG, MPCProblem, MPCResult, MPCSettings

__all__ = ["SearchSolver", "SearchTables"]

_CUT_CACHE: dict[tuple, CutTable] = {}
# the padded force tables and the force envelopes of one model and settings: pure functions of
# the chains, the load, the period, max_level, pullout and the horizon, read (never written) by
# the kernels, so every solver of this process on the same problem data shares them (a study's
# runs build one controller each: 100 ms a run otherwise, an eighth of a 1 s closed loop)
_PAD_CACHE: dict[tuple, tuple] = {}
# the tail value tables, likewise pure functions of the problem data (model, settings, tail
# parameters, reference, disturbance bin): shared by the solvers of this process, so a study's
# runs, one controller each, build each table once per worker instead of once per run (2 s a
# run).  Each solver still counts the tables it uses itself (TAIL_MAX_TABLES), so what a solve
# does never depends on what other solvers of the process built before.  At most
# TAIL_CACHE_TABLES are kept, the least recently used dropped first (a table of the default
# actuator is about 30 MB; a sweep over many actuators must not keep them all).
_TAIL_CACHE: OrderedDict[tuple, object] = OrderedDict()
TAIL_CACHE_TABLES = 8
# tables this process has built or read from the disk cache (cut and tail tables: every miss
# of the process-wide caches above), whatever the caches kept since; tables_loaded() reads it
_LOADED = [0]


def tables_loaded() -> int:
    """Cut and tail tables this process has built or read from the disk cache so far.

    Every solver's miss of the process-wide caches counts once, also for a table those caches
    later dropped (a study's ``tables_loaded`` column is the difference over one run).
    """
    return _LOADED[0]


# (wn rad/s, zeta) of the PD force laws rolled out for the first incumbent (cheap_incumbent)
_PD_GAINS = np.array([[2 * np.pi * 3.0, 0.8], [2 * np.pi * 6.0, 0.8], [2 * np.pi * 12.0, 0.8]])
# every constant plan is tried as a first incumbent up to this many joint patterns
_MAX_CONSTANT = 2500
TAIL_STEPS = 9
"""Default ``tail_steps`` (capped at ``horizon - 1``) of :class:`SearchSolver`."""
TAIL_MAX_TABLES = 8
"""A solver builds at most this many tail tables (one per reference and disturbance bin; about
40 MB each for the default actuator); beyond it, a tail with a new reference or bin has the cuts
alone."""
TAIL_MAX_JOINT = 512
"""By default the tail tables are built only up to this many joint patterns (their build time
grows with the number of patterns: about 1-2 s for the default actuator's 210)."""


@dataclass(frozen=True)
class SearchTables:
    """Precomputed data of one solver: patterns, force tables, toggles, cuts.

    Attributes
    ----------
    patterns : list of ndarray
        Candidate patterns (counts) of each chain.
    joint : ndarray, shape (J, n_chains)
        Index of each chain's pattern in every joint pattern.
    cuts : CutTable or None
        The offline cuts (None when disabled).
    build_time_s : float
        Wall-clock time to build everything (not counted in any solve).
    """

    patterns: list[np.ndarray]
    joint: np.ndarray
    cuts: CutTable | None
    build_time_s: float


def _pad_tables(model: PredictionModel, pats: list[np.ndarray], pullout: bool):
    nc = len(model.chains)
    tabs = [ch.table(p) for ch, p in zip(model.chains, pats, strict=True)]
    nmax = max(len(p) for p in pats)
    Q = max(t.breaks_length.shape[1] for t in tabs)
    BF = np.zeros((nc, nmax, Q))
    BL = np.full((nc, nmax, Q), np.inf)
    SL = np.ones((nc, nmax, Q))
    NQ = np.zeros((nc, nmax), dtype=np.int64)
    NP = np.array([len(p) for p in pats], dtype=np.int64)
    ULT = np.full((nc, nmax), np.inf)
    LVC = np.zeros((nc, nmax), dtype=np.int64)
    TOG = np.zeros((nc, nmax, nmax), dtype=np.int64)
    for c, (tab, p) in enumerate(zip(tabs, pats, strict=True)):
        n = len(p)
        q = np.isfinite(tab.breaks_length).sum(axis=1)
        for i in range(n):
            BF[c, i, : q[i]] = tab.breaks_force[i, : q[i]]
            BL[c, i, : q[i]] = tab.breaks_length[i, : q[i]]
            SL[c, i, : q[i]] = tab.slopes[i, : q[i]]
        NQ[c, :n] = q
        if pullout:
            ULT[c, :n] = tab.ultimate_length()
        LVC[c, :n] = p.sum(axis=1)
        TOG[c, :n, :n] = toggle_matrix(model.chains[c], p)
    return BF, BL, SL, NQ, NP, ULT, LVC, TOG


class SearchSolver:
    """Exact branch and bound over pattern sequences (see the module docstring).

    Parameters
    ----------
    model : PredictionModel
        The prediction model; its chains fix the pattern sets.
    settings : MPCSettings
        The problem settings the solver is built for (horizon, weights, bounds, constraints).
    cuts : bool
        Use the offline relaxation cuts as bounds (True); False leaves only the exact prefix cost
        (a plain enumeration with pruning; for tests and comparison).
    grid : tuple of int
        Sample grid of the cuts: positions, velocities, previous levels per chain.
    dominance : bool
        Remove children dominated at the current length (exact; only without a dwell constraint).
    node_limit : int or None
        Stop after this many node expansions (reported as ``node_limit``).
    first_incumbent : bool
        Before the search, price a few cheap plans (the previous pattern held, every constant
        plan, PD-law rollouts; :func:`~._kernels.cheap_incumbent`) and start from the best
        feasible one (True), so that a solve stopped by a limit returns a plan whenever one of
        them is feasible (and the infeasibility LP is skipped); priced only without a feasible
        warm start (which already is such a plan).  False: only the warm start (for
        comparison).
    beam_width : int
        Also price a beam search of this width over the search's own bounds
        (:func:`~._kernels.beam_incumbent`) as a first incumbent when there is no feasible warm
        start (0: off, the default; on cold states it saves few nodes, see the hard-instance
        benchmark).
    hold_lookahead : bool
        Price the holds the minimum dwell forces after each child into its bound (module
        docstring, step 3; True); False for comparison.
    threads : int
        Threads the search may use (module docstring, Parallel search); 1 (the default) runs
        it in the calling thread only.
    serial_nodes : int
        With ``threads > 1``: node expansions run in one thread before the search is split
        (0: split at once).
    split_levels : int
        With ``threads > 1``: the free choices (nodes where the dwell allows a change) whose
        child positions name a unit of work; fewer when the claim table, ``n_joint **
        split_levels`` entries, would exceed 4 M.
    tail_steps : int or None
        ``K``: bound the last ``1 .. K`` steps of every tail also by the exact tail value
        tables of :mod:`~dma_opt.control.mpc._kernels_tail` (module docstring, step 3; the
        larger of the table and the cuts counts); 0: off.  None (the default):
        :data:`TAIL_STEPS` up to :data:`TAIL_MAX_JOINT` joint patterns, else off.  At most
        ``horizon - 1``.  A table is built per constant reference and disturbance bin on first
        need (inside that solve's time) unless prepared (:meth:`prepare_tail`) or built in the
        background.
    tail_grid : tuple of int
        Cells of the tail tables in position (over the window) and velocity.
    tail_v_max : float or None
        Velocity range ``[-v, v]`` of the tail tables (m/s); outside it they bound nothing.
        None: a fifth of the cut grid's velocity scale
        (:func:`~dma_opt.control.mpc.bounds.velocity_span`).
    tail_dist_step : float
        Width of the disturbance bins of the tail tables (N): a table holds for every
        disturbance of its bin ``[(n - 1/2) w, (n + 1/2) w]``.
    tail_background : bool
        A missing tail table is built in a worker thread and the solves use the cuts alone
        until it is ready (True; for a controller, whose steps must not wait a second for a
        table), instead of inside the solve that first needs it (False, the default).
    reachability : bool
        Before the search, bound the window violation of every plan by reachable intervals
        (:meth:`reachability`, microseconds) and report ``infeasible`` at once when it is
        positive (True); False: leave the proof to the search (for comparison).  The soft
        window's search always uses these intervals.

    Notes
    -----
    Building the cuts solves ``(T-1) * n_samples`` small LPs once (3 to 5 s for the default
    actuator at T = 10); tables are cached per (model, settings) inside the process and on disk
    (:mod:`dma_opt.control.mpc.cache`), so later processes read them in milliseconds.  The numba
    kernels compile once per machine (about 12 s, ``cache=True``); the first solve runs a warm-up
    call that is excluded from every reported solve time.  A tail value table (``tail_steps``) takes 0.7-1.5 s for
    the default actuator and is kept in memory only (about 30 MB each, at most
    :data:`TAIL_MAX_TABLES`).
    """

    name = "search"

    def __init__(
        self,
        model: PredictionModel,
        settings: MPCSettings,
        *,
        cuts: bool = True,
        grid: tuple[int, int, int] = (13, 21, 5),
        dominance: bool = True,
        node_limit: int | None = None,
        first_incumbent: bool = True,
        reachability: bool = True,
        beam_width: int = 0,
        hold_lookahead: bool = True,
        threads: int = 1,
        serial_nodes: int = 200,
        split_levels: int = 2,
        tail_steps: int | None = None,
        tail_grid: tuple[int, int] = (256, 112),
        tail_v_max: float | None = None,
        tail_dist_step: float = 0.05,
        tail_background: bool = False,
    ) -> None:
        if not isinstance(model, PredictionModel):
            raise ParameterError(f"model must be a PredictionModel but is {type(model).__name__}")
        if not isinstance(settings, MPCSettings):
            raise ParameterError(f"settings must be MPCSettings but is {type(settings).__name__}")
        if node_limit is not None and node_limit < 1:
            raise ParameterError(f"node_limit must be >= 1 or None but is {node_limit!r}")
        t0 = time.perf_counter()
        self.model = model
        self.settings = settings
        self.dominance = bool(dominance)
        self.node_limit = node_limit
        self.use_cuts = bool(cuts)
        self.first_incumbent = bool(first_incumbent)
        self.use_reachability = bool(reachability)
        if isinstance(beam_width, bool) or not isinstance(beam_width, (int, np.integer)) \
                or beam_width < 0:
            raise ParameterError(f"beam_width must be an integer >= 0 but is {beam_width!r}")
        self.beam_width = int(beam_width)
        self.hold_lookahead = bool(hold_lookahead)
        for name, val, lo in (("threads", threads, 1), ("serial_nodes", serial_nodes, 0),
                              ("split_levels", split_levels, 1)):
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
                raise ParameterError(f"{name} must be an integer >= {lo} but is {val!r}")
        self.threads = int(threads)
        self.serial_nodes = int(serial_nodes)
        self.split_levels = int(split_levels)
        self._pool = None  # the worker threads of a split search, started on first need
        if tail_steps is not None and (isinstance(tail_steps, bool)
                                       or not isinstance(tail_steps, (int, np.integer))
                                       or tail_steps < 0):
            raise ParameterError(
                f"tail_steps must be an integer >= 0 or None but is {tail_steps!r}")
        if len(tail_grid) != 2 or any(int(g) < 1 or int(g) > 511 for g in tail_grid):
            raise ParameterError(
                f"tail_grid must be two cell counts in 1..511 but is {tail_grid!r}")
        if tail_v_max is not None and not (np.isfinite(tail_v_max) and tail_v_max > 0.0):
            raise ParameterError(f"tail_v_max must be > 0 m/s or None but is {tail_v_max!r}")
        if not (np.isfinite(tail_dist_step) and tail_dist_step > 0.0):
            raise ParameterError(f"tail_dist_step must be > 0 N but is {tail_dist_step!r}")
        self.tail_background = bool(tail_background)
        self._tail_pending: set = set()
        self._tail_pool = None
        self.tail_grid = (int(tail_grid[0]), int(tail_grid[1]))
        self.tail_dist_step = float(tail_dist_step)
        self._tail_v_max = tail_v_max
        self._tails: dict[tuple[float, int], object] = {}
        #: Wall-clock seconds spent building or reading tail tables (all of them, this solver).
        self.tail_build_s = 0.0
        #: Where the last tail table came from: "memory" (this process), "disk" (the cache),
        #: "built" (built and stored), "built-uncached" (built, disk cache off or read-only).
        self.tail_origin = "memory"
        s = settings
        self._pats = [chain_patterns(c, s.max_level) for c in model.chains]
        check_search([len(p) for p in self._pats], s.horizon)  # before any table is built
        for c, p in enumerate(self._pats):
            if len(p) == 0:
                raise ParameterError(f"chain {c} has no pattern within max_level = {s.max_level}")
        pad_key = (repr(model.chains), repr(model.load), float(model.dt), s.max_level,
                   bool(s.pullout), int(s.horizon))
        shared = _PAD_CACHE.get(pad_key)
        if shared is None:
            shared = _pad_tables(model, self._pats, s.pullout)
        (self._BF, self._BL, self._SL, self._NQ, self._NP, self._ULT, self._LVC,
         self._TOG) = shared[:8]
        self._JI = np.array(list(product(*[range(len(p)) for p in self._pats])), dtype=np.int64)
        self._JL = self._LVC[np.arange(len(model.chains))[None, :], self._JI].sum(axis=1)
        if tail_steps is None:  # the default: on where a table builds in about a second
            tail_steps = TAIL_STEPS if len(self._JI) <= TAIL_MAX_JOINT else 0
        self.tail_steps = int(min(tail_steps, max(s.horizon - 1, 0)))
        self._index = [
            {tuple(int(v) for v in row): i for i, row in enumerate(p)} for p in self._pats
        ]
        # largest joint level and largest joint toggle count (for the cutoff)
        self._max_level = int(self._JL.max())
        self._max_tog = int(sum(int(self._TOG[c].max()) for c in range(len(model.chains))))
        # largest |spring + actuator force| over the window and every pattern (N): forces grow
        # with length, so each chain's largest force is at an end of the window
        ends = np.array([s.x_min, s.x_max])
        spring = np.abs(np.asarray(model.form.spring_force(ends), dtype=float)).max()
        fmax = 0.0
        for c, (ch, p) in enumerate(zip(model.chains, self._pats, strict=True)):
            lens = np.maximum(np.asarray(model.form.chain_lengths(ends)[c], dtype=float), 0.0)
            fmax += float(ch.table(p).force(lens).max())
        self._max_push = float(spring + fmax)
        from . import _kernels as K

        form = model.form
        self._kmodel = K.KModel(
            np.array(form.alpha, dtype=float), np.array(form.beta, dtype=float),
            np.array(form.sigma, dtype=float), float(form.mass), float(form.damping),
            float(form.force), float(form.stiffness), float(form.rest), float(model.dt),
        )
        self._ktab = K.KTables(self._BF, self._BL, self._SL, self._NQ, self._NP, self._ULT,
                               self._LVC, self._JI, self._JL, self._TOG)
        self._kcost = K.KCost(float(s.q_x), float(s.q_v), float(s.r_level), float(s.r_toggle),
                              s.cost == "quadratic", float(s.x_min), float(s.x_max),
                              bool(s.pullout), int(s.min_dwell))
        from . import _kernels_soft as KS

        if len(shared) == 8:
            shared = (*shared, KS.build_reach(model, self._pats, self._BF, self._BL, self._SL,
                                              self._NQ, s.horizon))
            _PAD_CACHE[pad_key] = shared
        self._kreach = shared[8]
        self._grid = tuple(int(v) for v in grid)
        #: Where the last cut table came from: "memory" (this process), "disk" (the cache),
        #: "built" (built and stored), "built-uncached" (built, disk cache off or read-only),
        #: "built-partial" (stopped at a build time limit: valid, weaker, not stored).
        self.cut_origin = "memory"
        self._cut_tables: dict[tuple[float, float] | None, CutTable] = {}
        # the last result per slot of what depends only on slowly changing problem data
        # (previous pattern, reference, disturbance): see _last
        self._memo: dict[str, tuple[object, Any]] = {}
        self._hulls = None  # computed on first need: a table read from the disk cache needs none
        self._root_lp: TailRelaxation | None = None
        self._root_value = -np.inf
        self._cuts_on = self.use_cuts and s.horizon > 1
        if self._cuts_on:
            self.prepare([(s.reference, s.reference)])
            any_table = next(iter(self._cut_tables.values()))
            self._xg, self._vg, self._lg = any_table.x_grid, any_table.v_grid, any_table.l_grid
            n_s = any_table.const.shape[1]
        else:
            self._xg = np.linspace(s.x_min, s.x_max, 2)
            self._vg = np.array([-1.0, 1.0])
            self._lg = np.zeros(1)
            n_s = 1
        self._n_samples = n_s
        cut_table = self._cut_tables.get((s.reference, s.reference))
        self.tables = SearchTables(
            patterns=self._pats, joint=self._JI, cuts=cut_table,
            build_time_s=time.perf_counter() - t0,
        )
        self._warm = False
        # a unit of work of a split search is named by the child positions at its first free
        # choices: at most split_levels of them, fewer if the claim table would be large
        lv = self.split_levels
        while lv > 1 and self.n_joint ** lv > 1 << 22:
            lv -= 1
        self._levels = lv

    # --- cut tables ------------------------------------------------------------------------
    def _build_table(self, interval: tuple[float, float] | None) -> CutTable:
        s = self.settings
        m = self.model
        # the cuts do not depend on the time limit or the gap: solvers that differ only in
        # those share their tables
        # (nor on the window setting: the relaxation prices a hard window's tails)
        s_key = dataclasses.replace(s, time_limit=None, mip_gap=0.0, window="hard")
        key = (repr(m.chains), repr(m.load), m.dt, s_key, self._grid, interval)
        tab = _CUT_CACHE.get(key)
        self.cut_origin = "memory"
        if tab is None:  # not in this process: the disk cache (cache.py), else build and store
            disk_key = cut_table_key(m, s, self._pats, self._grid, interval)
            tab, self.cut_origin = cached_cut_table(disk_key, lambda: build_cut_table(
                m, s, self._chain_hulls(), self._pats, self._grid, interval=interval))
            _LOADED[0] += 1
            if tab.complete:  # a table cut short by a build limit serves this solver alone
                _CUT_CACHE[key] = tab
        self._cut_tables[interval] = tab
        return tab

    def _chain_hulls(self) -> list:
        if self._hulls is None:
            s, load = self.settings, self.model.load
            self._hulls = [
                chain_hull(ch, p, load, c, s.x_min, s.x_max, s.pullout)
                for c, (ch, p) in enumerate(zip(self.model.chains, self._pats, strict=True))
            ]
        return self._hulls

    def prepare(self, intervals) -> float:
        """Build the cut tables for these reference intervals ``(lo, hi)`` ahead of time.

        The search uses, for each tail, the narrowest prepared interval holding the tail's
        references, else the reference-free table (built on first need, inside that solve's
        time, unless prepared here by passing ``None`` among the intervals).  Returns the build
        time in s.  A no-op without cuts.
        """
        if not self._cuts_on:
            return 0.0
        t0 = time.perf_counter()
        for item in intervals:
            if item is None:
                if None not in self._cut_tables:
                    self._build_table(None)
                continue
            lo, hi = item
            iv = (float(min(lo, hi)), float(max(lo, hi)))
            if iv not in self._cut_tables:
                self._build_table(iv)
        return time.perf_counter() - t0

    def _depth_tables(self, problem: MPCProblem) -> tuple[np.ndarray, np.ndarray]:
        """Per-depth cut slopes (T, S, 2+nc) and intercepts (T, S) for this problem.

        They depend only on the reference, the disturbance and the tables prepared, which stay
        the same over most control steps: the last result is kept and reused (the kernel only
        reads them).
        """
        ref = np.asarray(problem.reference, dtype=float)
        key = (ref.tobytes(), float(problem.disturbance), len(self._cut_tables))
        return self._last("depth", key, lambda: self._assemble_depth_tables(problem))

    def _assemble_depth_tables(self, problem: MPCProblem) -> tuple[np.ndarray, np.ndarray]:
        T = problem.horizon
        nc = len(self.model.chains)
        S = self._n_samples
        GR = np.zeros((T, S, 2 + nc))
        CE = np.full((T, S), -np.inf)
        if not self._cuts_on:
            return GR, CE
        ref = problem.reference
        d = problem.disturbance
        for t in range(T - 1):
            k = T - t - 1
            tail = ref[t + 1:]
            rlo, rhi = float(tail.min()), float(tail.max())
            best = None
            for iv, tab in self._cut_tables.items():
                holds = iv is not None and iv[0] <= rlo and rhi <= iv[1]
                if holds and (best is None
                              or (iv[1] - iv[0]) < (best.interval[1] - best.interval[0])):
                    best = tab
            if best is None:
                best = self._cut_tables.get(None) or self._build_table(None)
            g = best.grad[k - 1]
            GR[t] = g[:, : 2 + nc]
            CE[t] = best.const[k - 1] + g[:, 2 + nc] * rlo + g[:, 3 + nc] * rhi + g[:, 4 + nc] * d
        return GR, CE

    # --- tail tables -------------------------------------------------------------------------
    def _tail_key(self, reference: float, disturbance: float) -> tuple[float, int]:
        """(reference, disturbance bin): bin ``n`` holds ``[(n - 1/2) w, (n + 1/2) w]``."""
        return (float(reference), int(np.floor(float(disturbance) / self.tail_dist_step + 0.5)))

    def tail_table(self, reference: float, disturbance: float):
        """The tail table (:class:`~._kernels_tail.KTail`) for a constant reference and the
        disturbance bin holding ``disturbance``, built on first need.

        Parameters
        ----------
        reference : float
            The reference over the tail steps (m).
        disturbance : float
            A disturbance (N); the table holds for every disturbance of its bin, ``[(n - 1/2)
            w, (n + 1/2) w]`` with ``w = tail_dist_step``.
        """
        from . import _kernels_tail as KT

        if self.tail_steps == 0:
            return KT.disabled_tail()
        self.prepare_tail(reference, disturbance)
        return self._tails[self._tail_key(reference, disturbance)]

    def prepare_tail(self, reference: float, disturbance: float) -> float:
        """Build the tail table for a constant reference and the disturbance bin holding
        ``disturbance`` ahead of time (else it is built on first need, inside that solve's
        time).

        Returns the build time in s (0 if built already or the tables are off).

        Parameters
        ----------
        reference : float
            The reference over the tail steps (m).
        disturbance : float
            A disturbance (N): the bin that holds it is built.
        """
        if self.tail_steps == 0:
            return 0.0
        key = self._tail_key(reference, disturbance)
        if key in self._tails:
            return 0.0
        from . import _kernels_tail as KT
        from .bounds import velocity_span

        t0 = time.perf_counter()
        vmax = self._tail_v_max
        if vmax is None:
            vmax = velocity_span(self.model, self.settings) / 5.0
        w = self.tail_dist_step
        lo = (key[1] - 0.5) * w
        m = self.model
        s_key = dataclasses.replace(self.settings, time_limit=None, mip_gap=0.0)
        shared_key = (repr(m.chains), repr(m.load), float(m.dt), s_key, self.tail_steps,
                      self.tail_grid, float(vmax), w, key)
        tab = _TAIL_CACHE.get(shared_key)
        if tab is None:  # not in this process: the disk cache (cache.py), else build and store
            disk_key = tail_table_key(m, self.settings, self._pats, self.tail_steps,
                                      self.tail_grid, float(vmax), w, key)
            tab, self.tail_origin = cached_tail_table(disk_key, lambda: KT.make_tail(
                self._kmodel, self._ktab, self._kcost, key[0], lo, lo + w, self.tail_steps,
                self.tail_grid[0], self.tail_grid[1], float(vmax), 0))
            _LOADED[0] += 1
            _TAIL_CACHE[shared_key] = tab
            while len(_TAIL_CACHE) > TAIL_CACHE_TABLES:
                _TAIL_CACHE.popitem(last=False)
        else:
            self.tail_origin = "memory"
            try:
                _TAIL_CACHE.move_to_end(shared_key)
            except KeyError:  # dropped meanwhile by another thread's build: this solver has it
                pass
        self._tails[key] = tab
        dt_ = time.perf_counter() - t0
        self.tail_build_s += dt_
        return dt_

    def _tail_for(self, problem: MPCProblem):
        """The tail table of this problem (reference constant from some step to the end)."""
        from . import _kernels_tail as KT

        if self.tail_steps == 0:
            return KT.disabled_tail()
        ref = np.asarray(problem.reference, dtype=float)
        r = float(ref[-1])
        same = ref == r
        first = len(ref)
        while first > 0 and same[first - 1]:
            first -= 1
        d = float(problem.disturbance)
        key = self._tail_key(r, d)
        tab = self._tails.get(key)
        if tab is None:
            if len(self._tails) + len(self._tail_pending) >= TAIL_MAX_TABLES:
                return KT.disabled_tail()  # a reference that moves every step: no more tables
            if self.tail_background:
                self._build_in_background(r, d, key)
                return KT.disabled_tail()  # this solve: the cuts alone
            tab = self.tail_table(r, d)
        return tab._replace(from_step=int(first))

    def _build_in_background(self, reference: float, disturbance: float, key) -> None:
        """Start building a missing tail table in a worker thread (the kernel releases the GIL);
        solves use it once it is in ``self._tails``."""
        if key in self._tail_pending:
            return
        self._tail_pending.add(key)
        if self._tail_pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._tail_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dma-tail")

        def work() -> None:
            try:
                try:  # the lowest priority (Linux: per thread): the control steps come first
                    import os
                    import threading

                    os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
                except (AttributeError, OSError):
                    pass
                self.prepare_tail(reference, disturbance)
            finally:
                self._tail_pending.discard(key)

        self._tail_pool.submit(work)

    # --- helpers -----------------------------------------------------------------------------
    @property
    def n_joint(self) -> int:
        """Number of joint patterns (one pattern per chain) the search branches over."""
        return int(self._JI.shape[0])

    def _joint_index(self, patterns: tuple[np.ndarray, ...]) -> int:
        """Index of a joint pattern, or -1 if some chain's pattern is not a candidate (the
        last answer is kept: the previous pattern changes only when the controller switches)."""
        try:
            key = b"|".join(np.asarray(p).tobytes() + np.asarray(p).dtype.str.encode()
                            for p in patterns)
        except (TypeError, ValueError):
            return self._find_joint_index(patterns)
        return self._last("index", key, lambda: self._find_joint_index(patterns))

    def _find_joint_index(self, patterns: tuple[np.ndarray, ...]) -> int:
        idx = 0
        mult = 1
        ids = []
        for c, (ch, p) in enumerate(zip(self.model.chains, patterns, strict=True)):
            counts = np.asarray(ch.counts(p), dtype=np.int64)
            if ch.identical:
                counts = -np.sort(-counts)
            i = self._index[c].get(tuple(int(v) for v in counts))
            if i is None:
                return -1
            ids.append(i)
        for c in range(len(ids) - 1, -1, -1):
            idx += ids[c] * mult
            mult *= len(self._pats[c])
        return idx

    def _prev_toggles(self, prev: tuple[np.ndarray, ...]) -> np.ndarray:
        """Toggles from ``prev`` to every joint pattern (the last answer is kept: the previous
        pattern changes only when the controller switches)."""
        key = b"|".join(np.asarray(p, dtype=np.int64).tobytes() for p in prev)
        return self._last("toggles", key, lambda: self._count_prev_toggles(prev))

    def _last(self, slot: str, key: object, compute: Callable[[], Any]) -> Any:
        """``compute()``, or its last result for ``slot`` if it was computed for ``key``."""
        hit = self._memo.get(slot)
        if hit is not None and hit[0] == key:
            return hit[1]
        out = compute()
        self._memo[slot] = (key, out)
        return out

    def _count_prev_toggles(self, prev: tuple[np.ndarray, ...]) -> np.ndarray:
        out = np.zeros(self.n_joint, dtype=np.int64)
        for c, (ch, p) in enumerate(zip(self.model.chains, prev, strict=True)):
            pats = self._pats[c]
            if ch.identical:
                d = np.abs(np.sort(pats, axis=1) - np.sort(p)[None, :]).sum(axis=1)
            else:
                d = np.abs(pats - p[None, :]).sum(axis=1)
            out += d[self._JI[:, c]]
        return out

    def _state(self, problem: MPCProblem):
        """The kernel's :class:`~._kernels.KState` of one instance."""
        from . import _kernels as K

        return K.KState(
            float(problem.x0), float(problem.v0), self._prev_toggles(problem.previous),
            self._joint_index(problem.previous),
            int(min(problem.held, HELD_LONG)), float(problem.disturbance),
            np.asarray(problem.reference, dtype=float),
        )

    def prepare_root(self) -> float:
        """Build the whole-horizon relaxation used to prove infeasibility (see :meth:`solve`).

        It needs the chain hulls, which a solver whose cut tables came from the disk cache has
        not computed (about 1-2 s); :class:`~dma_opt.control.mpc.HybridMPC` calls this at
        construction so no control step pays for it.  Returns the build time in s (0 if built
        already or without cuts).
        """
        if not self._cuts_on or self._root_lp is not None:
            return 0.0
        t0 = time.perf_counter()
        self._root_lp = TailRelaxation(self.model, self.settings, self._chain_hulls(),
                                       self.settings.horizon)
        return time.perf_counter() - t0

    def root_relaxation(self, problem: MPCProblem) -> float:
        """The tail relaxation of the whole horizon at the problem's state (one LP, ~ms).

        A lower bound on the optimum (``inf`` where even the relaxation is infeasible); ``-inf``
        without cuts, or when ``x0`` lies outside the position bounds (the hulls are built
        inside them).  Built once per solver on first use (see :meth:`prepare_root`).

        Parameters
        ----------
        problem : MPCProblem
            The instance; ``theta`` is its state, previous levels, reference span and
            disturbance.
        """
        s = self.settings
        self._root_value = -np.inf
        if not self._cuts_on or not (s.x_min <= problem.x0 <= s.x_max):
            return -np.inf
        self.prepare_root()  # a no-op when prepared ahead
        ref = np.asarray(problem.reference, dtype=float)
        levels = [float(np.sum(p)) for p in problem.previous]
        theta = np.array([problem.x0, problem.v0, *levels, ref.min(), ref.max(),
                          problem.disturbance], dtype=float)
        val, _ = self._root_lp.value(theta)
        # the LP solver's tolerance: the same margin as the offline cuts
        self._root_value = float(val - (1e-8 + 1e-7 * abs(val))) if np.isfinite(val) else val
        return self._root_value

    def reachability(self, problem: MPCProblem) -> float:
        """A lower bound on the window violation of every plan of ``problem`` (m; cheap).

        The interval bound of :func:`~._kernels_soft.tail_bounds` over the first
        :data:`~._kernels_soft.REACH_STEPS` steps from ``(x0, v0)``: positive means that no plan
        keeps the position window, whatever its patterns (pull-out and the dwell only remove
        plans), which proves the hard problem infeasible before any search.

        Parameters
        ----------
        problem : MPCProblem
            The instance (state, reference, disturbance).
        """
        from . import _kernels_soft as KS

        scratch = np.zeros(KS.REACH_STEPS)
        h, _ = KS.tail_bounds(float(problem.x0), float(problem.v0), problem.horizon, 0,
                              self._kmodel, self._kreach, self._kcost,
                              float(problem.disturbance), np.asarray(problem.reference, float),
                              scratch, scratch.copy())
        return float(h)

    def cutoff(self, problem: MPCProblem) -> float:
        """Upper bound on the cost of every feasible plan of ``problem``.

        See :func:`~dma_opt.control.mpc.bounds.plan_cost_bound`; the search prunes at it while
        it has no incumbent.

        Parameters
        ----------
        problem : MPCProblem
            The instance (state, previous pattern, reference, disturbance).
        """
        s = self.settings
        form = self.model.form
        inside = s.x_min <= problem.x0 <= s.x_max
        accel = ((self._max_push + abs(float(problem.disturbance))) / float(form.mass)
                 if inside else np.inf)
        prev_max = int(self._prev_toggles(problem.previous).max())
        return plan_cost_bound(s, float(self.model.dt), float(problem.x0), float(problem.v0),
                               np.asarray(problem.reference, dtype=float), self._max_level,
                               max(self._max_tog, prev_max), accel,
                               float(form.damping) / float(form.mass))

    def _check(self, problem: MPCProblem) -> None:
        if problem.settings != self.settings:
            raise ParameterError(
                "problem.settings differ from the settings this SearchSolver was built for; "
                "build a solver per settings"
            )
        if not self.model.same_as(problem.model):
            raise ParameterError(
                "problem.model differs from the model this SearchSolver was built for "
                "(chains, load and dt must be the same)"
            )

    def warmup(self) -> None:
        """Run the kernels once (JIT compilation, first clock read) so neither is ever timed.

        :meth:`solve` calls it itself on first use, before its clock starts; calling it ahead
        (e.g. when a controller is built) keeps it out of the first control step.
        """
        self._warmup()

    def _warmup(self) -> None:
        """Run the kernels once on a tiny problem so JIT compilation is never timed."""
        if self._warm:
            return
        from . import _kernels as K

        s = self.settings
        T = s.horizon
        nc = len(self.model.chains)
        zero = np.zeros(self.n_joint, dtype=np.int64)
        state = K.KState(float(s.x_min), 0.0, zero, -1, HELD_LONG, 0.0,
                         np.full(T, float(s.reference)))
        K.evaluate_sequence(np.zeros(T, dtype=np.int64), self._kmodel, self._ktab, self._kcost,
                            state)
        cuts = K.KCuts(self._xg, self._vg, self._lg, np.zeros((T, self._n_samples, 2 + nc)),
                       np.full((T, self._n_samples), -np.inf), self.use_cuts)
        # a tiny time limit runs the clock read (objmode) once
        limits = K.KLimits(np.full(T, -1, dtype=np.int64), np.inf, float(s.mip_gap), 1e-300, 1,
                           self.dominance, time.perf_counter(), 1, np.inf,
                           self.hold_lookahead)
        K.search(self._kmodel, self._ktab, self._kcost, state, cuts, limits, K.serial_share(),
                 KT.disabled_tail())
        K.cheap_incumbent(self._kmodel, self._ktab, self._kcost, state, _PD_GAINS, 1)
        K.beam_incumbent(self._kmodel, self._ktab, self._kcost, state, cuts, 1)
        self.reachability(MPCProblem(self.model, s, float(s.x_min), 0.0,
                                     tuple(np.zeros(ch.n_units, dtype=np.int64)
                                           for ch in self.model.chains)))
        if s.window == "soft":
            from . import _kernels_soft as KS

            KS.search_soft(self._kmodel, self._ktab, self._kcost, state, cuts, limits,
                           self._kreach, np.inf)
            KS.evaluate_soft(np.zeros(T, dtype=np.int64), self._kmodel, self._ktab,
                             self._kcost, state)
        if self._hulls is not None:  # hulls at hand (tables built here): the root LP is cheap
            self.prepare_root()
        self._warm = True

    def plan_to_joint(self, plan: np.ndarray) -> np.ndarray:
        """Joint indices of a plan of shape (T, n_chains, P) (-1 for a non-candidate pattern)."""
        arr = np.asarray(plan)
        nc = len(self.model.chains)
        if arr.ndim == 2 and nc == 1:
            arr = arr[:, None, :]
        if arr.ndim != 3 or arr.shape[1] != nc:
            raise PatternError(f"plan must have shape (T, {nc}, P) but has shape {arr.shape}")
        return np.array([self._joint_index(tuple(row)) for row in arr], dtype=np.int64)

    def joint_to_plan(self, seq: np.ndarray) -> np.ndarray:
        """Plan array (T, n_chains, P) of a joint-index sequence."""
        nc = len(self.model.chains)
        P = max(p.shape[1] for p in self._pats)
        out = np.zeros((len(seq), nc, P), dtype=np.int64)
        for t, j in enumerate(seq):
            for c in range(nc):
                row = self._pats[c][self._JI[j, c]]
                out[t, c, : len(row)] = row
        return out

    def evaluate(self, problem: MPCProblem, plan: np.ndarray) -> tuple[float, np.ndarray, str]:
        """Cost, states and violation (``""`` if feasible) of a plan, by the compiled kernel."""
        from . import _kernels as K

        seq = self.plan_to_joint(plan)
        if len(seq) != problem.horizon:
            raise ParameterError(f"plan must have {problem.horizon} steps but has {len(seq)}")
        J, states, code, where = K.evaluate_sequence(seq, self._kmodel, self._ktab, self._kcost,
                                                     self._state(problem))
        msg = ["", f"position bound at step {where}", f"pull-out at step {where}",
               f"dwell at step {where}", f"pattern outside the candidate set at step {where}"][code]
        return float(J), states, msg

    # --- the solve ---------------------------------------------------------------------------
    def solve(self, problem: MPCProblem, warm_start: np.ndarray | None = None, *,
              deadline: float | None = None) -> MPCResult:
        """Solve one instance to the settings' ``mip_gap`` (or until ``time_limit``).

        Parameters
        ----------
        problem : MPCProblem
            Built with the same settings and model; state, disturbance, previous pattern, dwell
            and reference are its data.
        warm_start : ndarray, shape (T, n_chains, P), optional
            A complete plan; if feasible it is the first incumbent.
        deadline : float, optional
            A :func:`time.perf_counter` time at which the search stops with its incumbent
            whatever the settings' ``time_limit`` (the earlier of the two counts: the limit is
            ``min(time_limit, deadline - start)``); a real-time loop's end of the compute
            window.  A deadline already past stops the search at its first clock read.

        Returns
        -------
        MPCResult
            ``optimal`` (gap <= mip_gap), ``time_limit`` or ``node_limit`` (stopped by the
            settings' time limit or the solver's node limit: best plan and its gap, or an empty
            plan if none was found) or ``infeasible`` (message: the constraints that cut every branch).

        Notes
        -----
        The time limit is soft: the clock is read between node expansions (every
        ``max(1, 8192 // n_joint)`` of them), and the setup before the search (warm-start
        evaluation, per-depth cut assembly, and a cut table not prepared ahead, see
        :meth:`prepare`) is not interrupted, so a solve can overrun the limit by that much.
        Stopped before any incumbent (no feasible warm start and the first dive unfinished), it
        returns an empty plan.
        """
        self._check(problem)
        self._warmup()
        t0 = time.perf_counter()
        tl = float(self.settings.time_limit) if self.settings.time_limit is not None else 0.0
        if deadline is not None:
            left = max(float(deadline) - t0, 1e-9)  # > 0: 0 would mean "no limit"
            tl = left if tl == 0.0 else min(tl, left)
        state = self._state(problem)
        result = self._solve_hard(problem, warm_start, state, t0, tl)
        if self.settings.window == "soft" and result.plan.shape[0] == 0 \
                and result.status in ("infeasible", "time_limit", "node_limit"):
            return self._solve_soft(problem, warm_start, state, t0, result, tl)
        return result

    def _solve_hard(self, problem: MPCProblem, warm_start: np.ndarray | None, state,
                    t0: float, tl: float) -> MPCResult:
        """The search of the hard window (module docstring, Method); ``t0``: the solve's start,
        ``tl``: its time limit in s from ``t0`` (0: none)."""
        from . import _kernels as K

        s = self.settings
        T = s.horizon
        nc = len(self.model.chains)
        reach = self.reachability(problem) if self.use_reachability else 0.0
        if reach > 0.0:
            # every plan leaves the window (whatever its patterns): infeasible, proven up front
            P = max(p.shape[1] for p in self._pats)
            self.last_expansions = np.zeros(T, dtype=np.int64)
            return MPCResult(
                plan=np.zeros((0, nc, P), dtype=np.int64),
                states=np.array([[problem.x0, problem.v0]]), objective=np.inf, bound=np.inf,
                gap=np.inf, status="infeasible", solve_time_s=time.perf_counter() - t0, nodes=0,
                message=(f"infeasible: no plan keeps the position bounds [{s.x_min}, {s.x_max}] "
                         f"for {T} steps from x0 = {problem.x0:.6g}, v0 = {problem.v0:.6g}: "
                         f"whatever the patterns, the positions leave it by at least "
                         f"{reach * 1e3:.4g} mm summed over the steps (reachable intervals)"),
                solver=self.name)
        inc_seq = np.full(T, -1, dtype=np.int64)
        inc_val = np.inf
        if warm_start is not None:
            ws = self.plan_to_joint(np.asarray(warm_start))
            if len(ws) == T and np.all(ws >= 0):
                with interrupt.deferred():  # compiled: a signal is raised once it returns
                    J, _, code, _ = K.evaluate_sequence(ws, self._kmodel, self._ktab,
                                                        self._kcost, state)
                if code == 0:
                    inc_seq, inc_val = ws, float(J)
        warm_ok = bool(np.isfinite(inc_val))
        # a cheap feasible plan first (held, constant and PD-rollout plans), so that a solve
        # stopped by its limit still has a plan whenever one of them is feasible, and so that
        # the whole-horizon relaxation below (an LP, about 2.5 ms) is needed only when none is.
        # A feasible warm start (the closed loop's shifted plan) already is such a plan.
        if self.first_incumbent and not np.isfinite(inc_val):
            with interrupt.deferred():  # compiled: a signal is raised once it returns
                c_seq, c_val = K.cheap_incumbent(self._kmodel, self._ktab, self._kcost, state,
                                                 _PD_GAINS, _MAX_CONSTANT)
            if c_val < inc_val:
                inc_seq, inc_val = c_seq, float(c_val)
        # without an incumbent, nodes are pruned above the cost of every feasible plan
        GR, CE = self._depth_tables(problem)
        cuts = K.KCuts(self._xg, self._vg, self._lg, GR, CE, self.use_cuts)
        if self.beam_width > 0 and not warm_ok and self._cuts_on:
            with interrupt.deferred():  # compiled: a signal is raised once it returns
                b_seq, b_val = K.beam_incumbent(self._kmodel, self._ktab, self._kcost, state,
                                                cuts, self.beam_width)
            if b_val < inc_val:
                inc_seq, inc_val = b_seq, float(b_val)
        cutoff = self.cutoff(problem)
        if not np.isfinite(inc_val) and self.root_relaxation(problem) >= cutoff:
            # the exact relaxation of the whole horizon already costs more than any feasible
            # plan can: infeasible, proven without a search
            elapsed = time.perf_counter() - t0
            P = max(p.shape[1] for p in self._pats)
            self.last_expansions = np.zeros(T, dtype=np.int64)
            return MPCResult(
                plan=np.zeros((0, nc, P), dtype=np.int64),
                states=np.array([[problem.x0, problem.v0]]), objective=np.inf, bound=np.inf,
                gap=np.inf, status="infeasible", solve_time_s=elapsed, nodes=0,
                message=(f"infeasible: no plan keeps the position bounds [{s.x_min}, {s.x_max}] "
                         f"for {T} steps from x0 = {problem.x0:.6g}, v0 = {problem.v0:.6g} "
                         f"(the relaxation of the whole horizon, {self._root_value:.4g}, exceeds "
                         f"the cost of any feasible plan, {cutoff:.4g})"),
                solver=self.name)
        # keep a hair below mip_gap so round-off never reports a gap above it
        gap_eff = 0.999 * s.mip_gap
        with interrupt.deferred():  # Ctrl-C/SIGTERM: the kernel polls, stops, and this raises
            best, val, bound, nodes, status, rej, deepest = self._search(
                state, cuts, inc_seq, float(inc_val), float(gap_eff), tl, t0, cutoff,
                self._tail_for(problem))
        elapsed = time.perf_counter() - t0
        self.last_expansions = rej[:, 3].copy()
        P = max(p.shape[1] for p in self._pats)
        if np.isfinite(val):
            plan = self.joint_to_plan(best)
            with interrupt.deferred():
                _, states, _, _ = K.evaluate_sequence(best, self._kmodel, self._ktab,
                                                      self._kcost, state)
            bound = float(min(bound, val))
            gap = (val - bound) / max(abs(val), 1e-9)
            st = {K.STATUS_DONE: "optimal", K.STATUS_TIME: "time_limit"}.get(status, "node_limit")
            msg = "" if st == "optimal" else (
                f"stopped after {nodes} nodes ({'time' if status == K.STATUS_TIME else 'node'} "
                f"limit) with gap {gap:.3g}"
            )
            return MPCResult(plan=plan, states=states, objective=float(val), bound=bound,
                             gap=float(gap), status=st, solve_time_s=elapsed, nodes=int(nodes),
                             message=msg, solver=self.name)
        empty = np.zeros((0, nc, P), dtype=np.int64)
        states0 = np.array([[problem.x0, problem.v0]])
        if status == K.STATUS_DONE:
            msg = self._infeasible_message(problem, rej, deepest, state.prev_j, state.held)
            return MPCResult(plan=empty, states=states0, objective=np.inf, bound=np.inf,
                             gap=np.inf, status="infeasible", solve_time_s=elapsed,
                             nodes=int(nodes), message=msg, solver=self.name)
        which = "time" if status == K.STATUS_TIME else "node"
        return MPCResult(plan=empty, states=states0, objective=np.inf, bound=float(bound),
                         gap=np.inf, status=f"{which}_limit", solve_time_s=elapsed,
                         nodes=int(nodes),
                         message=f"no feasible plan found within the {which} limit ({nodes} nodes)",
                         solver=self.name)

    def _search(self, state, cuts, inc_seq: np.ndarray, inc_val: float, gap: float, tl: float,
                t0: float, cutoff: float, tail):
        """The branch and bound of :func:`~._kernels.search`, in ``self.threads`` threads.

        In one thread: one kernel call.  With more, the search first runs ``serial_nodes``
        expansions in this thread (most instances end there, and a split costs the threads'
        start and the top of the tree in every part); if it has not finished, it starts again
        from the best plan found, split into parts, one per thread, that share their incumbents
        and claim the subtrees below the first free choices (module docstring, Parallel search).
        Returns the kernel's tuple for the whole search.
        """
        from . import _kernels as K

        node_limit = int(self.node_limit or 0)
        check = max(1, 8192 // self.n_joint)  # read the clock every few thousand children
        args = (self._kmodel, self._ktab, self._kcost, state, cuts)

        def limits(seq: np.ndarray, val: float, nodes: int):
            return K.KLimits(seq, val, gap, tl, nodes, self.dominance, t0, check, cutoff,
                             self.hold_lookahead)

        if self.threads == 1:
            return K.search(*args, limits(inc_seq, inc_val, node_limit), K.serial_share(), tail)
        n1 = self.serial_nodes if node_limit == 0 else min(self.serial_nodes, node_limit)
        out = None
        if n1 > 0:
            out = K.search(*args, limits(inc_seq, inc_val, n1), K.serial_share(), tail)
            best, val, _bound, nodes, status, rej, deepest = out
            if status != K.STATUS_NODES or (node_limit and nodes >= node_limit):
                return out  # finished (or stopped by time, a signal, the solver's node limit)
            if np.isfinite(val):
                inc_seq, inc_val = best, float(val)
        done = 0 if out is None else int(out[3])
        P = self.threads
        width = self.n_joint
        shared = np.full(P, np.inf)
        claim = np.zeros(width ** self._levels, dtype=np.int64)
        per = 0 if node_limit == 0 else max(1, (node_limit - done) // P)
        lim = limits(inc_seq, inc_val, per)
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=P - 1, thread_name_prefix="dma-search")
        futs = [self._pool.submit(K.search, *args, lim,
                                  K.KShare(shared, claim, p, P, self._levels, width), tail)
                for p in range(1, P)]
        outs = [K.search(*args, lim, K.KShare(shared, claim, 0, P, self._levels, width), tail)]
        outs += [f.result() for f in futs]
        k = int(np.argmin([o[1] for o in outs]))
        best, val = outs[k][0], outs[k][1]
        bound = min(min(float(o[2]) for o in outs), float(val))
        nodes = done + sum(int(o[3]) for o in outs)
        codes = {int(o[4]) for o in outs}
        status = next((c for c in (K.STATUS_INTERRUPT, K.STATUS_TIME, K.STATUS_NODES)
                       if c in codes), K.STATUS_DONE)
        rej = sum(o[5] for o in outs) + (0 if out is None else out[5])
        deepest = max(int(o[6]) for o in outs)
        if out is not None:
            deepest = max(deepest, int(out[6]))
        return best, val, bound, nodes, status, rej, deepest

    def _solve_soft(self, problem: MPCProblem, warm_start: np.ndarray | None, state, t0: float,
                    hard: MPCResult, tl: float) -> MPCResult:
        """The lexicographic search of the soft window, after a hard search ``hard`` without a
        plan (module docstring, Soft window)."""
        from . import _kernels as K
        from . import _kernels_soft as KS

        s = self.settings
        T = s.horizon
        nc = len(self.model.chains)
        P = max(p.shape[1] for p in self._pats)
        inc_seq = np.full(T, -1, dtype=np.int64)
        inc_val, inc_v = np.inf, np.inf
        if warm_start is not None:
            ws = self.plan_to_joint(np.asarray(warm_start))
            if len(ws) == T and np.all(ws >= 0):
                with interrupt.deferred():
                    J, V, _, code, _ = KS.evaluate_soft(ws, self._kmodel, self._ktab,
                                                        self._kcost, state)
                if code == 0:
                    inc_seq, inc_val, inc_v = ws, float(J), float(V)
        GR, CE = self._depth_tables(problem)
        cuts = K.KCuts(self._xg, self._vg, self._lg, GR, CE, self.use_cuts)
        limits = K.KLimits(inc_seq, float(inc_val), float(0.999 * s.mip_gap), tl,
                           int(self.node_limit or 0), self.dominance, t0,
                           max(1, 8192 // self.n_joint), np.inf, False)
        with interrupt.deferred():
            best, val, vio, bound, nodes, status, _rej, deepest = KS.search_soft(
                self._kmodel, self._ktab, self._kcost, state, cuts, limits, self._kreach,
                float(inc_v))
        nodes = int(nodes) + int(hard.nodes)
        elapsed = time.perf_counter() - t0
        if np.isfinite(val):
            plan = self.joint_to_plan(best)
            with interrupt.deferred():
                _, _, states, _, _ = KS.evaluate_soft(best, self._kmodel, self._ktab,
                                                      self._kcost, state)
            bound = float(min(bound, val))
            gap = (val - bound) / max(abs(val), 1e-9)
            x = states[1:, 0]
            if status == K.STATUS_DONE:
                st = "window_violated" if vio > 0 else "optimal"
                msg = ""
                if vio > 0:
                    out = np.maximum(0.0, np.maximum(s.x_min - x, x - s.x_max))
                    msg = (f"window violated: no plan keeps the position bounds [{s.x_min}, "
                           f"{s.x_max}] for {T} steps from x0 = {problem.x0:.6g}, v0 = "
                           f"{problem.v0:.6g} (proven); the least violation is "
                           f"{vio * 1e3:.4g} mm summed over the steps (at most "
                           f"{out.max() * 1e3:.4g} mm, at step {int(np.argmax(out)) + 1}), this "
                           "plan the cheapest of those")
            else:
                which = "time" if status == K.STATUS_TIME else "node"
                st = f"{which}_limit"
                msg = (f"stopped after {nodes} nodes ({which} limit), soft window: the best plan "
                       f"found leaves the window by {vio * 1e3:.4g} mm summed over the steps "
                       "(not proven least)")
            return MPCResult(plan=plan, states=states, objective=float(val), bound=bound,
                             gap=float(gap), status=st, solve_time_s=elapsed, nodes=nodes,
                             message=msg, solver=self.name, window_violation=float(vio))
        empty = np.zeros((0, nc, P), dtype=np.int64)
        states0 = np.array([[problem.x0, problem.v0]])
        if status == K.STATUS_DONE:
            if s.min_dwell > 1 and state.prev_j < 0 and state.held < s.min_dwell:
                why = (f"dwell: the current pattern must be held {s.min_dwell - state.held} more "
                       "step(s) but it is not an allowed pattern (level cap or failed motor "
                       "units)")
            else:
                why = (f"pull-out and the minimum dwell of {s.min_dwell} steps cut every plan "
                       f"(the window is soft); the deepest prefix reaches step {max(deepest, 0)}")
            return MPCResult(plan=empty, states=states0, objective=np.inf, bound=np.inf,
                             gap=np.inf, status="infeasible", solve_time_s=elapsed, nodes=nodes,
                             message=f"infeasible: {why}", solver=self.name)
        which = "time" if status == K.STATUS_TIME else "node"
        return MPCResult(plan=empty, states=states0, objective=np.inf, bound=float(bound),
                         gap=np.inf, status=f"{which}_limit", solve_time_s=elapsed, nodes=nodes,
                         message=f"no plan found within the {which} limit ({nodes} nodes)",
                         solver=self.name)

    def _infeasible_message(self, problem: MPCProblem, rej: np.ndarray, deepest: int,
                            prev_j: int, held: int) -> str:
        s = self.settings
        if s.min_dwell > 1 and prev_j < 0 and held < s.min_dwell:
            return (f"dwell: the current pattern must be held {s.min_dwell - held} more step(s) but "
                    "it is not an allowed pattern (level cap or failed motor units)")
        t = max(deepest, 0)
        nb, npo, nd = (int(v) for v in rej[t, :3])
        ncut = int(rej[:, 4].sum())
        parts = []
        if ncut:
            parts.append(
                f"position bounds [{s.x_min}, {s.x_max}] over the rest of the horizon ({ncut} "
                "patterns whose relaxation bound exceeds the cost of any feasible plan: the "
                "window cannot be kept from there)")
        if nb:
            parts.append(f"position bounds [{s.x_min}, {s.x_max}] ({nb} patterns)")
        if npo:
            parts.append(f"pull-out ({npo} patterns)")
        if nd:
            parts.append(f"minimum dwell of {s.min_dwell} steps ({nd} patterns)")
        why = ", ".join(parts) if parts else "no candidate pattern"
        return (f"infeasible: no plan satisfies the constraints for {s.horizon} steps from "
                f"x0 = {problem.x0:.6g}, v0 = {problem.v0:.6g}; the deepest prefix reaches step "
                f"{t}, where every pattern is cut by (counted over the {int(rej[t, 3])} prefixes "
                f"explored): {why}")
