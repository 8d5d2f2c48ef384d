r"""Loads driven by DMAs (paper Figs. 7 and 13, ``docs/actuator.md``) and the one affine form every
consumer reads.

The mass position ``x`` is the length of chain A measured from its fixed end.

* :class:`ReturnSpringLoad`: ``m x'' = k_r (x_r - x) - F_A(x; p) + d - c x'`` (paper Figure 7).
* :class:`AntagonisticLoad`: fixtures ``D`` apart, chain B spans ``D - x``:
  ``m x'' = -F_A(x; p_A) + F_B(D - x; p_B) + d - c x'`` (paper Figure 13).
* :class:`HangingLoad`: a mass hanging under gravity from one chain (the lifting case),
  ``m x'' = m g - F_A(x; p) + d - c x'``.

Every load is one :class:`LoadForm`,

.. math::
    m x'' = s(x) + \sum_c \sigma_c F_c(\lambda_c(x); p_c) + d - c x', \qquad
    s(x) = f_0 + k (x_r - x), \qquad \lambda_c(x) = \alpha_c + \beta_c x,

with a constant force ``f_0``, a linear spring ``k`` unloaded at ``x_r``, chain signs
``sigma_c`` and affine chain lengths (``beta_c = +1`` or ``-1``).  The simulators, statics, the
prediction model, the quantizers, the MIP formulations, the search bounds and the compiled search
kernels read only this form (the kernels as arrays), so a new load is one class here whose
``form`` says what it is.  Loads are looked up by name (``load = "hanging"`` in a configuration)
in :data:`LOADS`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from dma_opt.errors import ParameterError

__all__ = [
    "GRAVITY",
    "LOADS",
    "AntagonisticLoad",
    "HangingLoad",
    "Load",
    "LoadForm",
    "ReturnSpringLoad",
    "as_chains",
    "load_from_name",
]

GRAVITY = 9.80665
"""Standard gravity in m/s^2 (the default of :class:`HangingLoad`)."""


def _positive(name: str, value: float, allow_zero: bool = False) -> float:
    """``value`` as a float, refused (naming ``name``) unless a finite number ``> 0`` (``>= 0``)."""
    if isinstance(value, (bool, np.bool_)):
        raise ParameterError(f"{name} must be a number but is a boolean ({value!r})")
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):
        raise ParameterError(f"{name} must be a number but is {value!r}") from None
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ParameterError(f"{name} must be {'>= 0' if allow_zero else '> 0'} but is {value!r}")
    return v


@dataclass(frozen=True)
class LoadForm:
    r"""The affine form of a load: what every simulator, model and controller reads.

    ``m x'' = f_0 + k (x_r - x) + sum_c sigma_c F_c(alpha_c + beta_c x) + d - c x'``.

    Parameters
    ----------
    mass : float
        ``m`` in kg, > 0.
    damping : float
        ``c`` in N s/m, >= 0.
    force : float
        Constant force ``f_0`` on the mass in N (``m g`` for a hanging mass).
    stiffness : float
        Spring stiffness ``k`` in N/m, >= 0.
    rest : float
        Position ``x_r`` at which the spring is unloaded, in m.
    alpha, beta : tuple of float
        Chain lengths ``lambda_c(x) = alpha_c + beta_c x``; ``beta_c`` is +1 or -1.
    sigma : tuple of float
        Sign of each chain's force on the mass (-1 pulls towards smaller ``x``).
    """

    mass: float
    damping: float
    force: float
    stiffness: float
    rest: float
    alpha: tuple[float, ...]
    beta: tuple[float, ...]
    sigma: tuple[float, ...]
    alpha_array: np.ndarray = field(init=False, repr=False, compare=False)
    beta_array: np.ndarray = field(init=False, repr=False, compare=False)
    sigma_array: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _positive("mass", self.mass)
        _positive("damping", self.damping, allow_zero=True)
        _positive("stiffness", self.stiffness, allow_zero=True)
        for name in ("force", "rest"):
            if not np.isfinite(getattr(self, name)):
                raise ParameterError(f"{name} must be finite but is {getattr(self, name)!r}")
        n = len(self.alpha)
        if n < 1 or len(self.beta) != n or len(self.sigma) != n:
            raise ParameterError(
                f"alpha, beta and sigma must give one value per chain (>= 1) but have lengths "
                f"{len(self.alpha)}, {len(self.beta)}, {len(self.sigma)}"
            )
        for c in range(n):
            if self.beta[c] not in (1.0, -1.0):
                raise ParameterError(f"beta[{c}] must be +1 or -1 but is {self.beta[c]!r}")
            if self.sigma[c] not in (1.0, -1.0):
                raise ParameterError(f"sigma[{c}] must be +1 or -1 but is {self.sigma[c]!r}")
            if not np.isfinite(self.alpha[c]):
                raise ParameterError(f"alpha[{c}] must be finite but is {self.alpha[c]!r}")
        for name, vals in (("alpha", self.alpha), ("beta", self.beta), ("sigma", self.sigma)):
            arr = np.array(vals, dtype=float)
            arr.setflags(write=False)
            object.__setattr__(self, f"{name}_array", arr)

    @property
    def n_chains(self) -> int:
        """Number of chains acting on the mass."""
        return len(self.alpha)

    @property
    def spring_offset(self) -> float:
        """``s(0) = f_0 + k x_r``: the spring part is ``s(x) = s(0) - k x``."""
        return self.force + self.stiffness * self.rest

    def chain_lengths(self, x: np.ndarray | float) -> tuple[np.ndarray | float, ...]:
        """``lambda_c(x) = alpha_c + beta_c x`` for every chain."""
        return tuple(a + b * x for a, b in zip(self.alpha, self.beta, strict=True))

    def chain_length(self, c: int, x: np.ndarray | float) -> np.ndarray | float:
        """Length of chain ``c`` at mass position ``x``."""
        return self.chain_lengths(x)[c]

    def position_of(self, c: int, length: np.ndarray | float) -> np.ndarray | float:
        """The mass position at which chain ``c`` has ``length``: ``(L - alpha_c) beta_c``."""
        return (length - self.alpha[c]) * self.beta[c]

    def spring_force(self, x: np.ndarray | float) -> np.ndarray | float:
        """``s(x) = f_0 + k (x_r - x)``, the force on the mass besides the chains."""
        return self.force + self.stiffness * (self.rest - x)

    def spring_energy(self, x: np.ndarray | float) -> np.ndarray | float:
        """Potential of ``s``: ``k (x - x_r)^2 / 2 - f_0 x`` (so ``-dE/dx = s(x)``)."""
        x = np.asarray(x, dtype=float)
        return 0.5 * self.stiffness * (x - self.rest) ** 2 - self.force * x

    def position_range(self) -> tuple[float, float]:
        """Positions at which every chain length is >= 0, ``[lo, hi]`` (may be infinite)."""
        lo, hi = -np.inf, np.inf
        for a, b in zip(self.alpha, self.beta, strict=True):
            if b > 0:
                lo = max(lo, -a)
            else:
                hi = min(hi, a)
        return float(lo), float(hi)

    def kernel_array(self) -> np.ndarray:
        """``[m, c, f_0, k, x_r]`` as float64, for the compiled kernels (with the alpha, beta and
        sigma arrays): the net force is ``f_0 + k (x_r - x) + d - c v + sum_c sigma_c F_c``."""
        return np.array([self.mass, self.damping, self.force, self.stiffness, self.rest])


class _FormLoad:
    """Methods every load derives from its :class:`LoadForm` (``self.form``)."""

    kind: ClassVar[str]
    form: LoadForm

    @property
    def n_chains(self) -> int:
        """Number of chains the load needs."""
        return self.form.n_chains

    @property
    def signs(self) -> tuple[float, ...]:
        """Sign ``sigma_c`` of each chain's force on the mass."""
        return self.form.sigma

    def chain_lengths(self, x: np.ndarray | float) -> tuple[np.ndarray | float, ...]:
        """Length of each chain at mass position ``x``."""
        return self.form.chain_lengths(x)

    def spring_force(self, x: np.ndarray | float) -> np.ndarray | float:
        """Force on the mass besides the chains, ``s(x)``."""
        return self.form.spring_force(x)

    @property
    def spring_stiffness(self) -> float:
        """``-d s / dx``, the stiffness of the spring part."""
        return self.form.stiffness

    def spring_energy(self, x: np.ndarray | float) -> np.ndarray | float:
        """Potential energy of the force ``s`` (spring and gravity)."""
        return self.form.spring_energy(x)


