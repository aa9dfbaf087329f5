"""PNG plots of one run (matplotlib, Agg backend: no screen needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from thex_sitl.sim.result import RunResult


def _shade_contact(ax: plt.Axes, t: np.ndarray, contact: np.ndarray) -> None:
    if not contact.any():
        return
    edges = np.flatnonzero(np.diff(np.concatenate([[0], contact.astype(int), [0]])))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        ax.axvspan(t[a], t[min(b, len(t) - 1)], color="0.9", zorder=0)


def plot_run(result: RunResult, out_dir: Path) -> list[Path]:
    log, spec = result.log, result.spec
    t = log.t_s
    title = f"{spec.task}, {spec.level} level, noise {spec.noise}, model error {spec.model_error}"
    paths = []

    fig, axes = plt.subplots(3, 2, figsize=(11, 7), sharex=True)
    for i, a in enumerate("xyz"):
        ax = axes[i, 0]
        _shade_contact(ax, t, log.true_contact)
        ax.plot(t, log.p_ref_W[:, i], "k--", lw=1, label="reference")
        ax.plot(t, log.p_W[:, i], lw=1.2, label="true")
        ax.set_ylabel(f"{a} [m]")
    for i, a in enumerate(("roll", "pitch", "yaw")):
        ax = axes[i, 1]
        _shade_contact(ax, t, log.true_contact)
        ax.plot(t, np.degrees(log.rpy_ref[:, i]), "k--", lw=1, label="reference")
        ax.plot(t, np.degrees(log.rpy[:, i]), lw=1.2, label="true")
        ax.set_ylabel(f"{a} [deg]")
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    axes[-1, 1].set_xlabel("t [s]")
    fig.suptitle(f"Tracking — {title} (grey: in contact)")
    fig.tight_layout()
    paths.append(out_dir / "tracking.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(10, 4))
    _shade_contact(ax, t, log.true_contact)
    ax.plot(t, log.wrench_meas_C[:, 0], color="0.6", lw=0.6, label="measured (FT)")
    ax.plot(t, log.wrench_true_C[:, 0], lw=1.4, label="true")
    ax.plot(t, log.wrench_ref_C[:, 0], "k--", lw=1, label="reference")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("normal force on the wall [N]")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"Contact force — {title}")
    fig.tight_layout()
    paths.append(out_dir / "contact_force.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    _shade_contact(ax1, t, log.true_contact)
    _shade_contact(ax2, t, log.true_contact)
    for i in range(6):
        ax1.plot(t, log.omega_cmd[:, i], lw=0.9, label=f"rotor {i}")
    ax1.set_ylabel("commanded ω [rad/s]")
    ax1.legend(ncol=6, fontsize=7, loc="upper center")
    d = np.abs(np.diff(log.omega_cmd, axis=0)).max(axis=1)
    ax2.semilogy(t[1:], np.maximum(d, 1e-6), lw=0.8)
    ax2.set_ylabel("max |Δω| per step [rad/s]")
    ax2.set_xlabel("t [s]")
    fig.suptitle(f"Propeller speeds — {title}")
    fig.tight_layout()
    paths.append(out_dir / "propeller_speeds.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths
