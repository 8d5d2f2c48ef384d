"""Offline actuator design and parameter identification.

- :mod:`~dma_opt.design.spec`: the design specification (validated like the configuration).
- :mod:`~dma_opt.design.law`: the chain law as smooth expressions within a fixed order of class
  transitions (floats or CasADi symbols).
- :mod:`~dma_opt.design.optimize`: integers enumerated, multistart IPOPT with an order walk, every
  design re-checked with the exact model.
- :mod:`~dma_opt.design.certify`: an independent global-optimality certificate (interval branch
  and bound on monotone bounds).
- :mod:`~dma_opt.design.stiffness`: widest stiffness range at an operating length and the fewest
  motor units, by exact enumeration.
- :mod:`~dma_opt.design.shared`: one shared lobe stiffness with fixed rest lengths (level
  envelopes, stiffness curves): every error affine in it, solved exactly, global by convexity.
- :mod:`~dma_opt.design.identify`: nonlinear least-squares fit of stiffnesses and rest lengths to
  force-length data, with intervals and an identifiability report.
"""

from dma_opt.design.certify import Certificate, certify, certify_design
from dma_opt.design.identify import (
    FitResult,
    FitSettings,
    Measurements,
    fit_parameters,
    synthesize,
)
from dma_opt.design.optimize import (
    Architecture,
    Design,
    DesignResult,
    Evaluation,
    evaluate_exact,
    optimize_design,
)
from dma_opt.design.shared import shared_stiffness_design
from dma_opt.design.spec import (
    Constraints,
    CriticalTarget,
    CurveTarget,
    DesignSpec,
    Robust,
    spec_from_dict,
)
from dma_opt.design.stiffness import RangeResult, evaluate_range, stiffness_range_design

__all__ = [
    "Architecture",
    "Certificate",
    "Constraints",
    "CriticalTarget",
    "CurveTarget",
    "Design",
    "DesignResult",
    "DesignSpec",
    "Evaluation",
    "FitResult",
    "FitSettings",
    "Measurements",
    "RangeResult",
    "Robust",
    "certify",
    "certify_design",
    "evaluate_exact",
    "evaluate_range",
    "fit_parameters",
    "optimize_design",
    "shared_stiffness_design",
    "spec_from_dict",
    "stiffness_range_design",
    "synthesize",
]
