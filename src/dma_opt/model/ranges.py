r"""Physical ranges of an actuator: which lengths, positions, velocities and forces are possible.

The model's equations accept any real number, but a DMA does not: a chain length is at least zero
and no unit can be stretched far past its mechanical stop without breaking a lobe.  These checks
run at the edges (configuration, command line, the start of a simulation and every recorded state
of one) and say what the value is, the actuator's own scale, and whether a unit mistake explains it.

Scales of a chain of ``P`` units (lobe rest lengths ``l_a < l_o``):

* the fully contracted length ``L_a = sum_i min_j l_{a,ij}`` and the rest length
  ``L_o = sum_i max_j l_{o,ij}`` (all motor units off);
* the *plausible* lengths ``0 <= L <= STRETCH * L_o`` with ``STRETCH = 2``: a unit at twice its
  stop length stretches its lobes by a whole rest length, far past any pull-out;
* the force scale ``F_s``: the chain force with every healthy motor unit on at ``STRETCH * L_o``
  (the largest force the chain can exert in its plausible range) plus the load's own force
  there (its constant force, e.g. the weight of a hanging mass, and its spring at the longest
  plausible position or its rest position, whichever is farther); a force beyond ``FORCE_FACTOR * F_s`` is refused;
* the velocity scale ``v_s = sqrt(2 FORCE_FACTOR F_s STRETCH L_o / m)``: the speed at which the
  load's kinetic energy is ``FORCE_FACTOR`` times the work the actuator can do over its range.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from dma_opt.errors import ParameterError

__all__ = [
    "FORCE_FACTOR",
    "STRETCH",
    "chain_scales",
    "check_force",
    "check_length",
    "check_position",
    "check_velocity",
    "force_scale",
    "position_range",
    "velocity_scale",
]

STRETCH = 2.0
FORCE_FACTOR = 100.0


def _number(name: str, value: object) -> float:
    if isinstance(value, (bool, np.bool_)):
        raise ParameterError(f"{name} must be a number but is a boolean ({value!r})")
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError):
        raise ParameterError(f"{name} must be a number but is {value!r}") from None
    if not math.isfinite(v):
        raise ParameterError(f"{name} must be finite but is {v!r}")
    return v


def chain_scales(chain) -> tuple[float, float]:
    """``(L_a, L_o)``: the fully contracted and the rest (all-off) length of a chain, in m.

    Parameters
    ----------
    chain : Chain
        The chain.
    """
    return chain.length_scales


def unit_hint(value: float, lo: float, hi: float, unit: str) -> str:
    """A hint when ``value`` is orders of magnitude beyond ``[lo, hi]`` but would be in it had it
    been given in milli- (or centi-) ``unit``.

    Parameters
    ----------
    value : float
        The value as given (in ``unit``).
    lo, hi : float
        The plausible range in ``unit``.
    unit : str
        ``"metre"`` or ``"newton"``.

    Returns
    -------
    str
        ``"; did you give millimetres? 95 mm = 0.095 m"``, or ``""`` when no prefix makes the
        value plausible (or it is not far outside the range).
    """
    if abs(value) <= 10.0 * max(abs(lo), abs(hi)):
        return ""
    for factor, prefix in ((1e-3, "milli"), (1e-2, "centi")):
        if lo <= value * factor <= hi:
            return (f"; did you give {prefix}{unit}s? {value:g} {prefix[0]}{unit[0]} = "
                    f"{value * factor:g} {unit[0]}")
    return ""


_unit_hint = unit_hint  # the former private name


def check_length(chain, length: object, name: str = "length") -> float:
    """A chain length: finite, ``>= 0`` and within ``STRETCH`` times the rest length.

    Parameters
    ----------
    chain : Chain
        The chain.
    length : float
        The length in m.
    name : str
        Name of the argument, for the message.

    Returns
    -------
    float
    """
    v = _number(name, length)
    _, lo = chain_scales(chain)
    hi = STRETCH * lo
    if v < 0:
        raise ParameterError(f"{name} = {v:g} m but a chain length must be >= 0")
    if v > hi:
        raise ParameterError(
            f"{name} = {v:g} m is not a possible length of this chain (0 to {hi:.4g} m: "
            f"{STRETCH:g} x its rest length {lo:.4g} m){unit_hint(v, 0.0, hi, 'metre')}")
    return v


def position_range(chains: Sequence, load) -> tuple[float, float]:
    """Positions ``x`` (chain A length) at which every chain has a plausible length, in m.

    Parameters
    ----------
    chains : sequence of Chain
        One chain per chain of the load.
    load : Load
        The load; its form gives each chain's length ``alpha_c + beta_c x``.
    """
    form = load.form
    lo, hi = -math.inf, math.inf
    for ch, a, b in zip(chains, form.alpha, form.beta, strict=True):
        # lambda = a + b x must lie in [0, STRETCH * the chain's own longest scale]
        ends = ((0.0 - a) / b, (STRETCH * chain_scales(ch)[1] - a) / b)
        lo, hi = max(lo, min(ends)), min(hi, max(ends))
    return lo, hi


def check_position(chains: Sequence, load, x: object, name: str = "x0") -> float:
    """A load position: every chain at a plausible length (:func:`position_range`).

    Parameters
    ----------
    chains : sequence of Chain
        One chain per chain of the load.
    load : Load
        The load.
    x : float
        Position in m (chain A length).
    name : str
        Name of the argument.

    Returns
    -------
    float
    """
    v = _number(name, x)
    lo, hi = position_range(chains, load)
    if not lo <= v <= hi:
        raise ParameterError(
            f"{name} = {v:g} m is not a possible position: every chain length must lie between "
            f"0 and {STRETCH:g} x its rest length, so x in [{lo:.4g}, {hi:.4g}] m"
            f"{unit_hint(v, lo, hi, 'metre')}")
    return v


def force_scale(chains: Sequence, load) -> float:
    """The actuator's force scale ``F_s`` in N (see the module docstring).

    Parameters
    ----------
    chains : sequence of Chain
        One chain per chain of the load.
    load : Load
        The load (its form).
    """
    total = 0.0
    for ch in chains:
        _, lo = chain_scales(ch)
        on = np.array(ch.n_healthy, dtype=np.int64)
        total += float(ch.force(STRETCH * lo, on))
    # the load's own force: its constant part and its spring over the plausible positions
    form = load.form
    total += abs(float(form.force))
    if form.stiffness:
        _, hi = position_range(chains, load)
        total += float(form.stiffness) * max(hi, abs(float(form.rest)))
    return max(total, 1e-9)


def check_force(chains: Sequence, load, force: object, name: str = "disturbance") -> float:
    """A force (N) within ``FORCE_FACTOR`` times the actuator's force scale.

    Parameters
    ----------
    chains : sequence of Chain
        The chains.
    load : Load
        The load.
    force : float
        The force in N.
    name : str
        Name of the argument.

    Returns
    -------
    float
    """
    v = _number(name, force)
    fs = force_scale(chains, load)
    if abs(v) > FORCE_FACTOR * fs:
        raise ParameterError(
            f"{name} = {v:g} N is {abs(v) / fs:.3g} times the largest force this actuator can "
            f"exert ({fs:.3g} N); a force beyond {FORCE_FACTOR:g} x that is not physical here"
            f"{unit_hint(v, -FORCE_FACTOR * fs, FORCE_FACTOR * fs, 'newton')}")
    return v


def velocity_scale(chains: Sequence, load) -> float:
    """The velocity scale ``v_s`` in m/s (see the module docstring).

    Parameters
    ----------
    chains : sequence of Chain
        One chain per chain of the load.
    load : Load
        The load.
    """
    fs = force_scale(chains, load)
    lo = chain_scales(chains[0])[1]
    return math.sqrt(2.0 * FORCE_FACTOR * fs * STRETCH * lo / float(load.form.mass))


def check_velocity(chains: Sequence, load, v: object, name: str = "v0") -> float:
    """A velocity (m/s) within the actuator's velocity scale :func:`velocity_scale`.

    Parameters
    ----------
    chains : sequence of Chain
        The chains.
    load : Load
        The load.
    v : float
        Velocity in m/s.
    name : str
        Name of the argument.

    Returns
    -------
    float
    """
    val = _number(name, v)
    vs = velocity_scale(chains, load)
    if abs(val) > vs:
        raise ParameterError(
            f"{name} = {val:g} m/s is beyond any speed this actuator and load can reach "
            f"(|v| <= {vs:.3g} m/s: kinetic energy {FORCE_FACTOR:g} x the actuator's work over "
            f"its range){unit_hint(val, -vs, vs, 'metre')}")
    return val


def omega_max(chains: Sequence, load) -> float:
    """Largest natural angular frequency ``sqrt(K_max / m)`` of the load, in rad/s.

    ``K_max`` is the stiffness of every chain with all healthy motor units on, at its longest
    plausible length (the stiffest segment), plus the return spring.

    Parameters
    ----------
    chains : sequence of Chain
        One chain per chain of the load.
    load : Load
        The load (its form's spring stiffness and mass).
    """
    form = load.form
    k = float(form.stiffness)
    for ch in chains:
        _, lo = chain_scales(ch)
        on = np.array(ch.n_healthy, dtype=np.int64)
        k += float(ch.stiffness(STRETCH * lo, on))
    return math.sqrt(max(k, 0.0) / float(form.mass))


def check_in_window(value: object, lo: float, hi: float, name: str,
                    keys: str = "[mpc] x_min, x_max") -> float:
    """A position that must lie in the configured window ``[lo, hi]`` (a reference, a start).

    Parameters
    ----------
    value : float
        Position in m.
    lo, hi : float
        The window in m.
    name : str
        Name of the argument.
    keys : str
        The configuration keys that set the window, for the message.

    Returns
    -------
    float
    """
    v = _number(name, value)
    if not lo <= v <= hi:
        raise ParameterError(
            f"{name} = {v:g} m is outside the position window [{lo:g}, {hi:g}] m ({keys})"
            f"{unit_hint(v, lo, hi, 'metre')}")
    return v
