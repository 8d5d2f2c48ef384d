"""Small plants and random problems shared by the MIP tests (two units of six: 28 patterns)."""

from __future__ import annotations

import numpy as np

from dma_opt.control.mpc.problem import MPCProblem, MPCSettings
from dma_opt.model import Chain, UnitParams, default_chain
from dma_opt.model.loads import AntagonisticLoad, ReturnSpringLoad
from dma_opt.model.prediction import PredictionModel

# two units of six: slack 0.038..0.046 m; a return spring unloaded at 0.060 m keeps the load
# where the chain can hold it without pull-out
SMALL = {"reference": 0.045, "x_min": 0.038, "x_max": 0.052, "mip_gap": 1e-7}


def small_model() -> PredictionModel:
    return PredictionModel(default_chain(2), ReturnSpringLoad(return_length=0.060), 0.01)


def hetero_model() -> PredictionModel:
    """Two different units, the second with two failed motor units (order matters)."""
    u0 = UnitParams(n_motor_units=4, stiffness=120.0)
    u1 = UnitParams(n_motor_units=4, stiffness=(100.0, 90.0, 110.0, 105.0),
                    failed=(False, True, False, True))
    return PredictionModel(Chain([u0, u1]), ReturnSpringLoad(return_length=0.060), 0.01)


def antagonistic_model() -> PredictionModel:
    """Two chains of two units of three motor units, fixtures 0.095 m apart."""
    ch = Chain(UnitParams(n_motor_units=3), n_units=2)
    return PredictionModel([ch, ch], AntagonisticLoad(mass=0.5, fixture_distance=0.095), 0.01)


def settings(**kw) -> MPCSettings:
    base = dict(SMALL)
    base.update(kw)
    return MPCSettings(**base)


def random_problem(model: PredictionModel, st: MPCSettings, rng: np.random.Generator,
                   x_range=(0.041, 0.048), v_range=(-0.05, 0.05)) -> MPCProblem:
    prev = tuple(np.array([rng.integers(0, u.n_healthy + 1) for u in c.units]) for c in model.chains)
    return MPCProblem(model, st, float(rng.uniform(*x_range)), float(rng.uniform(*v_range)), prev,
                      held=int(rng.integers(0, 4)))
