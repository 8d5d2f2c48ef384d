"""Regenerate results/design/: the worked designs and the worked fit, through the command line.

    python results/design/regenerate.py        (from the repository root)

Each spec in ``specs/`` is run with ``dma-opt design SPEC --out results/design/NAME``.  The
worked fit synthesises Figure 17-like data: the paper's two level-8 patterns ([4 0 1 3] and
[6 2 0 0]) and four more, each swept with four different choices of which motor units are on
(the paper's Section 4 protocol), on a "built" actuator whose lobes differ by up to 5 % (seeded),
with 5 mN noise, every sweep stopping where the pattern pulls out; then ``dma-opt fit --per-lobe``
and a comparison of the fitted lobe stiffnesses with the truth.
"""

from __future__ import annotations

import csv
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT / "src"))

from dma_opt.config import load_config
from dma_opt.design import synthesize
from dma_opt.io import write_text_atomic
from dma_opt.model import Chain, UnitParams

SPECS = ("critical_level8", "stiffness_range", "stiffness_range_full", "robust_level8", "fewest_motor_units", "stiffness_curve",
         "level_envelope")


def run(*args: str) -> str:
    env_cmd = [sys.executable, "-m", "dma_opt", *args]
    proc = subprocess.run(env_cmd, capture_output=True, text=True, check=False, cwd=ROOT,
                          env={"PYTHONPATH": str(ROOT / "src"), "MPLBACKEND": "Agg", "PATH": ""})
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed: {proc.stderr}")
    return proc.stdout


def worked_fit() -> None:
    out = HERE / "fit"
    out.mkdir(exist_ok=True)
    rng = np.random.default_rng(17)
    k_true = 105.0 * (1.0 + 0.05 * rng.uniform(-1, 1, (4, 6)))
    units = [UnitParams(stiffness=tuple(k_true[i]), rest_active=0.019, rest_inactive=0.023) for i in range(4)]
    chain = Chain(units)
    patterns = [[4, 0, 1, 3], [6, 2, 0, 0], [3, 3, 1, 1], [2, 2, 2, 2], [5, 1, 2, 0], [1, 4, 0, 3]]
    masks = []
    for p in patterns:
        for _ in range(4):  # four motor-unit choices per pattern
            m = np.zeros((4, 6), dtype=bool)
            for i, c in enumerate(p):
                m[i, rng.choice(6, c, replace=False)] = True
            masks.append(m)
    data = synthesize(chain, [], np.linspace(0.078, 0.100, 45), noise=0.005, seed=3, masks=masks)
    with open(out / "data.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=["length_m", "force_N", "pattern", "mask", "repeat"])
        w.writeheader()
        for n in range(data.n_points):
            m = data.masks[n]
            w.writerow({"length_m": f"{data.length[n]:.6f}", "force_N": f"{data.force[n]:.6f}",
                        "pattern": ",".join(str(int(v)) for v in m.sum(axis=1)),
                        "mask": ";".join("".join(str(j) for j in np.flatnonzero(u)) for u in m),
                        "repeat": str(_choice_index(masks, m))})  # which motor-unit choice
    run("fit", "results/design/fit/data.csv", "--out", "results/design/fit/params.toml", "--per-lobe")
    fitted = load_config(out / "params.toml").chain()
    report = (out / "params_report.md").read_text()
    lines = ["# Worked fit: recovery of the lobe stiffnesses", "",
             ("Truth: lobe stiffness 105 N/m x (1 + 0.05 u), u uniform in [-1, 1] (seed 17); "
              "rest lengths 19 / 23 mm; 24 sweeps (6 patterns x 4 motor-unit choices), 5 mN noise, "
              "each sweep stopped at its pull-out length. Fitted with `dma-opt fit --per-lobe`."), "",
             "| unit | lobe | true (N/m) | fitted (N/m) | std. error | within 95 % interval |",
             "|---|---|---|---|---|---|"]
    inside = 0
    total = 0

    for i in range(4):
        for j in range(6):
            fk = float(fitted.units[i].k[j])
            m = re.search(rf"\| stiffness\[{i}\]\[{j}\] \| [^|]+\| ([^|]+)\| \[([^,]+), ([^\]]+)\]", report)
            if m:
                se, lo, hi = float(m.group(1)), float(m.group(2)), float(m.group(3))
                ok = lo <= k_true[i, j] <= hi
                inside += ok
                total += 1
                lines.append(f"| {i} | {j} | {k_true[i, j]:.3f} | {fk:.3f} | {se:.3g} | {'yes' if ok else 'no'} |")
            else:
                lines.append(f"| {i} | {j} | {k_true[i, j]:.3f} | {fk:.3f} | not identified | - |")
    lines += ["", (f"{inside} of {total} identified lobe stiffnesses lie within their 95 % intervals "
                   "(about 95 % expected)."), ""]
    write_text_atomic(out / "recovery.md", "\n".join(lines))


def _choice_index(masks: list, m: np.ndarray) -> int:
    for j, mm in enumerate(masks):
        if np.array_equal(mm, m):
            return j % 4
    return 0


def _clear_pre_manifest_output(folder: Path) -> None:
    """Remove the files of an output written before ``design --out`` wrote a manifest.json, so
    that the command (which replaces only an earlier dma_opt output, a folder with a manifest)
    accepts the folder; anything else in it is left, and the command then refuses the folder."""
    if not folder.is_dir() or (folder / "manifest.json").is_file():
        return
    for f in folder.iterdir():
        if f.is_file() and (f.name in ("design.toml", "report.md", "summary.json") or f.suffix == ".png"):
            f.unlink()


def main() -> int:
    for name in SPECS:
        print(f"design {name}", flush=True)
        _clear_pre_manifest_output(HERE / name)
        run("design", f"results/design/specs/{name}.toml", "--out", f"results/design/{name}")
    print("fit", flush=True)
    worked_fit()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