@dataclass(frozen=True)
class ReturnSpringLoad(_FormLoad):
    """A mass pulled by one chain against a linear return spring (paper Figure 7).

    Parameters
    ----------
    mass : float
        Load mass ``m`` in kg, > 0.
    return_stiffness : float
        Return spring stiffness ``k_r`` in N/m, >= 0.
    return_length : float
        Position ``x_r`` at which the return spring is unloaded, in m.
    damping : float
        Viscous damping ``c`` in N s/m, >= 0 (0 in the paper).
    """

    mass: float = 0.5
    return_stiffness: float = 100.0
    return_length: float = 0.100
    damping: float = 0.0
    form: LoadForm = field(init=False, repr=False, compare=False)

    kind: ClassVar[str] = "return_spring"

    def __post_init__(self) -> None:
        _positive("mass", self.mass)
        _positive("return_stiffness", self.return_stiffness, allow_zero=True)
        _positive("return_length", self.return_length, allow_zero=True)
        _positive("damping", self.damping, allow_zero=True)
        object.__setattr__(self, "form", LoadForm(
            mass=float(self.mass), damping=float(self.damping), force=0.0,
            stiffness=float(self.return_stiffness), rest=float(self.return_length),
            alpha=(0.0,), beta=(1.0,), sigma=(-1.0,),
        ))


