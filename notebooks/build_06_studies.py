"""Build notebooks/06_studies.ipynb (run: python notebooks/build_06_studies.py)."""

from pathlib import Path

import nbformat as nbf

cells = [
    nbf.v4.new_markdown_cell(
        "# 06 · Studies: sweeps of actuators, scenarios and controllers\n\n"
        "A study is one TOML spec: a base configuration, axes over any configuration value or "
        "scenario field, scenarios, controllers and repeats.  `run_study` runs every run (here in "
        "this process; `engine='local'` uses a process pool, `engine='dask'` a Dask cluster, with "
        "the same results bit for bit) into a Parquet store that a second call resumes.  This "
        "notebook runs a small study of the baseline's toggle dead band against lobe spread, "
        "loads the store with pandas and plots it.  See `docs/studies.md` for the whole format."
    ),
    nbf.v4.new_code_cell(
        "import tempfile\n"
        "from pathlib import Path\n"
        "import pandas as pd\n"
        "import matplotlib.pyplot as plt\n"
        "from dma_opt.studies.spec import spec_from_dict\n"
        "from dma_opt.studies.engine import run_study\n"
        "from dma_opt.studies.store import load_runs, load_steps\n"
        "spec = spec_from_dict({\n"
        "    'study': {'name': 'deadband', 'seed': 1, 'repeats': 3, 't_final': 2.0,\n"
        "              'window': 0.5},\n"
        "    'axes': [{'key': 'scenario.stiffness_spread', 'values': [0.0, 0.05, 0.10]}],\n"
        "    'scenarios': [{'name': 'step', 'x0': 0.095, 'reference': 0.090}],\n"
        "    'controllers': [\n"
        "        {'name': 'paper rule', 'type': 'baseline'},\n"
        "        {'name': 'dead band 50 mN', 'type': 'baseline', 'settings': {'tie_tol': 0.05}},\n"
        "    ],\n"
        "})\n"
        "print(spec.n_runs, 'runs:', spec.n_points, 'spreads x', len(spec.controllers),\n"
        "      'controllers x', spec.repeats, 'repeats')"
    ),
    nbf.v4.new_markdown_cell(
        "Every run's seed comes from its identity (study seed, axis point, scenario, repeat), "
        "not from the order, and both controllers meet the same spread draw at the same point.  "
        "Bad input is caught before anything runs, naming the key:"
    ),
    nbf.v4.new_code_cell(
        "from dma_opt.errors import ConfigError\n"
        "try:\n"
        "    spec_from_dict({'study': {'name': 'x'}, 'axes': [{'key': 'unit.stifness', "
        "'values': [1.0]}],\n"
        "                    'scenarios': [{'name': 's'}], 'controllers': [{'name': 'b', "
        "'type': 'baseline'}]})\n"
        "except ConfigError as e:\n"
        "    print(e)"
    ),
    nbf.v4.new_code_cell(
        "store = Path(tempfile.mkdtemp()) / 'deadband'\n"
        "out = run_study(spec, store, engine='serial', progress=False)\n"
        "print(out.n_run, 'runs now,', out.n_failed, 'failed')\n"
        "again = run_study(spec, store, engine='serial', progress=False)\n"
        "print('second call:', again.n_run, 'runs,', again.n_skipped, 'skipped as finished')\n"
        "assert again.n_run == 0 and again.n_skipped == spec.n_runs"
    ),
    nbf.v4.new_markdown_cell(
        "## The store, with pandas\n"
        "`runs.parquet` has one row per run: the swept values, the controller, scenario, repeat "
        "and seed, every closed-loop metric, the per-step solve statistics and the status.  The "
        "per-step tables are a partitioned dataset under `steps/`."
    ),
    nbf.v4.new_code_cell(
        "df = pd.read_parquet(store / 'runs.parquet')\n"
        "df[['controller', 'scenario.stiffness_spread', 'repeat', 'radius', 'toggles_per_second',"
        "\n    'coil_on_time', 'status']].head(6)"
    ),
    nbf.v4.new_code_cell(
        "summary = (df.groupby(['controller', 'scenario.stiffness_spread'])\n"
        "             [['radius', 'toggles_per_second']].agg(['mean', 'std']))\n"
        "summary"
    ),
    nbf.v4.new_code_cell(
        "fig, axs = plt.subplots(1, 2, figsize=(10, 3.5))\n"
        "for name, g in df.groupby('controller'):\n"
        "    s = g.groupby('scenario.stiffness_spread')\n"
        "    axs[0].errorbar(s.radius.mean().index, s.radius.mean() * 1e3,\n"
        "                    yerr=s.radius.std() * 1e3, marker='o', capsize=3, label=name)\n"
        "    axs[1].errorbar(s.toggles_per_second.mean().index, s.toggles_per_second.mean(),\n"
        "                    yerr=s.toggles_per_second.std(), marker='o', capsize=3, label=name)\n"
        "axs[0].set_ylabel('phase-plane radius (mm)')\n"
        "axs[1].set_ylabel('toggles per second')\n"
        "for ax in axs:\n"
        "    ax.set_xlabel('lobe stiffness spread (relative std)')\n"
        "    ax.grid(alpha=0.3)\n"
        "axs[0].legend()\n"
        "fig.tight_layout()"
    ),
    nbf.v4.new_markdown_cell(
        "One run's per-step table: the commanded level against time (the dead band's runs "
        "switch far less)."
    ),
    nbf.v4.new_code_cell(
        "fig, ax = plt.subplots(figsize=(8, 3))\n"
        "for name, g in df[df['scenario.stiffness_spread'] == 0.05].groupby('controller'):\n"
        "    st = load_steps(store, g.run_id.iloc[0])\n"
        "    ax.step(st.t, st.level, where='post', label=name, lw=0.8)\n"
        "ax.set_xlabel('time (s)')\n"
        "ax.set_ylabel('commanded level')\n"
        "ax.legend()\n"
        "ax.grid(alpha=0.3)"
    ),
    nbf.v4.new_markdown_cell(
        "`write_report(store)` (or `dma-opt study report DIR`) writes the tables and figures a "
        "reader looks at: metric against each axis with the spread over seeds, heat maps over "
        "two axes, Pareto fronts per controller."
    ),
    nbf.v4.new_code_cell(
        "from dma_opt.studies.report import write_report\n"
        "files = write_report(store)\n"
        "print([f.name for f in files])\n"
        "print((store / 'report' / 'report.md').read_text()[:900])"
    ),
]

nb = nbf.v4.new_notebook()
nb["cells"] = cells
nb["metadata"]["kernelspec"] = {"display_name": "Python 3", "language": "python", "name": "python3"}
out = Path(__file__).with_name("06_studies.ipynb")
nbf.write(nb, out)
print(f"wrote {out}")
