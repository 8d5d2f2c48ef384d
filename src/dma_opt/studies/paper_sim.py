r"""Paper Figures 8a-d and 11 on the exact plant, plus what the paper only shows qualitatively.

Set-up (assumed; the paper gives no numbers): two units of six motor units with the defaults of
``docs/actuator.md`` (k = 105 N/m per lobe, l_a = 19 mm, l_o = 23 mm, F_hold = 0.5 N), mass
0.5 kg, return spring 20 N/m unloaded at x_r = 38 mm = 2 l_a, the slack length of every pattern
with at least one active motor unit per unit.  So the origin of the phase portraits (the rest
position) is the slack length: left of it the chain is slack (Class Zero, only the return spring
acts), as the paper describes for Fig. 8c.  All patterns have activation level 6 ([5 1], [4 2],
[3 3]), as in the paper.  Start at rest at the position from which the natural response of [4 2]
reaches 45.5 mm (past its critical length 44 mm, short of its ultimate length 45.9 mm) for
Fig. 8a, and from which [5 1] reaches 44.0 mm (short of its ultimate length 44.5 mm) for Figs.
8b-d and 11, so that no switch lands a pattern beyond its ultimate length.

"Ideal" switching: control period 1 ms, no solenoid delay (the paper's simulations).  "Realistic":
10 ms control period, 30 ms / 15 ms switch-on / switch-off (``docs/actuator.md`` defaults).

Energy per cycle under velocity switching (hand derivation, exact while both patterns stay in
Class II): extending with [3 3] (Class II stiffness K_s = 157.5 N/m) and retracting with [5 1]
(K_w = 87.5 N/m), both slack at x_r, the switch at the right turning point removes
``(K_s - K_w) A^2 / 2`` and the switch at the left turning point (chain slack) costs nothing, so
the stored energy at successive right turning points falls by the factor

.. math:: r = \frac{k_r + K_w}{k_r + K_s} = \frac{107.5}{177.5} = 0.6056,

the energy decay of a viscously damped oscillator with damping ratio
``zeta = delta / sqrt(4 pi^2 + delta^2)``, ``delta = -ln(r)/2`` (0.0398): damping with no damper.
Switching the other way round (extend soft, retract stiff) pumps energy in by ``1/r`` per cycle
until a pull-out.

Figure 11 (constant disturbance ``d = -0.1 N`` pushing into Class Zero): the disturbed rest
position of the spring alone, ``x_r + d/k_r = 33 mm``, is left of the slack length, where no
pattern can pull.  Velocity switching removes energy only while the chain is taut, so the motion
converges to the spring-only oscillation that just touches the slack length: a Class Zero limit
cycle of amplitude ``A = x_r - (x_r + d/k_r) = -d/k_r = 5 mm`` (ideal switching).  The approach
is slow (algebraic, not exponential): with ``u_n`` the overshoot of the n-th right turning point
past the slack length, the energy above the limit cycle is ``|d| u_n + (k_r + K_s) u_n^2 / 2``
and a cycle removes ``(K_s - K_w) u_n^2 / 2``, so ``u_{n+1}`` solves
``|d| u' + (k_r + K_s) u'^2 / 2 = |d| u_n + (k_r + K_w) u_n^2 / 2`` (exact while in Class II), and
for small overshoots ``u_n ~ 2 |d| / ((K_s - K_w) n)``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from dma_opt.io import write_json_atomic, write_text_atomic
from dma_opt.model import Chain, UnitParams
from dma_opt.model.loads import ReturnSpringLoad
from dma_opt.plots import save_figure
from dma_opt.sim import (
    PositionSwitch,
    TimeSwitch,
    Trajectory,
    VelocitySwitch,
    run_closed_loop,
    simulate,
)
from dma_opt.sim.energy import chain_elastic_energy
from dma_opt.sim.protocol import SWITCH_OFF_TIME, SWITCH_ON_TIME
from dma_opt.studies.sim_plots import phase_portrait, time_plot

UNIT = UnitParams()
CHAIN = Chain(UNIT, n_units=2)
K_R, X_R, MASS = 20.0, 0.038, 0.5
LOAD = ReturnSpringLoad(mass=MASS, return_stiffness=K_R, return_length=X_R)
ORIGIN = X_R
SOFT, MID, STIFF = [5, 1], [4, 2], [3, 3]
IDEAL = {"control_period": 0.001, "switch_on_time": 0.0, "switch_off_time": 0.0}
REAL = {"control_period": 0.01, "switch_on_time": SWITCH_ON_TIME,
        "switch_off_time": SWITCH_OFF_TIME}
SAMPLE = 0.001
D_FIG11 = -0.1


def start_position(pattern: list[int], x_max: float) -> float:
    """Rest position left of the slack length with the energy to reach ``x_max`` with ``pattern``."""
    e = float(chain_elastic_energy(CHAIN.table(pattern), x_max)[0]) + 0.5 * K_R * (x_max - X_R) ** 2
    return X_R - math.sqrt(2.0 * e / K_R)


X0 = start_position(MID, 0.0455)  # Fig. 8a
X0_V = start_position(SOFT, 0.0440)  # Figs. 8b-d, 11: [5 1] stays short of its ultimate 44.5 mm


def class_two_stiffness(pattern: list[int]) -> float:
    """Series stiffness with every unit in Class II: ``1 / sum 1/(M_i k)``."""
    return 1.0 / sum(1.0 / (m * 105.0) for m in pattern)


def predicted_ratio() -> float:
    """Energy ratio per cycle of the damping velocity law while in Class II (hand formula)."""
    return (K_R + class_two_stiffness(SOFT)) / (K_R + class_two_stiffness(STIFF))


def zeta_from_ratio(r: float) -> float:
    """Equivalent viscous damping ratio of an energy ratio ``r`` per cycle."""
    delta = -0.5 * math.log(r)
    return delta / math.sqrt(4 * math.pi**2 + delta**2)


def next_overshoot(u: float, d_abs: float) -> float:
    """Overshoot past the slack length at the next right turning point (ideal switching, Class II,
    disturbance ``-d_abs``): the root of
    ``(k_r + K_s) u'^2 / 2 + d_abs u' = d_abs u + (k_r + K_w) u^2 / 2``."""
    ks, kw = class_two_stiffness(STIFF), class_two_stiffness(SOFT)
    a, b = 0.5 * (K_R + ks), d_abs
    c = d_abs * u + 0.5 * (K_R + kw) * u * u
    return (-b + math.sqrt(b * b + 4 * a * c)) / (2 * a)


def cycle_energies(tr: Trajectory) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time, total energy and position at each right turning point (v changes from + to -).

    With no damping and no disturbance the energy is constant between switches, so the value at
    the first row after the turning point (before the switch, which comes later) is exact."""
    v = tr.v
    idx = np.flatnonzero((v[:-1] > 0) & (v[1:] <= 0)) + 1
    e = tr.total_energy()
    return tr.t[idx], e[idx], tr.x[idx]