@dataclass(frozen=True)
class AntagonisticLoad(_FormLoad):
    """A mass between two chains whose fixtures are ``fixture_distance`` apart (paper Figure 13).

    Parameters
    ----------
    mass : float
        Load mass in kg, > 0.
    fixture_distance : float
        Distance ``D`` between the fixed ends, in m; chain B has length ``D - x``.
    damping : float
        Viscous damping in N s/m, >= 0.
    """

    mass: float = 0.5
    fixture_distance: float = 0.190
    damping: float = 0.0
    form: LoadForm = field(init=False, repr=False, compare=False)

    kind: ClassVar[str] = "antagonistic"

    def __post_init__(self) -> None:
        _positive("mass", self.mass)
        _positive("fixture_distance", self.fixture_distance)
        _positive("damping", self.damping, allow_zero=True)
        object.__setattr__(self, "form", LoadForm(
            mass=float(self.mass), damping=float(self.damping), force=0.0, stiffness=0.0,
            rest=0.0, alpha=(0.0, float(self.fixture_distance)), beta=(1.0, -1.0),
            sigma=(-1.0, 1.0),
        ))


@dataclass(frozen=True)
class HangingLoad(_FormLoad):
    """A mass hanging under gravity from one chain: ``m x'' = m g - F_A(x; p) + d - c x'``.

    The chain is fixed above the mass; ``x`` (its length) grows downwards, so gravity pulls
    towards larger ``x`` and the chain, in tension only, lifts.  With every motor unit off the
    mass rests where the chain's passive force carries ``m g`` (or falls if it is slack).

    Parameters
    ----------
    mass : float
        Load mass ``m`` in kg, > 0 (0.1 kg by default: the default actuator, holding 0.5 N per
        lobe, carries ``m g`` = 0.98 N with most of its patterns taut and without pull-out,
        resting between 82 and 98 mm).
    gravity : float
        Gravitational acceleration ``g`` in m/s^2, >= 0 (standard gravity by default).
    damping : float
        Viscous damping ``c`` in N s/m, >= 0.
    """

    mass: float = 0.1
    gravity: float = GRAVITY
    damping: float = 0.0
    form: LoadForm = field(init=False, repr=False, compare=False)

    kind: ClassVar[str] = "hanging"

    def __post_init__(self) -> None:
        _positive("mass", self.mass)
        _positive("gravity", self.gravity, allow_zero=True)
        _positive("damping", self.damping, allow_zero=True)
        object.__setattr__(self, "form", LoadForm(
            mass=float(self.mass), damping=float(self.damping),
            force=float(self.mass) * float(self.gravity), stiffness=0.0, rest=0.0,
            alpha=(0.0,), beta=(1.0,), sigma=(-1.0,),
        ))


