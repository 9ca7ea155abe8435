"""Plots of a Monte Carlo study in the seed paper's style (PNG, matplotlib Agg).

Every kept run is drawn faint, the RMS over all runs and the ±3σ filter envelope bold. Attitude errors are shown
in degrees (full angle), quaternion errors as the components of ``δq = q_true ⊗ q̂⁻¹``, bias errors in deg/s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .montecarlo import StudyResult, nees_bounds


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_plots(res: StudyResult, out: Path) -> list[Path]:
    """Write ``bias_error.png``, ``quaternion_error.png``, ``attitude_error.png`` and ``nees.png`` into ``out``."""
    plt = _plt()
    out = Path(out)
    t = res.t
    name = res.summary.get("scenario", "")
    runs = res.summary.get("runs", 0)
    paths = []

    def _axes(title):
        fig, axs = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
        fig.suptitle(f"{title} — {name}, {runs} runs")
        return fig, axs

    # Bias error per axis.
    fig, axs = _axes("Gyro bias error (body axes)")
    for i, ax in enumerate(axs):
        ax.plot(t, np.degrees(res.kept_bias[:, :, i].T), color="0.6", lw=0.4, alpha=0.5)
        ax.plot(t, np.degrees(res.rms_bias[:, i]), color="C0", lw=1.8, label="RMS over runs")
        ax.plot(t, 3 * np.degrees(res.sigma_bias[:, i]), color="C3", lw=1.5, label="±3σ filter")
        ax.plot(t, -3 * np.degrees(res.sigma_bias[:, i]), color="C3", lw=1.5)
        ax.set_ylabel(f"Δb{'xyz'[i]} [deg/s]")
        ax.grid(alpha=0.3)
    axs[0].legend(loc="upper right")
    axs[-1].set_xlabel("time [s]")
    paths.append(out / "bias_error.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # Quaternion error components.
    fig, axs = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    fig.suptitle(f"Attitude quaternion error δq = q_true ⊗ q̂⁻¹ — {name}, {runs} runs")
    for i, ax in enumerate(axs):
        if i < 3:
            ax.plot(t, res.kept_dq[:, :, i].T, color="0.6", lw=0.4, alpha=0.5)
            half = 0.5 * res.sigma_att[:, i]  # the vector part of δq is half the angle error
            ax.plot(t, 0.5 * res.rms_att[:, i], color="C0", lw=1.8, label="RMS over runs")
            ax.plot(t, 3 * half, color="C3", lw=1.5, label="±3σ filter")
            ax.plot(t, -3 * half, color="C3", lw=1.5)
            ax.set_ylabel(f"δq{i + 1}")
        else:
            ax.plot(t, 1.0 - res.kept_dq[:, :, 3].T, color="0.6", lw=0.4, alpha=0.5)
            ax.set_ylabel("1 − δq4")
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axs[0].legend(loc="upper right")
    axs[-1].set_xlabel("time [s]")
    paths.append(out / "quaternion_error.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # Attitude error (full angle) per axis, log scale, with the Farrenkopf bound.
    fig, axs = _axes("Attitude error (full angle, body axes)")
    fk = res.summary.get("farrenkopf_attitude_deg")
    for i, ax in enumerate(axs):
        ax.plot(t, np.abs(np.degrees(res.kept_att[:, :, i].T)), color="0.6", lw=0.4, alpha=0.5)
        ax.plot(t, np.degrees(res.rms_att[:, i]), color="C0", lw=1.8, label="RMS over runs")
        ax.plot(t, 3 * np.degrees(res.sigma_att[:, i]), color="C3", lw=1.5, label="3σ filter")
        if fk:
            ax.axhline(fk[i], color="k", ls="--", lw=1.0, label="Farrenkopf σ (after update)")
        ax.set_yscale("log")
        ax.set_ylabel(f"δθ{'xyz'[i]} [deg]")
        ax.grid(alpha=0.3, which="both")
    axs[0].legend(loc="upper right")
    axs[-1].set_xlabel("time [s]")
    paths.append(out / "attitude_error.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # NEES.
    fig, ax = plt.subplots(figsize=(9, 4))
    lo, hi = nees_bounds(runs, 6) if runs else (np.nan, np.nan)
    ax.plot(t, res.nees, color="C0", lw=1.0, label=f"NEES (6 dof), mean over {runs} runs")
    ax.axhline(lo, color="C3", ls="--", lw=1.0, label="95 % bounds")
    ax.axhline(hi, color="C3", ls="--", lw=1.0)
    ax.axhline(6.0, color="k", lw=0.8)
    ax.set_ylim(0, max(12.0, float(np.nanpercentile(res.nees, 99)) * 1.1))
    ax.set_xlabel("time [s]")
    ax.set_ylabel("NEES")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right")
    fig.suptitle(f"Filter consistency — {name}")
    paths.append(out / "nees.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def write_sweep_plot(sweep: dict, path: Path) -> Path:
    """``sweep.png``: the steady attitude and bias error (RMS over runs, pooled over the axes; Farrenkopf's value
    dashed) and the NEES with its 95 % bounds against the sweep's first key; one line per combination of the other
    keys. A first key with non-numeric values is drawn at its positions, labelled with the values."""
    plt = _plt()
    keys = sweep["keys"]
    rows = sweep["points"]
    x_key, others = keys[0], keys[1:]
    values = [r["values"][x_key] for r in rows]
    numeric = all(_is_number(v) for v in values)
    distinct = []
    for v in values:
        if v not in distinct:
            distinct.append(v)

    def xpos(v):
        return float(v) if numeric else float(distinct.index(v))

    groups: dict[tuple, list] = {}
    for r in rows:
        groups.setdefault(tuple(str(r["values"][k]) for k in others), []).append(r)
    fig, axs = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    fig.suptitle(f"Sweep of {', '.join(keys)} — {sweep['scenario']}, {sweep['runs']} runs per point "
                 f"(seed {sweep['seed']})")
    panels = (
        (axs[0], "attitude_rms_pooled_deg", "farrenkopf_attitude_pooled_deg", "attitude RMS after update\n(axes pooled) [deg]"),
        (axs[1], "bias_rms_pooled_dps", "farrenkopf_bias_pooled_dps", "bias RMS\n(axes pooled) [deg/s]"),
    )
    for n, (label, grp) in enumerate(groups.items()):
        grp = sorted(grp, key=lambda r: xpos(r["values"][x_key]))
        x = [xpos(r["values"][x_key]) for r in grp]
        name = ", ".join(f"{k}={v}" for k, v in zip(others, label))
        color = f"C{n % 10}"
        for ax, key, theory, _ylabel in panels:
            ax.plot(x, [r[key] for r in grp], "o-", color=color, label=f"RMS over runs {name}".strip())
            ax.plot(x, [r[theory] for r in grp], "--", color=color, lw=1.0, label=f"Farrenkopf {name}".strip())
        axs[2].plot(x, [r["nees_mean"] for r in grp], "o-", color=color, label=f"NEES (6 dof) {name}".strip())
    for ax, _key, _theory, ylabel in panels:
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    lo, hi = rows[0]["nees_bounds_95"]
    axs[2].axhspan(lo, hi, color="C3", alpha=0.12, label="95 % bounds")
    axs[2].axhline(6.0, color="k", lw=0.8)
    axs[2].set_ylabel("NEES, second half")
    axs[2].grid(alpha=0.3)
    axs[2].legend(loc="best", fontsize=8)
    axs[2].set_xlabel(x_key)
    if not numeric:
        axs[2].set_xticks(range(len(distinct)), [str(v) for v in distinct])
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
