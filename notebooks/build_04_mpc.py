"""Build notebooks/04_mpc.ipynb (run: python notebooks/build_04_mpc.py)."""

from pathlib import Path

import nbformat as nbf

cells = [
    nbf.v4.new_markdown_cell(
        "# 04 · Hybrid MPC: exact, certified, real-time\n\n"
        "At every control step the MPC chooses the activation pattern by solving the canonical "
        "mixed-integer problem of `docs/mpc.md` over a horizon: semi-implicit Euler prediction, "
        "`l1` cost on position error and velocity plus level and toggle costs, position bounds, "
        "no pull-out, a minimum dwell (the solenoids need 30 ms to switch on).  This notebook "
        "solves one problem and draws its predicted horizon, checks the solver against brute "
        "force, then runs the controller in closed loop on the exact plant next to the paper's "
        "baseline.  Only the public API is used."
    ),
    nbf.v4.new_code_cell(
        "import time\n"
        "import numpy as np\n"
        "from dma_opt.config import default_config\n"
        "from dma_opt.control.mpc import (HybridMPC, HybridMPCOptions, MPCProblem, MPCSettings,\n"
        "                                 evaluate_plan, make_solver)\n"
        "from dma_opt.model.prediction import PredictionModel\n"
        "cfg = default_config()                      # the default actuator and plant\n"
        "model = PredictionModel(cfg.chains(), cfg.load(), cfg.plant.control_period)"
    ),
    nbf.v4.new_markdown_cell(
        "## One solve\n"
        "From 0.095 m at rest, all motor units off, to the reference 0.090 m, horizon 10, dwell 3. "
        "The exact search (`make_solver('search', ...)`) returns the plan, the predicted states, "
        "the objective and a *proven* lower bound: the gap is certified, not estimated.\n\n"
        "Building the solver needs its offline cut tables: 12,285 small LPs for this problem, "
        "about 6 s on a quiet machine the first time (plus about 12 s, once per machine, to "
        "compile the search kernels).  The tables are then stored in the user cache folder "
        "(`~/.cache/dma_opt`), so every later build, in any process, reads them in "
        "milliseconds.  The cell prints what it took this time and where the tables came from."
    ),
    nbf.v4.new_code_cell(
        "st = MPCSettings(horizon=10, min_dwell=3)\n"
        "t0 = time.perf_counter()\n"
        "solver = make_solver('search', model, st)\n"
        "print(f'solver built in {time.perf_counter() - t0:.1f} s; cut tables: {solver.cut_origin}, '\n"
        "      f'{solver.tables.cuts.n_lp} LPs')\n"
        "problem = MPCProblem(model, st, 0.095, 0.0, (np.zeros(4, dtype=int),))\n"
        "res = solver.solve(problem)\n"
        "print(res.status, 'objective', round(res.objective, 6), 'bound', round(res.bound, 6),\n"
        "      'gap', f'{res.gap:.1e}', 'nodes', res.nodes, f'{res.solve_time_s*1e3:.1f} ms')"
    ),
    nbf.v4.new_markdown_cell(
        "The predicted horizon against the position bounds, the reference and the pull-out limit "
        "of each planned pattern (`MPCResult.plot`): three steps of `6,6,6,0` pull the mass in, "
        "then everything off lets the return spring catch it at the reference."
    ),
    nbf.v4.new_code_cell(
        "%matplotlib inline\n"
        "fig = res.plot(problem)"
    ),
    nbf.v4.new_markdown_cell(
        "The reference evaluator `evaluate_plan` (the definition every solver is checked against) "
        "prices the plan at the same objective.  The known optimum of this problem is 2.969669 "
        "(`docs/mpc.md`)."
    ),
    nbf.v4.new_code_cell(
        "ev = evaluate_plan(problem, [tuple(p) for p in res.plan])\n"
        "assert ev.feasible and abs(ev.objective - res.objective) < 1e-9\n"
        "assert abs(res.objective - 2.969669) < 1e-4 * 2.969669 + 5e-7\n"
        "ev.objective"
    ),
    nbf.v4.new_markdown_cell(
        "## Against brute force\n"
        "On two units (28 patterns) a three-step problem has 21 952 sequences: few enough to try "
        "them all.  Random states and previous patterns; the search must find the same optimum."
    ),
    nbf.v4.new_code_cell(
        "import itertools\n"
        "from dma_opt.model import default_chain\n"
        "from dma_opt.model.loads import ReturnSpringLoad\n"
        "from dma_opt.model.pattern_sets import chain_patterns\n"
        "small = PredictionModel(default_chain(2), ReturnSpringLoad(return_length=0.060), 0.01)\n"
        "st2 = MPCSettings(horizon=3, reference=0.045, x_min=0.038, x_max=0.052, mip_gap=1e-9)\n"
        "s2 = make_solver('search', small, st2, grid=(5, 7, 3))\n"
        "pats = chain_patterns(small.chains[0])\n"
        "rng = np.random.default_rng(0)\n"
        "for _ in range(3):\n"
        "    pr = MPCProblem(small, st2, rng.uniform(0.042, 0.048), rng.uniform(-0.03, 0.03),\n"
        "                    (pats[rng.integers(len(pats))],))\n"
        "    best = min((evaluate_plan(pr, list(seq)) for seq in itertools.product(pats, repeat=3)),\n"
        "               key=lambda e: e.objective if e.feasible else np.inf)\n"
        "    r = s2.solve(pr)\n"
        "    print(f'brute force {best.objective:.8f}   search {r.objective:.8f}   nodes {r.nodes}')\n"
        "    assert abs(best.objective - r.objective) <= 1e-6 * best.objective"
    ),
    nbf.v4.new_markdown_cell(
        "## Closed loop on the exact plant\n"
        "`HybridMPC` follows the controller protocol (`reset()`, `step(measurement)`).  It "
        "estimates a constant disturbance (offset-free), predicts over the solenoid delay with "
        "the commands already in flight (`delay_steps`), tracks the dwell, warm-starts each "
        "solve from the previous plan, and derates the holding force by 10 % so the real plant "
        "does not pull out.  `dma_opt.loop.closed_loop` runs it on the exact plant of the "
        "configuration (solenoid delays, pull-out) and returns one result: trajectory, per-step "
        "records, settings and metrics.  Here with a +0.5 N disturbance, next to the paper's "
        "Method II baseline on the same plant."
    ),
    nbf.v4.new_code_cell(
        "from dma_opt.control.baseline import BaselineController, BaselineSettings\n"
        "from dma_opt.loop import closed_loop\n"
        "# the solenoids act late: (30 ms on + 15 ms off) / 2 = 2 control periods on average\n"
        "mpc = HybridMPC(cfg.chains(), cfg.load(), st, HybridMPCOptions(delay_steps=2))\n"
        "res_mpc = closed_loop(mpc, cfg, x0=0.095, t_final=1.0, disturbance=0.5)\n"
        "base = BaselineController(cfg.chains(), cfg.load(), BaselineSettings(method='II', reference=0.090))\n"
        "res_base = closed_loop(base, cfg, x0=0.095, t_final=1.0, disturbance=0.5)\n"
        "for name, r in (('MPC', res_mpc), ('baseline', res_base)):\n"
        "    m = r.metrics\n"
        "    print(f'{name:9s} offset {m.offset*1e3:+.3f} mm, radius {m.position_radius*1e3:.3f} mm, '\n"
        "          f'{m.toggles_per_second:.0f} toggles/s, pull-outs {m.pullouts}')\n"
        "print(res_mpc.solve_stats())"
    ),
    nbf.v4.new_markdown_cell(
        "The MPC run against time: position with the reference and bounds, velocity, the count "
        "of every unit (solid: what the plant has; dotted: what was commanded, the solenoids "
        "lag), the count changes commanded, and the solve time of every step."
    ),
    nbf.v4.new_code_cell("fig = res_mpc.plot(title='hybrid MPC, +0.5 N disturbance')"),
    nbf.v4.new_code_cell(
        "res_mpc.to_frame('records')[['t', 'status', 'objective', 'gap', 'nodes', 'solve_time_s',\n"
        "                             'd_hat', 'pattern']].tail()"
    ),
    nbf.v4.new_markdown_cell(
        "## A failed motor unit\n"
        "After a failure, `set_chains` re-plans with the motor units that are left.  With three "
        "motor units of unit 0 broken the units are no longer identical, so their order matters "
        "and the search branches over ordered patterns: 4 x 7^3 = 1372 of them (the intact "
        "chain has 2401 ordered patterns, 210 distinct once order is ignored)."
    ),
    nbf.v4.new_code_cell(
        "from dma_opt.model import Chain, UnitParams\n"
        "broken = Chain([UnitParams(failed=(True,)*3 + (False,)*3)] + [UnitParams()]*3)\n"
        "mpc.set_chains(broken)\n"
        "left = mpc.solver.tables.patterns[0]\n"
        "print(len(left), 'ordered patterns; unit 0 at most', left[:, 0].max(), 'motor units')"
    ),
    nbf.v4.new_markdown_cell(
        "## What to try next\n"
        "- Deadline mode: `MPCSettings(time_limit=0.005)` returns the best plan found within 5 ms "
        "with its proven gap; without any plan the controller falls back to the quantizer and "
        "says so in its records (`fallback`).\n"
        "- Another horizon or reference from the shell: `dma-opt mpc step --x0 0.095 --horizon 5 "
        "--reference 0.088`, or a closed loop: `dma-opt mpc run --t-final 3 --out out/mpc`.\n"
        "- The antagonistic pair: a configuration with `[plant] load = \"antagonistic\"` "
        "(`dma-opt config show` for the keys); the search then branches over pattern pairs.\n"
        "- Save a run with `res_mpc.save('out/run')`: tables with units in their column names, "
        "`metrics.json`, figures.\n"
        "- The full study (Figures 10, 12 and 15, solve-time tables) is "
        "`python -m dma_opt.studies.make_results mpc_study`; the per-step benchmark is "
        "`benchmarks/bench_mpc.py`; `docs/mpc.md` states the problem and the method."
    ),
]

nb = nbf.v4.new_notebook()
nb["cells"] = cells
nb["metadata"]["kernelspec"] = {"display_name": "Python 3", "language": "python", "name": "python3"}
out = Path(__file__).with_name("04_mpc.ipynb")
nbf.write(nb, out)
print(f"wrote {out}")