Load = ReturnSpringLoad | AntagonisticLoad | HangingLoad

LOADS: dict[str, type] = {cls.kind: cls for cls in (ReturnSpringLoad, AntagonisticLoad, HangingLoad)}
"""Every load type by its configuration name (``load = "..."``)."""


def load_from_name(kind: str, **params: float) -> Load:
    """Build the load named ``kind`` (a key of :data:`LOADS`) from its own parameters.

    Parameters
    ----------
    kind : str
        ``"return_spring"``, ``"antagonistic"`` or ``"hanging"``.
    **params : float
        The load class's fields (e.g. ``mass``, ``gravity``); other keys are an error.
    """
    cls = LOADS.get(kind)
    if cls is None:
        raise ParameterError(f"load must be one of {sorted(LOADS)} but is {kind!r}")
    names = load_parameters(cls)
    unknown = sorted(set(params) - set(names))
    if unknown:
        raise ParameterError(
            f"load {kind!r} takes the parameters {names} but got {unknown}"
        )
    return cls(**params)


def load_parameters(cls: type) -> list[str]:
    """Names of a load class's parameters (its dataclass fields except the derived form)."""
    from dataclasses import fields

    return [f.name for f in fields(cls) if f.init]


def is_load(obj: object) -> bool:
    """True if ``obj`` is a load: it carries a :class:`LoadForm` as ``form``."""
    return isinstance(getattr(obj, "form", None), LoadForm)


def as_chains(chains: object, load: object | None = None, name: str = "chains") -> tuple:
    """The chains as the tuple the library works with, checked against the load.

    The public edge accepts one :class:`~dma_opt.model.Chain` for a one-chain load or a sequence
    of chains (one per chain of the load, in the load's order); inside the library chains are
    always a tuple.

    Parameters
    ----------
    chains : Chain or sequence of Chain
        What the caller gave.
    load : Load, optional
        If given, the number of chains must be ``load.n_chains``.
    name : str
        What to call the argument in an error message.
    """
    from dma_opt.model.chain import Chain

    if isinstance(chains, Chain):
        out: tuple = (chains,)
    else:
        try:
            out = tuple(chains)  # type: ignore[call-overload]
        except TypeError:
            raise ParameterError(
                f"{name} must be a Chain or a sequence of Chain but is {type(chains).__name__}"
            ) from None
    for i, c in enumerate(out):
        if not isinstance(c, Chain):
            raise ParameterError(f"{name}[{i}] must be a Chain but is {type(c).__name__}")
    if load is not None:
        if not is_load(load):
            raise ParameterError(
                "load must be a load of dma_opt.model.loads (ReturnSpringLoad, AntagonisticLoad, "
                f"HangingLoad: anything with a LoadForm) but is {type(load).__name__}"
            )
        n = load.form.n_chains  # type: ignore[attr-defined]
        if len(out) != n:
            raise ParameterError(
                f"{name}: the {type(load).__name__} needs {n} chain(s) but {len(out)} given"
            )
    return out
