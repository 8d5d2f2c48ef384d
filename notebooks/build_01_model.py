"""Build notebooks/01_model.ipynb (run: python notebooks/build_01_model.py)."""

from pathlib import Path

import nbformat as nbf

cells = [
    nbf.v4.new_markdown_cell(
        "# 01 · The exact actuator model\n\n"
        "A discrete muscle-like actuator (DMA) is a chain of actuation units in series. Each unit "
        "holds N on/off motor units (solenoids), each driving a tension-only spring lobe that rests at "
        "`l_a` while its motor unit is on and against a mechanical stop at `l_o` while it is off. "
        "The activation pattern (how many motor units are on in each unit) sets a piecewise-linear, "
        "length-hardening force law. This notebook walks through `dma_opt.model` on the default "
        "actuator (four units of six motor units; the values are assumptions, see `docs/actuator.md`)."
    ),
    nbf.v4.new_code_cell(
        "import numpy as np\n"
        "from dma_opt.model import default_chain, enumerate_patterns, UnitClass, UnitParams, Chain\n"
        "chain = default_chain()\n"
        "chain"
    ),
    nbf.v4.new_markdown_cell(
        "## Force, stiffness, unit lengths and classes\n"
        "Everything is exact: each pattern is compiled once into its piecewise-linear table "
        "(breakpoints where a unit changes class), then evaluated by broadcasting."
    ),
    nbf.v4.new_code_cell(
        "p = [4, 0, 1, 3]\n"
        "L = 0.090\n"
        "print('force      ', chain.force(L, p), 'N')\n"
        "print('stiffness  ', chain.stiffness(L, p), 'N/m')\n"
        "print('unit length', chain.unit_lengths(L, p))\n"
        "print('classes    ', [UnitClass(c).name for c in chain.unit_classes(L, p)])\n"
        "print('critical   ', chain.critical_lengths(p))\n"
        "print('ultimate   ', chain.ultimate_length(p))"
    ),
    nbf.v4.new_markdown_cell(
        "Hand check: at the slack length 0.080 m the units with 4, 0, 1, 3 active motor units have "
        "stiffness 420, 630, 105 and 315 N/m, in series 60 N/m. The unit with one active motor unit "
        "reaches its stops at force `1 · 105 · 0.004 = 0.42 N`, the critical length 0.087 m."
    ),
    nbf.v4.new_code_cell(
        "tab = chain.table(p)\n"
        "assert abs(tab.slack_length[0] - 0.080) < 1e-15\n"
        "assert abs(chain.stiffness(0.0805, p) - 60.0) < 1e-9\n"
        "assert abs(chain.critical_lengths(p)[0] - 0.087) < 1e-15\n"
        "list(zip(tab.breaks_length[0], tab.breaks_force[0], tab.slopes[0]))"
    ),
    nbf.v4.new_markdown_cell("## The paper's Figure 17 patterns, model side"),
    nbf.v4.new_code_cell(
        "%matplotlib inline\n"
        "from dma_opt.plots import force_length_figure\n"
        "fig = force_length_figure(chain, np.array([[4, 0, 1, 3], [6, 2, 0, 0]]), classes=True)"
    ),
    nbf.v4.new_markdown_cell(
        "## 210 patterns\n"
        "Identical units commute, so the force law depends on the multiset of counts: "
        "C(N+P, P) = 210 patterns. The paper's Eqs. 2-3 give 126: they count the patterns in which "
        "every unit has at least one active motor unit, and the paper says 210 \"if 0 is included\". "
        "Batched evaluation of all "
        "of them over many lengths is one call."
    ),
    nbf.v4.new_code_cell(
        "pats = enumerate_patterns(6, 4)\n"
        "lengths = np.linspace(0.076, 0.100, 1000)\n"
        "F = chain.table(pats).force(lengths)   # shape (210, 1000)\n"
        "print(pats.shape, F.shape, len(enumerate_patterns(6, 4, level=8)), 'patterns at level 8')"
    ),
    nbf.v4.new_markdown_cell(
        "## Real units: manufacturing variation and failed motor units\n"
        "Each lobe may have its own stiffness and rest lengths; a failed motor unit can never be on "
        "(its lobe rests on its stop). Counts then activate the first healthy motor units."
    ),
    nbf.v4.new_code_cell(
        "rng = np.random.default_rng(0)\n"
        "worn = UnitParams(stiffness=105 * (1 + 0.05 * rng.standard_normal(6)),\n"
        "                  failed=(False, True, False, False, False, False))\n"
        "hetero = Chain([UnitParams(), worn, UnitParams(), UnitParams()])\n"
        "print(hetero.force(0.090, [4, 5, 1, 3]), 'N;  at most', hetero.n_healthy, 'healthy')\n"
        "try:\n"
        "    hetero.force(0.090, [4, 6, 1, 3])\n"
        "except ValueError as exc:\n"
        "    print('error:', exc)"
    ),
    nbf.v4.new_markdown_cell(
        "## What to try next\n- Change the actuator: `UnitParams(n_motor_units=4, stiffness=80.0)`, `Chain(..., n_units=6)`,\n  or write a TOML file and load it with `dma_opt.config.load_config(path)`\n  (`dma-opt config show` prints the default one to start from).\n- Find the level-8 pattern that hardens latest: `dma-opt patterns --level 8`.\n- Draw any pattern's force law from the shell:\n  `dma-opt plot force-length --pattern 6,2,0,0 --pattern 3,2,2,1 --classes --out fl.png`.\n- Read `docs/actuator.md` for the derivation and the places where the model departs from the\n  paper; notebook 02 puts a mass on the chain."
    ),
]
nb = nbf.v4.new_notebook(cells=cells, metadata={"kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"}})
nbf.write(nb, Path(__file__).with_name("01_model.ipynb"))
