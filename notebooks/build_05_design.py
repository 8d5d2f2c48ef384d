"""Build notebooks/05_design.ipynb (run: python notebooks/build_05_design.py)."""

from pathlib import Path

import nbformat as nbf

cells = [
    nbf.v4.new_markdown_cell(
        "# 05 · Design an actuator, fit the built one, control it\n\n"
        "The paper (Fuller & Schultz, Sec. 2.3.5 and Fig. 17) shows that where a chain hardens, its "
        "*critical lengths*, is set by the pattern and the springs. Here we turn that around: choose "
        "one lobe stiffness per unit so that two level-8 patterns harden where we want, without "
        "pulling out below 90.5 mm. Then we pretend to build it (every lobe a little off), measure "
        "force against length as in the paper's Section 4, fit the model to the measurements, and "
        "run the paper's baseline controller on the fitted actuator. `docs/design.md` explains the "
        "methods."
    ),
    nbf.v4.new_code_cell(
        "import numpy as np\n"
        "import matplotlib.pyplot as plt\n"
        "from dma_opt.design import (spec_from_dict, optimize_design, certify_design, synthesize,\n"
        "                            fit_parameters, FitSettings)\n"
        "from dma_opt.model import Chain, UnitParams, default_chain\n"
        "spec = spec_from_dict({\n"
        "    'design': {'stiffness': 'per_unit', 'stiffness_bounds': [60.0, 200.0], 'starts': 4},\n"
        "    'critical': [{'pattern': [4, 0, 1, 3], 'targets': [0.0860, 0.0925, 0.0965]},\n"
        "                 {'pattern': [6, 2, 0, 0], 'targets': [0.0900]}],\n"
        "    'constraints': {'operating_max': 0.090, 'pullout_margin': 0.0005},\n"
        "}, 'notebook')\n"
        "result = certify_design(optimize_design(spec))\n"
        "c = result.certificate\n"
        "print('largest critical-length error', round(result.evaluation.objective, 6), 'mm')\n"
        "print('certificate:', c.kind, ' proven lower bound', round(c.lower_bound, 6), ' gap', f'{c.gap:.1e}')\n"
        "print('lobe stiffness per unit (N/m):', np.round(result.design.lobe_k[:, 0], 3))"
    ),
    nbf.v4.new_markdown_cell(
        "The design is re-checked with the exact model (`dma_opt.model.Chain`), and the certificate "
        "(interval branch and bound on monotone bounds, independent of the NLP) proves that no "
        "stiffness choice in the bounds does better than the printed lower bound. The table compares "
        "the critical lengths with the targets and with the default actuator (105 N/m everywhere)."
    ),
    nbf.v4.new_code_cell(
        "designed = result.design.chain()\n"
        "default = default_chain()\n"
        "for t in spec.critical:\n"
        "    p = list(t.pattern)\n"
        "    print(p, 'target', np.round(np.array(t.targets) * 1e3, 2),\n"
        "          ' designed', np.round(designed.critical_lengths(p) * 1e3, 2),\n"
        "          ' default', np.round(default.critical_lengths(p) * 1e3, 2),\n"
        "          ' pull-out at', round(designed.ultimate_length(p) * 1e3, 2), 'mm')\n"
        "L = np.linspace(0.080, 0.098, 600)\n"
        "fig, ax = plt.subplots(figsize=(7, 4))\n"
        "for p, col in (([4, 0, 1, 3], 'C0'), ([6, 2, 0, 0], 'C1')):\n"
        "    ax.plot(L * 1e3, designed.force(L, p), color=col, label=f'designed {p}')\n"
        "    ax.plot(L * 1e3, default.force(L, p), color=col, ls=':', label=f'default {p}')\n"
        "    ax.axvline(designed.ultimate_length(p) * 1e3, color=col, ls='--', lw=0.8)\n"
        "ax.axvspan(90, 90.5, color='r', alpha=0.1, label='pull-out margin')\n"
        "ax.set_xlabel('chain length (mm)'); ax.set_ylabel('force (N)'); ax.legend(fontsize=8);"
    ),
    nbf.v4.new_markdown_cell(
        "Every critical length ends up the same distance above its target: these targets cannot "
        "all be met by stiffness alone (with the rest lengths fixed only the stiffness *ratios* "
        "move the critical lengths), and the certificate proves that no choice within the bounds "
        "gets all of them closer. Freeing the strokes (`stroke_bounds` in the spec) gives the "
        "optimizer more to work with, but that problem is outside what the certificate covers, so "
        "its report would say `local`."
    ),
    nbf.v4.new_markdown_cell(
        "## Build it, measure it, fit it\n"
        "The built actuator's lobes differ from the design by up to 4 % (seeded). As in the paper's "
        "experiment each pattern is swept with four different choices of which motor units are on, "
        "the force is measured with 5 mN noise, and every sweep stops where the pattern pulls out. "
        "`fit_parameters` fits one stiffness and one stroke per unit and a shared active rest "
        "length to the exact chain law (scipy least squares with the exact Jacobian) and reports "
        "intervals and what the data cannot separate."
    ),
    nbf.v4.new_code_cell(
        "rng = np.random.default_rng(4)\n"
        "k_built = result.design.lobe_k * (1 + 0.04 * rng.uniform(-1, 1, (4, 6)))\n"
        "built = Chain([UnitParams(stiffness=tuple(k_built[i]), rest_active=0.019, rest_inactive=0.023)\n"
        "               for i in range(4)])\n"
        "masks = []\n"
        "for p in ([4, 0, 1, 3], [6, 2, 0, 0], [3, 3, 1, 1], [2, 2, 2, 2], [0, 0, 0, 0]):\n"
        "    for _ in range(4):\n"
        "        m = np.zeros((4, 6), dtype=bool)\n"
        "        for i, c in enumerate(p):\n"
        "            m[i, rng.choice(6, c, replace=False)] = True\n"
        "        masks.append(m)\n"
        "data = synthesize(built, [], np.linspace(0.078, 0.098, 40), noise=0.005, seed=2, masks=masks)\n"
        "fit = fit_parameters(data, list(designed.units))\n"
        "print(data.n_points, 'points; rms residual', round(fit.rms * 1e3, 2), 'mN; unidentified:', fit.unidentified or 'none')\n"
        "for name, v, lo, hi in zip(fit.names, fit.values, fit.ci_low, fit.ci_high):\n"
        "    print(f'{name:16s} {v:10.5g}   95 % [{lo:.5g}, {hi:.5g}]')\n"
        "print('built mean lobe stiffness per unit:', np.round(k_built.mean(axis=1), 3))"
    ),
    nbf.v4.new_markdown_cell(
        "A per-unit fit of lobes that differ within a unit is an approximation: the residual RMS is "
        "above the 5 mN noise. Because the sweeps switch different motor units on, the data also "
        "constrain every lobe (`per_lobe_stiffness=True`, the CLI's `dma-opt fit --per-lobe`): "
        "the true stiffnesses should fall inside their 95 % intervals about 23 times in 24, and "
        "a lobe the sweeps seldom stretch alone has a wide interval (the largest error below is "
        "such a lobe, with an interval six times the median width; the fit's report lists every "
        "interval):"
    ),
    nbf.v4.new_code_cell(
        "fit_lobe = fit_parameters(data, list(designed.units), FitSettings(per_lobe_stiffness=True))\n"
        "k_fit = fit_lobe.values[:24].reshape(4, 6)\n"
        "inside = (fit_lobe.ci_low[:24] <= k_built.ravel()) & (k_built.ravel() <= fit_lobe.ci_high[:24])\n"
        "print('rms residual', round(fit_lobe.rms * 1e3, 2), 'mN;', int(inside.sum()), 'of 24 true lobe stiffnesses inside their 95 % intervals')\n"
        "print('largest lobe error', round(float(np.max(np.abs(k_fit - k_built))), 3), 'N/m')\n"
        "r = fit_lobe.residuals\n"
        "plt.figure(figsize=(7, 2.8)); plt.plot(data.length * 1e3, r * 1e3, '.', ms=2)\n"
        "plt.xlabel('chain length (mm)'); plt.ylabel('residual (mN)');"
    ),
    nbf.v4.new_markdown_cell(
        "## Control the fitted actuator\n"
        "The fitted chain is a `Chain` like any other: the paper's baseline (SEA observer, state "
        "feedback, Method II quantizer) regulates the load on it. As the paper's rule has no "
        "disturbance estimate, it ends about 1 mm above the 90 mm reference (the printed final "
        "centre); notebooks 03 and 04 show the tuned baseline and the MPC, which hold the "
        "reference closer on the default actuator. From the shell the same "
        "chain is `params.toml` written by `dma-opt fit`, and `--config params.toml` works with "
        "every command (`baseline run`, `simulate`, `mpc step`, ...)."
    ),
    nbf.v4.new_code_cell(
        "from dma_opt.model.loads import ReturnSpringLoad\n"
        "from dma_opt.control.baseline import BaselineController, BaselineSettings\n"
        "from dma_opt.control.quantize import LookupTable\n"
        "from dma_opt.control.metrics import trajectory_metrics\n"
        "from dma_opt.sim.closed_loop import run_closed_loop\n"
        "chain = fit_lobe.chain()\n"
        "load = ReturnSpringLoad()\n"
        "ctl = BaselineController(chain, load, BaselineSettings(method='II', reference=0.090),\n"
        "                         tables=LookupTable.build(chain))\n"
        "traj = run_closed_loop(built, load, ctl, 0.095, 0.0, 2.0, sample_dt=1e-3)  # the *built* plant\n"
        "m = trajectory_metrics(traj, 0.090)\n"
        "print('final centre', round(m.final_centre * 1e3, 3), 'mm; limit cycle', round(m.limit_cycle_amplitude * 1e3, 3),\n"
        "      'mm; pull-outs', m.pullouts)\n"
        "plt.figure(figsize=(7, 3)); plt.plot(traj.t, traj.x * 1e3)\n"
        "plt.axhline(90, color='k', lw=0.8); plt.xlabel('t (s)'); plt.ylabel('x (mm)');"
    ),
    nbf.v4.new_markdown_cell(
        "## What to try next\n"
        "- A robust design: add `'robust': {'samples': 16, 'stiffness_spread': 0.05}` to the spec "
        "(worst case over sampled actuators; see `results/design/robust_level8/`).\n"
        "- The widest stiffness range at an operating length: a `stiffness_range` table "
        "(`results/design/stiffness_range/`), solved exactly by enumeration.\n"
        "- From the shell: `dma-opt design SPEC --out DIR` and `dma-opt fit DATA.csv --out params.toml`."
    ),
]

nb = nbf.v4.new_notebook()
nb["cells"] = cells
nb["metadata"]["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
out = Path(__file__).with_name("05_design.ipynb")
nbf.write(nb, out)
print(f"wrote {out}")
