"""CLI design and identification: ``dma-opt design SPEC --out DIR`` and ``dma-opt fit DATA.csv``.

The edge: the spec file and the measurement CSV are read and checked here (every error names the
file, the row and the column), figures are drawn here; the optimisation and the fit live in
:mod:`dma_opt.design`.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import logging
import math
import sys
import tomllib
from pathlib import Path

import numpy as np

from dma_opt.cli import (
    CliError,
    _config_arg,
    _json_arg,
    _json_default,
    _load_config,
    emit,
    subcommand,
)
from dma_opt.errors import BudgetError, ConfigError, ParameterError, PatternError

log = logging.getLogger(__name__)


# --- design ---------------------------------------------------------------------------------
class CasadiInterruptFilter:
    """A stderr that drops CasADi's own line about an interrupted IPOPT solve.

    On Ctrl-C or SIGTERM during a solve, CasADi writes
    ``CasADi - <time> WARNING("KeyboardInterruptException") [...ipopt_nlp.cpp:95]`` to Python's
    ``sys.stderr`` (in pieces) before the command prints its own one line; this filter holds back a
    line that starts with ``CasADi -`` until its newline and drops it when it is that warning.
    Everything else, including other CasADi lines and progress output without a newline, passes
    through at once.

    Parameters
    ----------
    target : text stream
        The stream written to (the real ``sys.stderr``).
    """

    def __init__(self, target) -> None:
        self.target = target
        self._pending: str | None = None

    def write(self, s: str) -> int:
        """Pass ``s`` on, or hold it while it is part of a line that starts with ``CasADi -``.

        Parameters
        ----------
        s : str
            Text written to stderr.
        """
        if self._pending is None and not s.startswith("CasADi - "):
            return self.target.write(s)
        self._pending = (self._pending or "") + s
        if "\n" in self._pending:
            line, _, rest = self._pending.partition("\n")
            self._pending = None
            if "KeyboardInterruptException" not in line:
                self.target.write(line + "\n")
            if rest:
                self.write(rest)
        return len(s)

    def flush(self) -> None:
        """Write out a held partial line and flush the target."""
        if self._pending:
            self.target.write(self._pending)
            self._pending = None
        self.target.flush()

    def __getattr__(self, name: str):
        return getattr(self.target, name)


@contextlib.contextmanager
def quiet_casadi_interrupt():
    """Within the block, ``sys.stderr`` is a :class:`CasadiInterruptFilter` of itself."""
    filt = CasadiInterruptFilter(sys.stderr)
    try:
        with contextlib.redirect_stderr(filt):
            yield
    finally:
        filt.flush()


@subcommand
def _add_design(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("design", help="optimise an actuator to a spec; writes design.toml, report, plots")
    p.add_argument("spec", metavar="SPEC",
                   help="design spec (TOML; its format: docs/design.md, section 5 \"The spec file\")")
    p.add_argument("--out", required=True, help="output folder")
    _config_arg(p)
    p.add_argument("--starts", type=int, default=None, help="NLP starts per integer choice (default: the spec's)")
    p.add_argument("--no-certify", action="store_true", help="skip the global-optimality certificate")
    p.add_argument("--certify-time", type=float, default=60.0, metavar="S",
                   help="time budget of the certificate in s (default 60)")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    _json_arg(p)
    p.set_defaults(func=_cmd_design)


def read_spec(path: str):
    """Read and validate a design spec file.

    Parameters
    ----------
    path : str
        The TOML spec.
    """
    from dma_opt.design.spec import spec_from_dict
    from dma_opt.io import check_input_file

    p = check_input_file(path, "spec file", ConfigError)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return spec_from_dict(data, str(p))


def design_config(result, base):
    """The :class:`~dma_opt.config.Config` of a design (plant and MPC tables from ``base``).

    Parameters
    ----------
    result : DesignResult or RangeResult
        The design.
    base : Config
        The configuration whose plant and MPC tables are kept.
    """
    from dma_opt.config import Config

    units = tuple(result.design.equivalent_units())
    return Config(unit=units[0], n_units=len(units), units=units, plant=base.plant, mpc=base.mpc,
                  mpc_solver=base.mpc_solver, source="design", budget=base.budget)


def _scaled_tables(cfg, base):
    """``cfg`` with the base's [plant] and [mpc] lengths scaled to the design's chain.

    Every length of the load and of the MPC window (return length, fixture distance, reference,
    bounds) is multiplied by ``s = L_o(design) / L_o(base)``, the ratio of the chains' all-off
    rest lengths, and the return stiffness divided by it, so the load force at the scaled
    reference is the base's (the co-design study's rule).
    """
    import dataclasses

    s = cfg.chains()[0].length_scales[1] / base.chains()[0].length_scales[1]
    pl = base.plant
    plant = dataclasses.replace(pl, return_length=pl.return_length * s,
                                fixture_distance=pl.fixture_distance * s,
                                return_stiffness=pl.return_stiffness / s)
    m = base.mpc
    mpc = dataclasses.replace(m, reference=m.reference * s, x_min=m.x_min * s, x_max=m.x_max * s)
    return dataclasses.replace(cfg, plant=plant, mpc=mpc), s


def window_unreachable(cfg) -> str | None:
    """Why the MPC window of ``cfg`` is out of the actuator's reach, or None when it is not.

    For one chain the net force on the resting mass with pattern ``p``,
    ``f_p(x) = s(x) + d + sigma F_p(alpha + beta x)``, is non-increasing in ``x``, so ``p`` rests at
    one position ``x*_p`` and ``x*_p <= x`` exactly when ``f_p(x) <= 0``.  A pattern *holds* the
    load in the window when ``x_min <= x*_p <= x_max`` and ``x*_p`` is not beyond its ultimate
    (pull-out) length, ``f_p(x_ult,p) <= 0`` where the chain force is the pattern's ultimate
    force.  The window is reachable when the reference lies between the resting positions of two
    holding patterns among those of at most ``mpc.max_level`` motor units: some holding pattern
    rests at or below it and some at or above it (checked at the three lengths ``x_min``,
    ``x_ref``, ``x_max`` and each pattern's ultimate length, for every pattern at once).  A load
    on two chains, or an actuator with more candidate patterns than the budget allows (no MPC
    can run on it either), is not checked (None).

    Parameters
    ----------
    cfg : Config
        The configuration (plant, MPC window and actuator).
    """
    from dma_opt.model.pattern_sets import chain_patterns

    chains, load = cfg.chains(), cfg.load()
    if len(chains) != 1:
        return None
    form, m, d = load.form, cfg.mpc, cfg.plant.disturbance
    a, b, sg = form.alpha[0], form.beta[0], form.sigma[0]
    try:
        tab = chains[0].table(chain_patterns(chains[0], m.max_level))
    except BudgetError:
        return None

    def f(x: float) -> np.ndarray:  # net force on the mass at rest at x, every pattern
        return form.spring_force(x) + d + sg * tab.force(np.array([max(a + b * x, 0.0)]))[:, 0]

    fu = tab.ultimate_force
    with np.errstate(invalid="ignore"):
        x_ult = (tab.ultimate_length() - a) / b
        f_ult = np.where(np.isfinite(fu), form.spring_force(x_ult) + d + sg * fu, -np.inf)
    if b < 0:  # the chain's pull-out lies towards smaller x: x* >= x_ult is the condition
        f_ult = np.where(np.isfinite(fu), -f_ult, -np.inf)
    holds = (f(m.x_min) >= 0) & (f(m.x_max) <= 0) & (f_ult <= 0)
    f_ref = f(m.reference)
    below, above = holds & (f_ref <= 0), holds & (f_ref >= 0)
    if below.any() and above.any():
        return None
    ult = tab.ultimate_length()
    top = float(np.max(ult[np.isfinite(ult)])) if np.isfinite(ult).any() else math.inf
    if not holds.any():
        return (f"no pattern holds the load inside the MPC window [{m.x_min:.4g}, {m.x_max:.4g}] m "
                f"without pulling out (the longest pull-out length is {top:.4g} m)")
    side = "below" if not above.any() else "above"
    return (f"the reference {m.reference:.4g} m cannot be held: every pattern that holds the load "
            f"inside the MPC window [{m.x_min:.4g}, {m.x_max:.4g}] m without pulling out rests "
            f"{side} it (the longest pull-out length is {top:.4g} m)")


def design_toml(result, base, header: str, explicit: str | None) -> str:
    """The text of ``design.toml``, checked to load as every other command will read it.

    The plant and MPC tables are the base configuration's.  When they do not fit the designed
    actuator (a window or reference past the positions its chain can have, or out of its reach:
    :func:`window_unreachable`) and the base is the
    built-in default, their lengths are scaled to the design (:func:`_scaled_tables`) and the
    header says so; when the base is the user's ``--config``, the error says which value does
    not fit and nothing is written.

    Parameters
    ----------
    result : DesignResult or RangeResult
        The design.
    base : Config
        The configuration whose plant and MPC tables are kept.
    header : str
        Comment lines put first.
    explicit : str or None
        The ``--config`` file the base came from (None: the built-in default).
    """
    from dma_opt.config import config_from_dict

    def check(text: str) -> str | None:  # why the file does not fit (None: it does)
        try:
            return window_unreachable(config_from_dict(tomllib.loads(text), "design.toml"))
        except ConfigError as exc:
            return str(exc)

    cfg = design_config(result, base)
    text = header + cfg.to_toml()
    first = check(text)
    if first is None:
        return text
    if explicit is not None:
        raise ConfigError(
            f"the designed actuator does not fit the [plant]/[mpc] tables of --config "
            f"{explicit}: {first}; give a configuration whose tables fit it")
    scaled, sc = _scaled_tables(cfg, base)
    text = (header + f"# [plant] and [mpc] lengths: the default actuator's scaled by {sc:.4g} "
            "(the ratio of the chains' rest lengths; the default window does not fit this "
            "actuator); check them against the task\n" + scaled.to_toml())
    second = check(text)
    if second is not None:
        raise ConfigError(
            f"the designed actuator does not fit the default [plant]/[mpc] tables ({first}), "
            f"nor the same scaled by {sc:.4g} ({second}); give --config with tables that "
            "fit it")
    return text


def _cmd_design(args: argparse.Namespace) -> int:
    from dma_opt.design import optimize_design
    from dma_opt.design.certify import certify_design
    from dma_opt.design.report import design_report, design_summary
    from dma_opt.io import OutputFolder

    if args.starts is not None and args.starts < 1:
        raise CliError(f"--starts must be >= 1 but is {args.starts}")
    if not (math.isfinite(args.certify_time) and args.certify_time > 0):
        raise CliError(f"--certify-time must be > 0 (s) but is {args.certify_time:g}")
    out_folder = OutputFolder(args.out)  # checked before any work: new, empty or an earlier output
    spec = read_spec(args.spec)
    base = _load_config(args)
    if spec.stiffness_range is not None:
        return _cmd_design_range(args, spec, base, out_folder)
    with quiet_casadi_interrupt():  # Ctrl-C: only the command's own line, not CasADi's
        result = optimize_design(spec, starts=args.starts,
                                 certify_time=None if args.no_certify else args.certify_time)
        if not args.no_certify:
            result = certify_design(result, time_limit=args.certify_time)
    header = (f"# dma_opt design from {spec.source}: {result.design.arch.n_chains} chain(s) of "
              f"{result.design.arch.n_units} units x {result.design.arch.n_motor_units} motor units\n")
    if result.design.arch.n_chains > 1:
        header += (f"# equivalent single chain of the {result.design.arch.n_chains} parallel chains "
                   "driven alike (stiffness and holding force scaled by the number of chains)\n")
    return _write_design(args, spec, out_folder, design_toml(result, base, header, args.config),
                         design_report(result, args.spec), design_summary(result),
                         lambda out: _design_figures(result, out))


def _write_design(args: argparse.Namespace, spec, out_folder, text: str, report: str,
                  summary: dict, figures) -> int:
    """Write a design's folder: ``design.toml`` (``text``, already checked to load),
    ``report.md``, ``summary.json`` and, unless ``--no-plots``, the ``figures(folder)`` it
    draws; the whole folder (with ``manifest.json``) appears at once, or nothing.  Then print
    the summary."""
    from dma_opt.io import write_json_atomic, write_text_atomic

    with out_folder as out:
        toml_path = out.final(write_text_atomic(out / "design.toml", text))
        write_text_atomic(out / "report.md", report)
        summary["design_toml"] = str(toml_path)
        if not args.no_plots:
            summary["figures"] = [str(out.final(p)) for p in figures(out)]
        write_json_atomic(summary, out / "summary.json", default=_json_default)
    emit(args, summary, title=f"dma-opt design: {spec.source} -> {toml_path}")
    return 0


def _cmd_design_range(args: argparse.Namespace, spec, base, out_folder) -> int:
    from dma_opt.design.report import range_report, range_summary
    from dma_opt.design.stiffness import stiffness_range_design

    with quiet_casadi_interrupt():
        result = stiffness_range_design(spec)
    a = result.design.arch
    header = (f"# dma_opt design from {spec.source}: {a.n_chains} chain(s) of {a.n_units} units x "
              f"{a.n_motor_units} motor units (widest stiffness range at {spec.stiffness_range.length} m)\n")
    return _write_design(args, spec, out_folder, design_toml(result, base, header, args.config),
                         range_report(result, args.spec), range_summary(result),
                         lambda out: [_range_figure(result, out / "stiffness_range.png")])


def _range_figure(result, path: Path) -> Path:
    from dma_opt.plots import _plt, save_figure

    plt = _plt()
    ev, sr, C = result.evaluation, result.spec.stiffness_range, result.design.arch.n_chains
    chain = result.design.chain()
    fig, axes = plt.subplots(1, 2, figsize=(11.0, 4.2))
    ax = axes[0]
    ax.scatter(ev.force[~ev.available], ev.stiffness[~ev.available], s=10, color="0.75",
               label="not counted (force window or pull-out)")
    ax.scatter(ev.force[ev.available], ev.stiffness[ev.available], s=18, color="C0", label="counted")
    ax.axvspan(sr.force_window[0], sr.force_window[1], color="C0", alpha=0.08, label="force window")
    ax.set_yscale("log")
    ax.set_xlabel(f"bundle force at {sr.length * 1e3:.2f} mm (N)")
    ax.set_ylabel("bundle stiffness (N/m)")
    ax.set_title(f"every pattern at the operating length: ratio {ev.ratio:.4g}", fontsize=9)
    ax.set_xlim(0, max(sr.force_window[1] * 1.6, 1e-3))
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    ax = axes[1]
    idx = np.flatnonzero(ev.available)
    lo_b = idx[np.argmin(ev.stiffness[idx])]
    hi_b = idx[np.argmax(ev.stiffness[idx])]
    tab = chain.table(ev.patterns[[lo_b, hi_b]])
    L = np.linspace(sr.length - 0.006, sr.length + 0.004, 800)
    for r, name in ((0, "softest"), (1, "stiffest")):
        ax.plot(L * 1e3, C * tab.force(L)[r], label=f"{name} {list(map(int, ev.patterns[[lo_b, hi_b][r]]))}")
    ax.axvline(sr.length * 1e3, color="k", lw=0.8)
    ax.axhspan(sr.force_window[0], sr.force_window[1], color="C0", alpha=0.08)
    ax.set_xlabel("chain length (mm)")
    ax.set_ylabel("bundle force (N)")
    ax.set_title("the two extreme counted patterns", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, path)


def _design_figures(result, out: Path) -> list[Path]:
    from dma_opt.design.optimize import level_patterns
    from dma_opt.plots import _plt, save_figure

    plt = _plt()
    spec, d = result.spec, result.design
    C = d.arch.n_chains
    chain = d.chain()
    pats = spec.target_patterns() + [p for p in spec.pullout_patterns() if p not in spec.target_patterns()]
    envs = spec.envelopes()
    lo, hi = np.inf, -np.inf
    if pats:
        tab = chain.table(np.array(pats))
        lo = float(np.min(tab.slack_length)) - 0.002
        ult = tab.ultimate_length()
        hi = float(np.max(np.where(np.isfinite(ult), ult, lo + 0.03))) + 0.003
    for cv in spec.curves:
        lo = min(lo, min(cv.lengths) - 0.002)
        hi = max(hi, max(cv.lengths) + 0.001)
    L = np.linspace(max(lo, 0.0), hi, 1500)
    if pats:
        F = C * tab.force(L)
        K = C * tab.stiffness(L)
        crit = tab.critical_lengths()
    else:
        F = K = crit = ult = np.zeros((0, L.size))
    env_curves = []  # (target, force envelope, stiffness envelope, band of the level) per envelope target
    for cv in envs:
        lev = level_patterns(d.arch, cv.level, identical=True)
        ltab = chain.table(lev)
        lf, lk = C * ltab.force(L), C * ltab.stiffness(L)
        pick = np.max if cv.envelope == "max" else np.min
        env_curves.append((cv, pick(lf, axis=0), pick(lk, axis=0),
                           {"force": (lf.min(0), lf.max(0)), "stiffness": (lk.min(0), lk.max(0))}))
    paths = []
    for what, Y, ylabel, name in (("force", F, "bundle force (N)", "force_length.png"),
                                  ("stiffness", K, "bundle stiffness (N/m)", "stiffness_length.png")):
        fig, ax = plt.subplots(figsize=(7.5, 4.2))
        colours = {}
        for b, p in enumerate(pats):
            beyond = L > ult[b]
            y_ok = np.where(beyond, np.nan, Y[b])
            y_bad = np.where(beyond, Y[b], np.nan)
            (line,) = (ax.step if what == "stiffness" else ax.plot)(L * 1e3, y_ok, label=str(list(p)))
            col = line.get_color()
            colours[p] = col
            (ax.step if what == "stiffness" else ax.plot)(L * 1e3, y_bad, color=col, alpha=0.3, lw=1)
            for c in crit[b][~np.isnan(crit[b])]:
                ax.axvline(c * 1e3, color=col, ls=":", lw=1)
            if np.isfinite(ult[b]):
                ax.axvline(ult[b] * 1e3, color=col, ls="--", lw=1)
        for cv, ef, ek, band in env_curves:
            lo_b, hi_b = band[what]
            ax.fill_between(L * 1e3, lo_b, hi_b, color="0.5", alpha=0.12, lw=0,
                            label=f"level {cv.level}: range over its patterns")
            (ax.step if what == "stiffness" else ax.plot)(L * 1e3, ef if what == "force" else ek, color="k",
                                                          lw=2, label=f"level {cv.level}: {cv.envelope} {what}")
        for t in spec.critical:
            col = colours[t.pattern]
            for tv in t.targets:
                ax.plot([tv * 1e3], [0], marker="^", ms=9, color=col, clip_on=False, ls="none")
        for cv in spec.curves:
            if cv.quantity == what:
                ax.plot(np.asarray(cv.lengths) * 1e3, cv.forces, "x", color="C3", ms=8, mew=2,
                        label=f"target curve {cv.label}")
        if spec.constraints.operating_max is not None:
            lr = spec.constraints.operating_max + spec.constraints.pullout_margin
            ax.axvspan(spec.constraints.operating_max * 1e3, lr * 1e3, color="red", alpha=0.08,
                       label="pull-out margin")
        ax.set_xlabel("chain length (mm)")
        ax.set_ylabel(ylabel)
        ax.set_title(f"design: {what} vs length (dotted: critical, triangles: targets, "
                     "dashed: pull-out, faded: beyond)", fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        paths.append(save_figure(fig, out / name))
    return paths


# --- fit ------------------------------------------------------------------------------------
@subcommand
def _add_fit(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit", help="fit lobe stiffness and rest lengths to force-length data (CSV)")
    p.add_argument("data", metavar="DATA.csv",
                   help="columns length_m, force_N, pattern (e.g. 4,0,1,3); optional mask, repeat")
    p.add_argument("--out", required=True, help="parameters file to write (a configuration TOML)")
    _config_arg(p)
    p.add_argument("--per-lobe", action="store_true",
                   help="fit one stiffness per lobe (needs data with different motor-unit choices)")
    p.add_argument("--rest-per-unit", action="store_true",
                   help="fit one active rest length per unit (the data determine only their sum)")
    p.add_argument("--loss", default="linear",
                   choices=("linear", "soft_l1", "huber", "cauchy", "arctan"),
                   help="least-squares loss (default linear)")
    p.add_argument("--f-scale", type=float, default=0.01, metavar="N", help="residual scale of a robust loss in N")
    p.add_argument("--keep-pullout", action="store_true",
                   help="do not exclude points beyond the fitted pull-out length")
    p.add_argument("--max-nfev", type=int, default=200, help="largest number of model evaluations")
    p.add_argument("--no-plots", action="store_true", help="skip the residual plot")
    _json_arg(p)
    p.set_defaults(func=_cmd_fit)


def read_measurements(path: str, chain):
    """Read a force-length CSV and check every row against the chain.

    Columns ``length_m``, ``force_N``, ``pattern`` (counts per unit, ``4,0,1,3``); optional
    ``mask`` (motor units on per unit, ``0123;;0;012``) and ``repeat`` (an integer).

    Parameters
    ----------
    path : str
        The CSV file.
    chain : Chain
        The actuator the rows are checked against (units, motor units, failures).
    """
    from dma_opt.design.identify import Measurements
    from dma_opt.io import check_input_file
    from dma_opt.model.ranges import check_length

    p = check_input_file(path, "data file", ParameterError)
    with open(p, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        cols = reader.fieldnames or []
        missing = [c for c in ("length_m", "force_N", "pattern") if c not in cols]
        if missing:
            raise ParameterError(f"{p}: missing column(s) {', '.join(missing)}; the header is "
                                 f"{','.join(cols) or '(empty)'} and must name length_m, force_N, "
                                 "pattern (optional: mask, repeat)")
        unknown = [c for c in cols if c not in ("length_m", "force_N", "pattern", "mask", "repeat")]
        if unknown:
            raise ParameterError(f"{p}: unknown column(s) {', '.join(unknown)}; known: length_m, "
                                 "force_N, pattern, mask, repeat")
        P, N = chain.n_units, chain.max_motor_units
        Ls, Fs, Ms, Rs = [], [], [], []
        for r, row in enumerate(reader, start=2):  # row 1 is the header
            def num(col: str, row=row, r=r) -> float:
                txt = (row.get(col) or "").strip()
                try:
                    v = float(txt)
                except ValueError:
                    raise ParameterError(f"{p}: row {r}, column {col}: {txt!r} is not a number") from None
                if not math.isfinite(v):
                    raise ParameterError(f"{p}: row {r}, column {col}: {txt!r} is not finite")
                return v

            L = num("length_m")
            if L < 0:
                raise ParameterError(f"{p}: row {r}, column length_m: {L} is negative (a length in m)")
            check_length(chain, L, f"{p}: row {r}, column length_m")  # mm data get the unit hint
            F = num("force_N")
            ptxt = (row.get("pattern") or "").strip()
            try:
                cnt = [int(v) for v in ptxt.replace(" ", "").split(",")] if ptxt else []
            except ValueError:
                raise ParameterError(f"{p}: row {r}, column pattern: {ptxt!r} must be counts "
                                     "such as 4,0,1,3") from None
            if len(cnt) != P:
                raise PatternError(f"{p}: row {r}, column pattern: {ptxt!r} has {len(cnt)} units "
                                   f"but the actuator has {P}")
            try:
                mask, _ = chain.active_masks(np.array(cnt, dtype=np.int64))
            except PatternError as exc:
                raise PatternError(f"{p}: row {r}, column pattern: {exc}") from None
            mask = mask[0]
            mtxt = (row.get("mask") or "").strip() if "mask" in cols else ""
            if mtxt:
                parts = mtxt.split(";")
                if len(parts) != P:
                    raise PatternError(f"{p}: row {r}, column mask: {mtxt!r} has {len(parts)} "
                                       f"units (separated by ';') but the actuator has {P}")
                m2 = np.zeros((P, N), dtype=bool)
                for i, part in enumerate(parts):
                    for ch in part.strip():
                        if not ch.isdigit() or int(ch) >= chain.units[i].n_motor_units:
                            raise PatternError(
                                f"{p}: row {r}, column mask: unit {i} names motor unit {ch!r} but "
                                f"unit {i} has motor units 0..{chain.units[i].n_motor_units - 1}")
                        if m2[i, int(ch)]:
                            raise PatternError(f"{p}: row {r}, column mask: unit {i} names motor unit {ch} twice")
                        m2[i, int(ch)] = True
                    if m2[i].sum() != cnt[i]:
                        raise PatternError(f"{p}: row {r}, column mask: unit {i} has {int(m2[i].sum())} "
                                           f"motor units on but the pattern says {cnt[i]}")
                try:
                    chain.active_masks(m2)
                except PatternError as exc:
                    raise PatternError(f"{p}: row {r}, column mask: {exc}") from None
                mask = m2
            rep = 0
            if "repeat" in cols and (row.get("repeat") or "").strip():
                rv = num("repeat")
                if rv != int(rv):
                    raise ParameterError(f"{p}: row {r}, column repeat: {rv} is not an integer")
                rep = int(rv)
            Ls.append(L)
            Fs.append(F)
            Ms.append(mask)
            Rs.append(rep)
    if not Ls:
        raise ParameterError(f"{p}: no data rows")
    return Measurements(np.array(Ls), np.array(Fs), np.array(Ms), np.array(Rs, dtype=int))


def _cmd_fit(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from dma_opt.config import config_from_dict
    from dma_opt.design.identify import FitSettings, fit_parameters
    from dma_opt.design.report import fit_report, fit_summary
    from dma_opt.io import write_text_atomic

    if not (math.isfinite(args.f_scale) and args.f_scale > 0):
        raise CliError(f"--f-scale must be a force > 0 in N but is {args.f_scale:g}")
    if args.max_nfev < 1:
        raise CliError(f"--max-nfev must be an integer >= 1 but is {args.max_nfev}")
    if Path(args.out).suffix.lower() != ".toml":
        raise CliError(f"--out must be a file name ending in .toml (the fitted parameters, a "
                       f"configuration file) but is {args.out!r}")
    if Path(args.out).is_dir():
        raise CliError(f"--out {args.out!r} is a folder; give the parameters file's name "
                       "(e.g. params.toml)")
    base = _load_config(args)
    chain = base.chain()
    data = read_measurements(args.data, chain)
    settings = FitSettings(per_lobe_stiffness=args.per_lobe, shared_rest_active=not args.rest_per_unit,
                           loss=args.loss, f_scale=args.f_scale, exclude_pullout=not args.keep_pullout,
                           max_nfev=args.max_nfev)
    fit = fit_parameters(data, list(chain.units), settings)  # raises if it does not converge
    units = tuple(fit.units)
    cfg = replace(base, unit=units[0], n_units=len(units), units=units, source="fit")
    out = Path(args.out)
    header = f"# dma_opt parameters fitted to {args.data} (report: {out.stem}_report.md)\n"
    text = header + cfg.to_toml()
    config_from_dict(tomllib.loads(text), str(out))  # checked to load, before anything is written
    summary = fit_summary(fit)
    summary["params_toml"] = str(out)
    written: list[Path] = []
    try:  # the report and figure first, the parameters file last; on failure none is left
        written.append(write_text_atomic(out.with_name(out.stem + "_report.md"), fit_report(fit, args.data)))
        if not args.no_plots:
            written.append(_fit_figure(fit, data, out.with_name(out.stem + "_residuals.png")))
            summary["figures"] = [str(written[-1])]
        write_text_atomic(out, text)
    except BaseException:
        for w in written:
            w.unlink(missing_ok=True)
        raise
    emit(args, summary, title=f"dma-opt fit: {args.data} -> {out}")
    return 0


def _fit_figure(fit, data, path: Path) -> Path:
    from dma_opt.plots import _plt, save_figure

    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(7.5, 6.0), sharex=True)
    chain = fit.chain()
    keys: dict[bytes, list[int]] = {}
    for n in range(data.n_points):
        keys.setdefault(data.masks[n].tobytes(), []).append(n)
    for idx in keys.values():
        idx = np.asarray(idx)
        m = data.masks[idx[0]]
        lab = "[" + " ".join(str(int(v)) for v in m.sum(axis=1)) + "]"
        order = np.argsort(data.length[idx])
        ii = idx[order]
        (pts,) = axes[0].plot(data.length[ii] * 1e3, data.force[ii], ".", ms=4, label=lab)
        Lg = np.linspace(data.length[ii].min(), data.length[ii].max(), 300)
        axes[0].plot(Lg * 1e3, chain.table(m).force(Lg)[0], "-", color=pts.get_color(), lw=1)
        used = fit.used[ii]
        axes[1].plot(data.length[ii][used] * 1e3, fit.residuals[ii][used] * 1e3, ".", ms=4, color=pts.get_color())
        if (~used).any():
            axes[1].plot(data.length[ii][~used] * 1e3, fit.residuals[ii][~used] * 1e3, "x", ms=5,
                         color=pts.get_color())
    axes[0].set_ylabel("force (N)")
    axes[0].set_title("fit: data (dots) and fitted model (lines)", fontsize=9)
    axes[0].legend(fontsize=6, ncol=3)
    axes[1].axhline(0, color="k", lw=0.8)
    axes[1].set_ylabel("residual, model - data (mN)")
    axes[1].set_xlabel("chain length (mm)  (x: excluded, beyond pull-out)")
    for ax in axes:
        ax.grid(alpha=0.3)
    return save_figure(fig, path)
