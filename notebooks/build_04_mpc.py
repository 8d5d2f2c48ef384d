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
        "solves one problem, checks it against brute force, then runs the controller in closed "
        "loop on the exact plant next to the paper's baseline."
    ),
    nbf.v4.new_code_cell(
        "import numpy as np\n"
        "import matplotlib.pyplot as plt\n"
        "from dma_opt.model import default_chain\n"
        "from dma_opt.model.loads import ReturnSpringLoad\n"
        "from dma_opt.model.prediction import PredictionModel\n"
        "from dma_opt.control.mpc import MPCSettings, MPCProblem, evaluate_plan, make_solver\n"
        "chain, load = default_chain(), ReturnSpringLoad()\n"
        "model = PredictionModel(chain, load, 0.01)"
    ),
    nbf.v4.new_markdown_cell(
        "## One solve\n"
        "From 0.095 m at rest, all motor units off, to the reference 0.090 m, horizon 10, dwell 3. "
        "The exact search (`make_solver('search', ...)`) returns the plan, the predicted states, "
        "the objective and a *proven* lower bound: the gap is certified, not estimated.  Building "
        "the solver computes its offline cut tables once (about a second)."
    ),
    nbf.v4.new_code_cell(
        "st = MPCSettings(horizon=10, min_dwell=3)\n"
        "solver = make_solver('search', model, st)\n"
        "problem = MPCProblem(model, st, 0.095, 0.0, (np.zeros(4, dtype=int),))\n"
        "res = solver.solve(problem)\n"
        "print(res.status, 'objective', round(res.objective, 6), 'bound', round(res.bound, 6),\n"
        "      'gap', f'{res.gap:.1e}', 'nodes', res.nodes, f'{res.solve_time_s*1e3:.1f} ms')\n"
        "for t, p in enumerate(res.plan):\n"
        "    print(t, p[0], f'x = {res.states[t+1, 0]*1e3:.3f} mm')"
    ),
    nbf.v4.new_markdown_cell(
        "The reference evaluator `evaluate_plan` (the definition every solver is checked against) "
        "prices the plan at the same objective.  The known optimum of this problem is 2.969669."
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
        "## How the search is fast\n"
        "A depth-first branch and bound over patterns per step, children ordered by a lower bound "
        "on the rest of the horizon.  The bound comes from a linear relaxation of the remaining "
        "steps in which each step's (length, force, level, position error) is only required to "
        "lie in the convex hull of what the patterns can do: it prices force in activation level "
        "and toggles.  Its value function is convex in the state, so affine cuts are computed "
        "offline on a grid and evaluated online for all children at once (numba).  The hull "
        "facets of the default actuator:"
    ),
    nbf.v4.new_code_cell(
        "from dma_opt.control.mpc.bounds import chain_hull\n"
        "h = chain_hull(chain, chain_patterns(chain), load, 0, st.x_min, st.x_max, True)\n"
        "ha = chain_hull(chain, chain_patterns(chain), load, 0, st.x_min, st.x_max, True,\n"
        "                error=('l1', 0.090, 0.090))\n"
        "print(len(h.b), 'facets over (x, F, level);', len(ha.b), 'with the position error')\n"
        "print('cut tables:', {k: v.n_lp for k, v in solver._cut_tables.items()}, 'LPs')"
    ),
    nbf.v4.new_markdown_cell(
        "## Closed loop on the exact plant\n"
        "`HybridMPC` follows the controller protocol.  It estimates a constant disturbance "
        "(offset-free), compensates the solenoid delay by predicting two steps ahead with the "
        "commands in flight, tracks the dwell, warm-starts each solve from the previous plan, and "
        "derates the holding force by 10 % so the real plant never pulls out.  Here with a "
        "+0.5 N disturbance, next to the paper's Method II baseline on the same plant."
    ),
    nbf.v4.new_code_cell(
        "from dma_opt.control.metrics import trajectory_metrics\n"
        "from dma_opt.control.records import solve_stats\n"
        "from dma_opt.studies.mpc_study import SCENARIOS, run_scenario\n"
        "from dma_opt.studies.paper_baseline import SCENARIOS as BASE, run_scenario as run_base\n"
        "sc = next(s for s in SCENARIOS if s.name == 'return_dist+0.5')\n"
        "traj, ctl = run_scenario(sc, t_final=1.5)\n"
        "btraj, _ = run_base(next(b for b in BASE if b.name == sc.baselines[0]), t_final=1.5)\n"
        "m = trajectory_metrics(traj, sc.reference, window=0.5)\n"
        "mb = trajectory_metrics(btraj, sc.reference, window=0.5)\n"
        "print(f'MPC      offset {m.offset*1e3:+.3f} mm, radius {m.position_radius*1e3:.3f} mm, '\n"
        "      f'pull-outs {m.pullouts}, estimate d = {ctl.records[-1].d_hat:+.3f} N')\n"
        "print(f'baseline offset {mb.offset*1e3:+.3f} mm, radius {mb.position_radius*1e3:.3f} mm')\n"
        "print(solve_stats(ctl.records))"
    ),
    nbf.v4.new_code_cell(
        "fig, axs = plt.subplots(1, 2, figsize=(11, 4))\n"
        "axs[0].plot(btraj.x*1e3, btraj.v*1e3, lw=0.7, label='baseline (Method II)')\n"
        "axs[0].plot(traj.x*1e3, traj.v*1e3, lw=0.9, label='hybrid MPC')\n"
        "axs[0].plot([sc.reference*1e3], [0], 'r+', ms=12, mew=2)\n"
        "axs[0].set_xlabel('x (mm)'); axs[0].set_ylabel('v (mm/s)'); axs[0].legend()\n"
        "t = ctl.records.column('t')\n"
        "axs[1].semilogy(t, ctl.records.column('solve_time_s') * 1e3, '.', ms=3)\n"
        "axs[1].set_xlabel('time (s)'); axs[1].set_ylabel('solve time per step (ms)')\n"
        "fig.tight_layout()"
    ),
    nbf.v4.new_markdown_cell(
        "## Deadline mode and failures\n"
        "With `time_limit` the solver stops and returns its best plan with the proven gap; with no "
        "plan at all the controller falls back to the Method II quantizer and records it.  After "
        "a failure, `set_chains` re-plans with the motor units that are left.  The full study "
        "(Figures 10, 12 and 15, solve-time tables) is `python -m dma_opt.studies.make_results "
        "mpc_study`; the per-step benchmark is `benchmarks/bench_mpc.py`."
    ),
    nbf.v4.new_code_cell(
        "from dma_opt.model import Chain, UnitParams\n"
        "broken = Chain([UnitParams(failed=(True,)*3 + (False,)*3)] + [UnitParams()]*3)\n"
        "ctl.set_chains(broken)\n"
        "print('patterns left:', len(ctl.solver.tables.patterns[0]), 'of 210 ->',\n"
        "      'unit 0 at most', ctl.solver.tables.patterns[0][:, 0].max(), 'motor units')"
    ),
]

nb = nbf.v4.new_notebook()
nb["cells"] = cells
nb["metadata"]["kernelspec"] = {"display_name": "Python 3", "language": "python", "name": "python3"}
out = Path(__file__).with_name("04_mpc.ipynb")
nbf.write(nb, out)
print(f"wrote {out}")