def amplitude_tail(tr: Trajectory, t_from: float) -> tuple[float, float, float]:
    """(x_min, x_max, half the peak-to-peak) over ``t >= t_from``."""
    sel = tr.t >= t_from
    lo, hi = float(tr.x[sel].min()), float(tr.x[sel].max())
    return lo, hi, 0.5 * (hi - lo)


def main(out_dir: Path) -> list[Path]:
    """Write the figures, ``energy_per_cycle.csv`` and ``summary.json`` into ``out_dir``."""
    out_dir = Path(out_dir)
    files: list[Path] = []
    summary: dict[str, object] = {
        "parameters": {
            "units": 2, "motor_units": 6, "k": 105.0, "l_a": 0.019, "l_o": 0.023,
            "F_hold": 0.5, "mass": MASS, "k_r": K_R, "x_r": X_R, "x0_fig8a": X0,
            "x0_fig8bcd_11": X0_V, "v0": 0.0,
            "ideal": IDEAL, "realistic": REAL,
        }
    }

    # --- Fig. 8a: natural response against a linear spring ------------------------------------
    tf = 3.0
    nat = simulate(CHAIN, LOAD, MID, X0, 0.0, tf, sample_dt=SAMPLE)
    k_lin = class_two_stiffness(MID)
    w = math.sqrt((K_R + k_lin) / MASS)
    e0 = nat.total_energy()[0]
    amp = math.sqrt(2 * e0 / (K_R + k_lin))  # same energy, linear spring of the Class II stiffness
    th = np.linspace(0, 2 * math.pi, 400)
    ell = (X_R + amp * np.cos(th), -amp * w * np.sin(th), f"linear spring {k_lin:.0f} N/m", "k--")
    fig = phase_portrait([(nat, f"DMA {MID} (natural response)")], origin=ORIGIN, extra=[ell],
                         title="Fig. 8a: natural response, hardening 'D' shape vs ellipse")
    files.append(save_figure(fig, out_dir / "fig8a_natural.png"))
    summary["fig8a"] = {
        "x_max": float(nat.x.max()), "x_min": float(nat.x.min()),
        "critical_lengths": [float(v) for v in CHAIN.critical_lengths(MID)],
        "ultimate_length": float(CHAIN.ultimate_length(MID)),
        "class_changes": sum(1 for e in nat.events if e.kind in ("class", "taut", "slack")),
        "pullouts": len(nat.events_of("pullout")),
    }

    # --- Fig. 8b: switching on time ------------------------------------------------------------
    tsw = run_closed_loop(CHAIN, LOAD, TimeSwitch([1.5], [SOFT, STIFF]), X0_V, 0.0, tf,
                          initial_pattern=SOFT, sample_dt=SAMPLE, **IDEAL)
    fig = phase_portrait([(tsw, f"{SOFT} until 1.5 s, then {STIFF}")], origin=ORIGIN,
                         title="Fig. 8b: switching on time")
    files.append(save_figure(fig, out_dir / "fig8b_time_switch.png"))

    # --- Fig. 8c: switching on position (at the origin) ---------------------------------------
    psw = run_closed_loop(CHAIN, LOAD, PositionSwitch(ORIGIN, left=SOFT, right=STIFF), X0_V, 0.0,
                          tf, initial_pattern=SOFT, sample_dt=SAMPLE, **IDEAL)
    nat_stiff = simulate(CHAIN, LOAD, STIFF, X0_V, 0.0, tf, sample_dt=SAMPLE)
    fig = phase_portrait([(psw, f"{SOFT} left of the origin, {STIFF} right"),
                          (nat_stiff, f"{STIFF} throughout")], origin=ORIGIN,
                         title="Fig. 8c: switching on position (no effect: left side is Class Zero)")
    files.append(save_figure(fig, out_dir / "fig8c_position_switch.png"))
    summary["fig8c_max_deviation_from_stiff_natural_m"] = float(
        np.abs(np.interp(nat_stiff.t, psw.t, psw.x) - nat_stiff.x).max())

    # --- Fig. 8d: switching on velocity ---------------------------------------------------------
    tf_d = 6.0
    law = VelocitySwitch(extending=STIFF, retracting=SOFT)
    vel = run_closed_loop(CHAIN, LOAD, law, X0_V, 0.0, tf_d, initial_pattern=STIFF,
                          sample_dt=SAMPLE, **IDEAL)
    vel_r = run_closed_loop(CHAIN, LOAD, VelocitySwitch(STIFF, SOFT), X0_V, 0.0, tf_d,
                            initial_pattern=STIFF, sample_dt=SAMPLE, **REAL)
    pump = run_closed_loop(CHAIN, LOAD, VelocitySwitch(extending=SOFT, retracting=STIFF),
                           start_position(SOFT, 0.0405), 0.0, tf_d, initial_pattern=SOFT,
                           sample_dt=SAMPLE, **IDEAL)
    fig = phase_portrait([(vel, f"ideal: extend {STIFF}, retract {SOFT}"),
                          (vel_r, "realistic (10 ms, 30/15 ms solenoids)")], origin=ORIGIN,
                         title="Fig. 8d: switching on velocity: damping with no damper")
    files.append(save_figure(fig, out_dir / "fig8d_velocity_switch.png"))
    fig = time_plot(vel, title="Velocity switching (ideal): position, pattern, energy ledger")
    files.append(save_figure(fig, out_dir / "fig8d_velocity_switch_time.png"))
    fig = phase_portrait([(pump, f"extend {SOFT}, retract {STIFF} (ideal)")], origin=ORIGIN,
                         title="Velocity switching the other way round pumps energy in")
    files.append(save_figure(fig, out_dir / "velocity_switch_pumping.png"))

    # energy per cycle
    rows = []
    plt_data = {}
    for name, tr in (("ideal_damping", vel), ("realistic_damping", vel_r),
                     ("ideal_pumping", pump)):
        tc, ec, xc = cycle_energies(tr)
        plt_data[name] = (tc, ec)
        for n, (t, e, x) in enumerate(zip(tc, ec, xc, strict=True)):
            rows.append((name, n, t, e, x))
    files.append(write_text_atomic(
        out_dir / "energy_per_cycle.csv",
        "law,cycle,t_s,energy_J,x_turn_m\n"
        + "".join(f"{r[0]},{r[1]},{r[2]:.6f},{r[3]:.10e},{r[4]:.9f}\n" for r in rows)))
    r_pred = predicted_ratio()
    e_id = plt_data["ideal_damping"][1]
    e_re = plt_data["realistic_damping"][1]
    e_pu = plt_data["ideal_pumping"][1]
    ratios_id = e_id[1:] / e_id[:-1]
    ratios_re = e_re[1:] / e_re[:-1]
    ratios_pu = e_pu[1:] / e_pu[:-1]
    summary["fig8d"] = {
        "predicted_energy_ratio_per_cycle": r_pred,
        "predicted_equivalent_zeta": zeta_from_ratio(r_pred),
        "ideal_energy_ratios": [float(v) for v in ratios_id[:8]],
        "ideal_equivalent_zeta": [zeta_from_ratio(float(v)) for v in ratios_id[:8]],
        "realistic_energy_ratios": [float(v) for v in ratios_re[:8]],
        "realistic_equivalent_zeta": [zeta_from_ratio(float(v)) for v in ratios_re[:8]
                                      if 0 < v < 1],
        "pumping_energy_ratios": [float(v) for v in ratios_pu[:8]],
        "pumping_pullouts_at_s": [e.t for e in pump.events_of("pullout")],
        "energy_J_start_end_ideal": [float(vel.total_energy()[0]), float(vel.total_energy()[-1])],
        "energy_J_start_end_realistic": [float(vel_r.total_energy()[0]),
                                         float(vel_r.total_energy()[-1])],
    }
    from dma_opt.plots import _plt

    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for name, style in (("ideal_damping", "o-"), ("realistic_damping", "s-"),
                        ("ideal_pumping", "^-")):
        e = plt_data[name][1]
        ax.semilogy(np.arange(e.size), 1e3 * e, style, ms=4, label=name.replace("_", " "))
    n = np.arange(min(e_id.size, 12))
    ax.semilogy(n, 1e3 * e_id[0] * r_pred**n, "k:", label=f"hand formula, ratio {r_pred:.4f}")
    ax.set_xlabel("cycle (right turning points)")
    ax.set_ylabel("stored + kinetic energy [mJ]")
    ax.set_title("Energy per cycle under velocity switching", fontsize=10)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, which="both")
    files.append(save_figure(fig, out_dir / "energy_per_cycle.png"))

    # --- Fig. 11: velocity switching with a constant disturbance (Class Zero limit cycle) -----
    tf_11 = 30.0
    v11 = run_closed_loop(CHAIN, LOAD, VelocitySwitch(STIFF, SOFT), X0_V, 0.0, tf_11,
                          initial_pattern=STIFF, disturbance=D_FIG11, sample_dt=SAMPLE, **IDEAL)
    v11r = run_closed_loop(CHAIN, LOAD, VelocitySwitch(STIFF, SOFT), X0_V, 0.0, tf_11,
                           initial_pattern=STIFF, disturbance=D_FIG11, sample_dt=SAMPLE, **REAL)
    x_rest = X_R + D_FIG11 / K_R
    a_pred = X_R - x_rest
    w0 = math.sqrt(K_R / MASS)
    cyc = (x_rest + a_pred * np.cos(th), -a_pred * w0 * np.sin(th),
           f"predicted Class Zero limit cycle, A = {1e3 * a_pred:.1f} mm", "k--")
    fig = phase_portrait([(v11, "ideal velocity switching, d = -0.1 N"),
                          (v11r, "realistic (10 ms, 30/15 ms solenoids)")], origin=ORIGIN,
                         extra=[cyc],
                         title="Fig. 11: velocity switching with a constant disturbance")
    ax = fig.axes[0]
    ax.axvspan(ax.get_xlim()[0], 0.0, color="0.9", zorder=-1, label="Class Zero (slack)")
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    files.append(save_figure(fig, out_dir / "fig11_velocity_disturbance.png"))
    lo, hi, a_id = amplitude_tail(v11, tf_11 - 2.0)
    lo_r, hi_r, a_re = amplitude_tail(v11r, tf_11 - 2.0)
    overshoot = {}
    for name, tr in (("ideal", v11), ("realistic", v11r)):
        _, _, xc = cycle_energies(tr)
        overshoot[name] = [float(u) for u in xc - X_R]
    u = overshoot["ideal"][0]
    rec = [u]
    for _ in range(len(overshoot["ideal"]) - 1):
        u = next_overshoot(u, abs(D_FIG11))
        rec.append(u)
    summary["fig11"] = {
        "overshoot_past_slack_per_cycle_m": overshoot,
        "overshoot_hand_recurrence_m": rec,
        "disturbance_N": D_FIG11,
        "spring_rest_position_m": x_rest,
        "predicted_limit_cycle_amplitude_m": a_pred,
        "ideal_limit_cycle": {"x_min": lo, "x_max": hi, "amplitude": a_id},
        "realistic_limit_cycle": {"x_min": lo_r, "x_max": hi_r, "amplitude": a_re},
    }

    # --- pull-out shown: the natural response of [4 2] with more energy ------------------------
    x0_po = start_position(MID, 0.0475)  # would pass the ultimate length 45.9 mm
    po = simulate(CHAIN, LOAD, MID, x0_po, 0.0, 2.0, sample_dt=SAMPLE)
    fig = phase_portrait([(po, f"{MID} from x0 = {1e3 * x0_po:.2f} mm")], origin=ORIGIN,
                         title="Pull-out at the ultimate length: motor units drop out, motion goes on")
    files.append(save_figure(fig, out_dir / "pullout.png"))
    summary["pullout"] = {
        "x0": x0_po,
        "events": [{"t": e.t, "x": e.x, "motor_units": e.detail["motor_units"],
                    "energy_J": e.detail["energy"]} for e in po.events_of("pullout")],
        "ultimate_length": float(CHAIN.ultimate_length(MID)),
        "final_pattern": [int(v) for v in po.effective_counts(0)[-1]],
    }
    files.append(write_json_atomic(summary, out_dir / "summary.json", indent=2, default=float))
    return files


if __name__ == "__main__":  # pragma: no cover
    import sys

    from dma_opt.studies.make_results import results_dir

    target = Path(sys.argv[1]) if len(sys.argv) > 1 else results_dir() / "sim"
    target.mkdir(parents=True, exist_ok=True)
    for f in main(target):
        print(f)
