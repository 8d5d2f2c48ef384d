"""Build notebooks/02_simulation.ipynb (run: python notebooks/build_02_simulation.py)."""

from pathlib import Path

import nbformat as nbf

cells = [
    nbf.v4.new_markdown_cell(
        "# 02 · Simulating a DMA-driven load exactly\n\n"
        "`dma_opt.sim` moves a mass on the actuator's piecewise-linear force law. Between events "
        "(a unit changes class, the chain goes slack or taut, a pattern switch completes, a motor "
        "unit is pulled out) the motion is a harmonic oscillator in closed form, and every event "
        "is located to machine precision. Pick patterns and a switching law below and look at the "
        "phase portrait; the vertical lines are the critical lengths (Class II to III), the slack "
        "lengths (dotted) and the ultimate lengths where pull-out happens (red dashed).\n\n"
        "Set-up of the paper's simulations (paper Sec. 3.2): two units of six motor units, a 0.5 kg "
        "mass and a 20 N/m return spring unloaded at the slack length 38 mm (assumed values)."
    ),
    nbf.v4.new_code_cell(
        "import numpy as np\n"
        "from dma_opt.model import Chain, UnitParams\n"
        "from dma_opt.model.loads import ReturnSpringLoad, AntagonisticLoad\n"
        "from dma_opt.sim import (simulate, run_closed_loop, TimeSwitch,\n"
        "                         PositionSwitch, VelocitySwitch, FunctionLaw, static_equilibrium)\n"
        "from dma_opt.studies.sim_plots import phase_portrait, time_plot\n"
        "chain = Chain(UnitParams(), n_units=2)\n"
        "load = ReturnSpringLoad(mass=0.5, return_stiffness=20.0, return_length=0.038)\n"
        "chain.critical_lengths([4, 2]), chain.ultimate_length([4, 2])"
    ),
    nbf.v4.new_markdown_cell(
        "## Natural response of one pattern\n"
        "Change `pattern`, `x0`, `v0`. Left of 38 mm the chain is slack (Class Zero): only the "
        "return spring acts, so that half of the orbit is a wide soft ellipse; right of it the "
        "chain hardens at each critical length: the paper's 'D' shape."
    ),
    nbf.v4.new_code_cell(
        "pattern, x0, v0 = [4, 2], 0.020, 0.0\n"
        "tr = simulate(chain, load, pattern, x0, v0, t_final=3.0, sample_dt=0.001)\n"
        "print(tr.events_frame().kind.value_counts().to_dict())\n"
        "phase_portrait([(tr, f'{pattern}')], origin=0.038, title='natural response');"
    ),
    nbf.v4.new_markdown_cell(
        "Energy is conserved to rounding with a constant pattern and no damping, and the "
        "trajectory table has everything: unit classes, forces, stored energies, the ledger."
    ),
    nbf.v4.new_code_cell(
        "e = tr.total_energy()\n"
        "print('relative energy drift', np.abs(e - e[0]).max() / e[0])\n"
        "assert np.abs(e - e[0]).max() <= 1e-10 * e[0]\n"
        "tr.to_frame()[['t', 'x', 'v', 'classes_A', 'force_A', 'energy_total']].head()"
    ),
    nbf.v4.new_markdown_cell(
        "## Switching laws\n"
        "A law is a controller (`reset()`, `step(measurement) -> pattern`) sampled every control "
        "period; the solenoids then need `switch_on_time` / `switch_off_time` (30 / 15 ms by "
        "default). `ideal` below is the paper's instant switching."
    ),
    nbf.v4.new_code_cell(
        "ideal = dict(control_period=0.001, switch_on_time=0.0, switch_off_time=0.0)\n"
        "realistic = dict(control_period=0.01, switch_on_time=0.030, switch_off_time=0.015)\n"
        "laws = {\n"
        "    'time': TimeSwitch([1.5], [[5, 1], [3, 3]]),\n"
        "    'position': PositionSwitch(0.038, left=[5, 1], right=[3, 3]),\n"
        "    'velocity': VelocitySwitch(extending=[3, 3], retracting=[5, 1]),\n"
        "}\n"
        "law = 'velocity'   # try 'time' or 'position'\n"
        "x0 = 0.0235\n"
        "a = run_closed_loop(chain, load, laws[law], x0, 0.0, 4.0, initial_pattern=[3, 3],\n"
        "                    sample_dt=0.001, **ideal)\n"
        "b = run_closed_loop(chain, load, laws[law], x0, 0.0, 4.0, initial_pattern=[3, 3],\n"
        "                    sample_dt=0.001, **realistic)\n"
        "phase_portrait([(a, 'ideal'), (b, 'realistic')], origin=0.038, title=law + ' switching');"
    ),
    nbf.v4.new_markdown_cell(
        "Velocity switching (extend with the stiffer [3 3], retract with the softer [5 1]) "
        "removes `(K_s - K_w) A^2 / 2` at each right turning point and costs nothing at the left "
        "one, where the chain is slack: the energy falls by `(k_r + K_w) / (k_r + K_s) = 0.6056` "
        "per cycle, like a damper with damping ratio 0.040. The ledger shows where it goes."
    ),
    nbf.v4.new_code_cell(
        "from dma_opt.studies.paper_sim import cycle_energies, predicted_ratio\n"
        "_, ec, _ = cycle_energies(a)\n"
        "print('energy ratio per cycle (ideal):', np.round(ec[1:] / ec[:-1], 4))\n"
        "print('hand formula:', round(predicted_ratio(), 4))\n"
        "time_plot(a, title='velocity switching: position, pattern, energy');"
    ),
    nbf.v4.new_markdown_cell(
        "## Your own law\n"
        "Any function of the measurement. Here: the stiff pattern only while moving outwards "
        "beyond 40 mm. The per-step record (`steps_frame`) keeps what was commanded and what the "
        "solenoids had, step by step."
    ),
    nbf.v4.new_code_cell(
        "def my_law(m):\n"
        "    return [3, 3] if (m.velocity > 0 and m.position > 0.040) else [5, 1]\n"
        "c = run_closed_loop(chain, load, FunctionLaw(my_law), x0, 0.0, 3.0, sample_dt=0.001,\n"
        "                    **realistic)\n"
        "print(c.events_frame().kind.value_counts().to_dict())\n"
        "c.steps_frame().head()"
    ),
    nbf.v4.new_markdown_cell(
        "## Pull-out\n"
        "Beyond a pattern's ultimate length an active lobe exceeds its holding force (0.5 N): "
        "the simulator records the event at exactly that length, drops the motor units to "
        "inactive and carries on with the softer pattern."
    ),
    nbf.v4.new_code_cell(
        "d = simulate(chain, load, [4, 2], 0.010, 0.0, 2.0, sample_dt=0.001)\n"
        "ev = d.events_of('pullout')[0]\n"
        "print(ev.t, ev.x, chain.ultimate_length([4, 2]), ev.detail['motor_units'])\n"
        "assert ev.x == chain.ultimate_length([4, 2])\n"
        "phase_portrait([(d, '[4, 2] with a pull-out')], origin=0.038);"
    ),
    nbf.v4.new_markdown_cell(
        "## Antagonistic pair\n"
        "Two chains between fixtures `D` apart: no Class Zero region in the middle, because one "
        "chain or the other always pulls."
    ),
    nbf.v4.new_code_cell(
        "ant = AntagonisticLoad(mass=0.5, fixture_distance=0.088)\n"
        "pats = ([3, 3], [2, 2])\n"
        "xe = static_equilibrium((chain, chain), ant, pats)\n"
        "f = simulate((chain, chain), ant, pats, xe + 0.003, 0.0, 2.0, sample_dt=0.001)\n"
        "print('equilibrium', xe, 'events', f.events_frame().kind.value_counts().to_dict())\n"
        "phase_portrait([(f, 'antagonistic [3 3] / [2 2]')], origin=xe);"
    ),
    nbf.v4.new_markdown_cell(
        "The cross is a pull-out of chain **B**, not A: B's length is `D - x`, so it stretches as "
        "the load moves left, and with `[2 2]` it reaches its ultimate length "
        "(`chain.ultimate_length([2, 2])` = 47.5 mm) at `x = D - 47.5 mm` = 40.5 mm, 2.3 mm left "
        "of the equilibrium. The dashed limits drawn are chain A's (at `x`); B's lie mirrored "
        "about `D / 2`. Its motor units drop out, A alone pulls the load back, and the pair then "
        "oscillates about the equilibrium of `[3 3]` against B's passive lobes."
    ),
    nbf.v4.new_markdown_cell(
        '## What to try next\n- Another switching law: `PositionSwitch(0.090, A, B)` or `FunctionLaw(lambda m: ...)` from\n  `dma_opt.sim`; any object with `reset()` and `step(measurement)` is a controller.\n- The antagonistic pair: `dma_opt.model.loads.AntagonisticLoad` with `(chain_A, chain_B)` and\n  pattern pairs.\n- The same from the shell: `dma-opt simulate --pattern 3,3,3,3 --x0 0.095 --t-final 5\n  --switch velocity:3,3,3,3/5,1,0,0 --out out/vs` writes the tables and the figures.\n- Wrap a closed-loop run in `dma_opt.loop.closed_loop(controller, config, x0=..., t_final=...)`\n  to get one result with `.to_frame()`, `.plot()` and `.save()`; notebook 03 adds feedback.'
    ),
]

nb = nbf.v4.new_notebook()
nb.cells = cells
nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
out = Path(__file__).with_name("02_simulation.ipynb")
nbf.write(nb, out)
print(out)
