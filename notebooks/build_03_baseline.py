"""Build notebooks/03_baseline.ipynb (run: python notebooks/build_03_baseline.py)."""

from pathlib import Path

import nbformat as nbf

cells = [
    nbf.v4.new_markdown_cell(
        "# 03 · The paper's baseline controller: SEA observer, state feedback, quantization\n\n"
        "Fuller & Schultz (Sec. 3.3) control the discrete actuator as if it were a series elastic "
        "actuator (SEA): a motor (position source), a spring of the actuator's nominal stiffness "
        "and the load mass. A Luenberger observer reconstructs position and velocity from the "
        "position alone, a full-state feedback law asks for a force, and a quantizer turns that "
        "force into an activation pattern: Method I scales force, length and level linearly, "
        "Method II looks the nearest force up in a table of all 210 patterns. Here you can move "
        "the poles and watch the closed loop on the exact plant (solenoid delays, pull-out)."
    ),
    nbf.v4.new_code_cell(
        "import numpy as np\n"
        "import matplotlib.pyplot as plt\n"
        "from dma_opt.model import default_chain\n"
        "from dma_opt.model.loads import ReturnSpringLoad, AntagonisticLoad\n"
        "from dma_opt.control.sea import SEAModel, dma_points, linear_pair_points, "
        "stiffness_controllability\n"
        "from dma_opt.control.baseline import BaselineController, BaselineSettings\n"
        "from dma_opt.control.quantize import LookupTable\n"
        "from dma_opt.control.metrics import trajectory_metrics\n"
        "from dma_opt.sim.closed_loop import run_closed_loop\n"
        "chain = default_chain()\n"
        "load = ReturnSpringLoad()\n"
        "table = LookupTable.build(chain)   # 210 patterns x 1000 lengths, built once\n"
        "sea = SEAModel.from_load(chain, load)\n"
        "print('nominal stiffness', round(sea.actuator_stiffness, 2), 'N/m; ranks', sea.ranks())"
    ),
    nbf.v4.new_markdown_cell(
        "## Tune the poles\n"
        "Continuous-time poles in rad/s (mapped to `z = exp(s dt)` at the 10 ms period). The SEA's "
        "own natural frequency is printed above; the observer should be a few times faster than "
        "the controller. Change the numbers and re-run."
    ),
    nbf.v4.new_code_cell(
        "controller_poles = (-16 + 12j, -16 - 12j)\n"
        "observer_poles = (-60.0, -70.0)\n"
        "method = 'II'          # or 'I'\n"
        "disturbance = 0.0      # N; try -1.5 (the 90 mm reference would need the chain to push; the Fig. 12 findings in results/README.md say what happens)\n"
        "settings = BaselineSettings(method=method, reference=0.090,\n"
        "                            controller_poles=controller_poles, observer_poles=observer_poles)\n"
        "ctl = BaselineController(chain, load, settings, tables=table)\n"
        "print(ctl.design.to_dict())\n"
        "traj = run_closed_loop(chain, load, ctl, 0.095, 0.0, 2.0, disturbance=disturbance,\n"
        "                       sample_dt=1e-3)\n"
        "m = trajectory_metrics(traj, 0.090)\n"
        "{k: round(v, 5) if isinstance(v, float) else v for k, v in m.to_dict().items()}"
    ),
    nbf.v4.new_code_cell(
        "h = ctl.history()\n"
        "fig, ax = plt.subplots(1, 2, figsize=(11, 4))\n"
        "ax[0].plot(traj.x * 1e3, traj.v * 1e3, lw=0.8, label='true')\n"
        "ax[0].plot(h['x_hat'] * 1e3, h['v_hat'] * 1e3, '.', ms=2, label='observer')\n"
        "ax[0].plot([90], [0], 'r+', ms=10, mew=2)\n"
        "ax[0].set_xlabel('x (mm)'); ax[0].set_ylabel('v (mm/s)'); ax[0].legend()\n"
        "ax[1].step(h['t'], h['command'], where='post', label='force asked')\n"
        "ax[1].step(h['t'], h['force'], where='post', label='force of the chosen pattern')\n"
        "ax[1].set_xlabel('t (s)'); ax[1].set_ylabel('net actuator force on the mass (N)')\n"
        "ax[1].legend()\n"
        "fig.tight_layout()"
    ),
    nbf.v4.new_markdown_cell(
        "## Why the antagonistic pair helps, as a rank\n"
        "Two linear springs give `F = -2 k x + k (x0A + x0B)`: the stiffness `-dF/dx = 2k` does not "
        "depend on the motor positions, so adding the stiffness to the state leaves the "
        "controllability matrix at rank 2 of 3. The muscle-like pair reaches many stiffnesses at the "
        "same length (rank 3). With the return spring in Class Zero nothing acts at all (rank 0)."
    ),
    nbf.v4.new_code_cell(
        "lin = stiffness_controllability(linear_pair_points(0.095, 157.5, np.linspace(0.07, 0.09, 9),\n"
        "                                                  np.linspace(0.10, 0.12, 9)), mass=0.5)\n"
        "dma = stiffness_controllability(dma_points((chain, chain), AntagonisticLoad(), 0.095), 0.5)\n"
        "cz = stiffness_controllability(dma_points(chain, load, 0.074), 0.5)\n"
        "print('two linear springs:', lin.rank, ' DMA pair:', dma.rank, ' return spring in Class Zero:', cz.rank)\n"
        "pts = dma_points((chain, chain), AntagonisticLoad(), 0.095)\n"
        "plt.figure(figsize=(5, 3.5)); plt.plot(pts[:, 0], pts[:, 1], '.', ms=2)\n"
        "plt.xlabel('net force G (N)'); plt.ylabel('stiffness -dG/dx (N/m)')\n"
        "plt.title('achievable (force, stiffness) of the DMA pair at x = 95 mm');"
    ),
    nbf.v4.new_markdown_cell(
        '## What to try next\n- Method I against Method II: `BaselineSettings(method="I")`; add a disturbance state to the\n  observer with `estimate_disturbance=True` (not in the paper) and compare the offsets.\n- From the shell: `dma-opt baseline run --method II --disturbance -1.5 --out out/b` writes\n  metrics, steps and the figures; `dma-opt baseline design --json` prints the gains and poles.\n- Notebook 04 replaces the observer and quantizer by hybrid MPC on the same plant.'
    ),
]

nb = nbf.v4.new_notebook()
nb["cells"] = cells
nb["metadata"]["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
out = Path(__file__).with_name("03_baseline.ipynb")
nbf.write(nb, out)
print(f"wrote {out}")
