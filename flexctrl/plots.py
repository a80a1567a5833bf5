"""Figures as PNG files, drawn without a display (Agg backend).

Each function takes a stage's result, writes one file atomically and returns
its path; nothing here computes physics.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import control  # noqa: E402

from ._io import atomic_write  # noqa: E402
from .analysis import fe_frequency_response, frequency_grid  # noqa: E402
from .fe import FEModel, deflection_curve  # noqa: E402
from .modal import ModalResult, modal_analysis  # noqa: E402
from .plant import PLANT_UNITS, plant, transmission_zeros  # noqa: E402
from .simulation import SimulationResult  # noqa: E402

__all__ = [
    "plot_bode",
    "plot_certificate",
    "plot_identification",
    "plot_mode_shapes",
    "plot_move_comparison",
    "plot_paper_figures",
    "plot_plan_replays",
    "plot_pzmap",
    "plot_sensitivity",
    "plot_sweep",
    "plot_truncation_study",
    "plot_linearity",
]


def _save(fig: plt.Figure, path: str | Path) -> Path:
    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, format=Path(path).suffix[1:] or "png"))
    finally:
        plt.close(fig)


def plot_mode_shapes(modes: ModalResult, path: str | Path, n_modes: int = 4) -> Path:
    """Plot the rigid mode and the first flexible mode shapes ``w(x)``.

    Parameters
    ----------
    modes : ModalResult
        Modal analysis to draw.
    path : str or Path
        Output file (``.png`` or ``.svg``).
    n_modes : int
        Flexible modes to draw.

    Returns
    -------
    Path
    """
    fe = modes.fe
    k = min(n_modes, modes.n_modes) + modes.n_rigid
    x, w = deflection_curve(fe, modes.shapes[:, :k])
    fig, ax = plt.subplots(figsize=(7, 4))
    for j in range(k):
        shape = w[:, j] / np.max(np.abs(w[:, j]))
        label = "rigid" if j < modes.n_rigid else (
            f"mode {j - modes.n_rigid + 1}: {modes.omega[j]:.4g} rad/s ({modes.frequencies_hz[j]:.4g} Hz)")
        ax.plot(x, shape, label=label)
    ax.axhline(0, color="0.7", lw=0.8)
    ax.set_xlabel("x from hub [m]")
    ax.set_ylabel("w(x), normalised")
    ax.set_title(f"{fe.arm.name}: mode shapes ({fe.n_elements} elements, {fe.frame} frame)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def plot_paper_figures(
    result: SimulationResult, out_dir: str | Path, length: float, title: str = ""
) -> dict[str, Path]:
    """The paper's Figs. 5–7: rigid-model motion, tip displacement, hub rotation.

    Parameters
    ----------
    result : SimulationResult
        Open-loop run with outputs ``tip_position`` and ``hub_angle``.
    out_dir : str or Path
        Folder for ``fig5_rigid_motion.png``, ``fig6_tip_displacement.png``,
        ``fig7_hub_rotation.png``.
    length : float
        Arm length [m], for the rigid arm's tip ``L φ``.
    title : str
        Prefix for the figure titles.

    Returns
    -------
    dict of str to Path
    """
    out = Path(out_dir)
    t = result.t
    paths = {}

    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(7, 5))
    ax1.plot(t, result.u, color="C3")
    ax1.set_ylabel("torque [N m]")
    ax2.plot(t, result.rigid_angle, label="angle [rad]")
    rate = np.gradient(result.rigid_angle, t)
    ax2.plot(t, rate, label="rate [rad/s]")
    ax2.set_xlabel("t [s]")
    ax2.legend()
    ax1.set_title(f"{title} Fig. 5: rigid model, I_O φ'' = τ".strip())
    fig.tight_layout()
    paths["fig5"] = _save(fig, out / "fig5_rigid_motion.png")

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(t, result.y["tip_position"] * 1e3, label="flexible arm")
    ax.plot(t, result.rigid_angle * length * 1e3, "--", label="rigid arm")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("tip displacement [mm]")
    ax.set_title(f"{title} Fig. 6: total displacement of the tip".strip())
    ax.legend()
    fig.tight_layout()
    paths["fig6"] = _save(fig, out / "fig6_tip_displacement.png")

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(t, result.y["hub_angle"], label="flexible arm (shaft angle)")
    ax.plot(t, result.rigid_angle, "--", label="rigid arm")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("hub rotation [rad]")
    ax.set_title(f"{title} Fig. 7: total hub rotation".strip())
    ax.legend()
    fig.tight_layout()
    paths["fig7"] = _save(fig, out / "fig7_hub_rotation.png")
    return paths



def plot_bode(
    fe: FEModel,
    output: str,
    path: str | Path,
    orders: tuple[int, ...] = (1, 2, 4),
    static_correction: bool = False,
    band: tuple[float, float] | None = None,
) -> Path:
    """Bode plot of torque → ``output``: reduced plants over the full FE model.

    The grid is refined around every pole and zero (of the full model) so
    lightly damped peaks and notches are drawn, not stepped over.

    Parameters
    ----------
    fe : FEModel
    output : str
        Name in :data:`flexctrl.PLANT_OUTPUTS`.
    path : str or Path
        Output file.
    orders : tuple of int
        Flexible-mode counts of the reduced plants to overlay.
    static_correction : bool
        Use statically corrected reduced plants.
    band : (float, float), optional
        Frequency band [rad/s]; default a decade below the first mode to
        twice the highest order's last mode.

    Returns
    -------
    Path
    """
    orders = tuple(sorted(set(min(k, fe.n_dof - 1) for k in orders)))
    modes = modal_analysis(fe, max(orders) + 2) if fe.n_dof - 1 > max(orders) + 2 else modal_analysis(fe)
    w_flex = modes.flexible_omega
    if band is None:
        band = (w_flex[0] / 10, 2 * w_flex[min(max(orders), w_flex.size) - 1])
    zeros = np.abs(transmission_zeros(fe, output.replace("_rate", "").replace("tip_acceleration", "tip_position")))
    omega = frequency_grid(*band, resonances=np.concatenate([w_flex, zeros]), damping=1e-4)
    full = fe_frequency_response(fe, output, omega)
    fig, (ax_m, ax_p) = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
    ax_m.loglog(omega, np.abs(full), color="k", lw=2.2, label=f"full FE ({fe.n_dof} DOFs)")
    ax_p.semilogx(omega, np.degrees(np.unwrap(np.angle(full))), color="k", lw=2.2)
    for k in orders:
        P = plant(fe, k, [output], modes=modes if modes.n_modes >= k else None, static_correction=static_correction)
        H = np.asarray(control.frequency_response(P, omega).complex).ravel()
        label = f"rigid + {k} mode{'s' if k > 1 else ''}" + (" + static corr." if static_correction else "")
        ax_m.loglog(omega, np.abs(H), lw=1.1, label=label)
        ax_p.semilogx(omega, np.degrees(np.unwrap(np.angle(H))), lw=1.1)
    ax_m.set_ylabel(f"|{output}| [{PLANT_UNITS[output]} / N m]")
    ax_p.set_ylabel("phase [deg]")
    ax_p.set_xlabel("ω [rad/s]")
    ax_m.set_title(f"{fe.arm.name}: torque → {output}")
    ax_m.legend(fontsize=8)
    for ax in (ax_m, ax_p):
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def plot_pzmap(sys: control.StateSpace, path: str | Path, modes: ModalResult | None = None,
               n_show: int = 6) -> Path:
    """Pole-zero map annotated with mode numbers and natural frequencies.

    Parameters
    ----------
    sys : control.StateSpace
        A SISO plant.
    path : str or Path
        Output file.
    modes : ModalResult, optional
        To label the poles with their mode numbers.
    n_show : int
        Flexible modes within the axis limits.

    Returns
    -------
    Path
    """
    poles, zeros = sys.poles(), sys.zeros()
    fig, ax = plt.subplots(figsize=(6.5, 6))
    ax.plot(poles.real, poles.imag, "x", ms=9, mew=2, color="C3", label="poles")
    ax.plot(zeros.real, zeros.imag, "o", ms=8, mfc="none", mew=1.6, color="C0", label="zeros")
    if modes is not None:
        for k, w in enumerate(modes.flexible_omega[:n_show], start=1):
            ax.annotate(f"mode {k}: {w:.4g} rad/s", (0, w), xytext=(8, 0), textcoords="offset points",
                        fontsize=8, va="center", color="C3")
        ax.annotate("rigid (double pole at 0)", (0, 0), xytext=(8, -12), textcoords="offset points",
                    fontsize=8, color="C3")
    finite = np.concatenate([poles, zeros])
    lim = np.sort(np.abs(finite))
    lim = 1.15 * lim[min(2 * n_show + 1, lim.size - 1)] if lim.size else 1.0
    rhp = sorted(z.real for z in zeros if abs(z) < lim and abs(z.imag) < 1e-6 * max(abs(z), 1) and z.real > 0)
    for k, x in enumerate(rhp):
        ax.annotate(f"zero +{x:.4g} (non-minimum phase)", (x, 0), xytext=(6, -14 - 12 * k),
                    textcoords="offset points", fontsize=8, color="C0")
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.axhline(0, color="0.7", lw=0.8)
    ax.axvline(0, color="0.7", lw=0.8)
    ax.set_xlabel("Re s [rad/s]")
    ax.set_ylabel("Im s [rad/s]")
    ax.set_title(f"{sys.name}: torque → {sys.output_labels[0]}")
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def plot_move_comparison(comparison, path: str | Path) -> Path:
    """Open-loop bang-bang against the controlled move: tip, hub angle, torque.

    Parameters
    ----------
    comparison : flexctrl.MoveComparison
    path : str or Path

    Returns
    -------
    Path
    """
    ol, cl = comparison.open_loop, comparison.closed_loop
    spec = comparison.design.spec
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(7.5, 7.5))
    goal = spec.target
    axes[0].plot(ol.t, ol.y["tip_position"], label="open loop: rigid bang-bang", color="0.5")
    axes[0].plot(cl.t, cl.y["tip_position"], label=f"closed loop: {spec.design.upper()}", color="C0")
    axes[0].set_ylabel("tip position [m]")
    axes[0].legend(fontsize=8)
    axes[1].plot(ol.t, ol.y["tip_deflection"] * 1e3, color="0.5")
    axes[1].plot(cl.t, cl.y["tip_deflection"] * 1e3, color="C0")
    axes[1].set_ylabel("tip deflection [mm]")
    axes[2].plot(ol.t, ol.u, color="0.5")
    axes[2].plot(cl.t, cl.u, color="C0", label="applied")
    axes[2].plot(cl.t, cl.u_command, color="C1", lw=0.8, ls="--", label="command")
    axes[2].set_ylabel("torque [N m]")
    axes[2].set_xlabel("t [s]")
    axes[2].legend(fontsize=8)
    stable = {"unstable": "UNSTABLE"}.get(comparison.stability, comparison.stability)
    axes[0].set_title(f"move to {goal:g} rad: full-order closed loop {stable}")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def plot_plan_replays(fe: FEModel, plan, angle: float, path: str | Path, runs) -> Path:
    """Torque and full-model tip response of a plan against bang-bang and ZV/ZVD shaping.

    Parameters
    ----------
    fe : FEModel
    plan : flexctrl.Plan
    angle : float
        Target angle [rad].
    path : str or Path
    runs : mapping
        :func:`flexctrl.replay_runs` of the plan.

    Returns
    -------
    Path
    """
    T = plan.final_time_s
    labels = {"plan": "plan", "bangbang": "rigid bang-bang", "zv": "ZV shaped", "zvd": "ZVD shaped"}
    fig, (ax_u, ax_y) = plt.subplots(2, 1, sharex=True, figsize=(7.5, 6))
    goal = fe.arm.length * angle
    for k, (key, (r, _)) in enumerate(runs.items()):
        name = labels.get(key, key)
        ax_u.plot(r.t, r.u, lw=1.2 if k == 0 else 0.9, label=name)
        ax_y.plot(r.t, (r.y["tip_position"] - goal) * 1e3, lw=1.2 if k == 0 else 0.9, label=name)
    ax_u.set_ylabel("torque [N m]")
    ax_y.set_ylabel("tip error [mm]")
    ax_y.set_xlabel("t [s]")
    ax_y.set_ylim(-5, 5)
    ax_u.legend(fontsize=8)
    referee = any(r.method == "nonlinear" for r, _ in runs.values())
    ax_u.set_title(f"rest-to-rest {angle:g} rad in {T:.3g} s, replayed on the "
                   + ("nonlinear referee" if referee else "full FE model"))
    for ax in (ax_u, ax_y):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def plot_sensitivity(analysis, path: str | Path, title: str = "") -> Path:
    """Sensitivity ``|S| = |1/(1 + L)|`` at the plant input, with the margins.

    Parameters
    ----------
    analysis : flexctrl.LoopAnalysis
    path : str or Path
    title : str

    Returns
    -------
    Path
    """
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.loglog(analysis.omega, analysis.sensitivity)
    ax.axhline(1.0, color="0.6", lw=0.8)
    ax.set_xlabel("ω [rad/s]")
    ax.set_ylabel("|S(jω)| at the plant input")
    gm = "inf" if not np.isfinite(analysis.gain_margin) else f"{analysis.gain_margin:.3g}"
    ax.set_title(f"{title} gain margin {gm}, phase margin {analysis.phase_margin:.3g}°, "
                 f"max |S| {analysis.peak_sensitivity:.3g}".strip(), fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


_SWEEP_LABELS = {
    "max_abs_z": "full-order max |z|",
    "residual_tip_rms_m": "residual tip RMS [m]",
    "residual_tip_peak_m": "residual tip peak [m]",
    "settling_time_s": "settling time [s]",
    "peak_torque_nm": "peak torque [N m]",
    "final_hub_angle_error_rad": "final hub-angle error [rad]",
}


def _sweep_column(rows, name: str) -> np.ndarray:
    return np.array([np.nan if r[name] is None else r[name] for r in rows], dtype=float)


def _geometric(x: np.ndarray) -> bool:
    return x.size > 2 and bool(np.all(x > 0)) and np.allclose(np.diff(np.log(x)), np.log(x[1] / x[0]), rtol=1e-6) \
        and not np.allclose(np.diff(x), x[1] - x[0], rtol=1e-6)


def plot_sweep(result, path: str | Path) -> Path:
    """The picture of a robustness sweep.

    One varied key: each metric against it, the stable region shaded.  Two
    keys on a grid: a heat map of the residual tip RMS with the stability
    boundary (max |z| = 1) drawn.  Monte Carlo (or more keys): histograms,
    the stable fraction with its 95 % interval, the worst sample marked.

    Parameters
    ----------
    result : flexctrl.sweep.SweepResult
    path : str or Path

    Returns
    -------
    Path
    """
    rows, keys = result.rows, result.keys
    summary = result.summary()
    metrics = [m for m in _SWEEP_LABELS if any(r[m] is not None for r in rows)]
    verdicts = np.array([r["stability"] is not None and r["stability"] != "unstable" for r in rows])
    judged = any(r["stability"] is not None for r in rows)
    title = f"{result.design.upper()} designed once, {len(rows)} perturbed full models"
    if summary["stable_fraction"] is not None:
        lo, hi = summary["stable_fraction_ci95"]
        title += f": {100 * summary['stable_fraction']:.1f} % not unstable (95 % CI {100 * lo:.1f}-{100 * hi:.1f} %)"
    if result.kind == "grid" and len(keys) == 1:
        x = _sweep_column(rows, keys[0])
        order = np.argsort(x)
        x = x[order]
        n_rows = math.ceil(len(metrics) / 2)
        fig, axes = plt.subplots(n_rows, 2, sharex=True, figsize=(10, 2.4 * n_rows + 0.6), squeeze=False)
        edges = np.concatenate([[x[0]], (x[1:] + x[:-1]) / 2, [x[-1]]])
        for ax, m in zip(axes.flat, metrics):
            ax.plot(x, _sweep_column(rows, m)[order], "o-", ms=3)
            ax.set_ylabel(_SWEEP_LABELS[m], fontsize=8)
            if judged:
                for i in np.flatnonzero(verdicts[order]):
                    ax.axvspan(edges[i], edges[i + 1], color="C2", alpha=0.15, lw=0)
            if m == "max_abs_z":
                ax.axhline(1.0, color="C3", lw=0.8)
            if m.startswith("residual") and np.nanmin(_sweep_column(rows, m)) > 0:
                ax.set_yscale("log")
            if _geometric(x):
                ax.set_xscale("log")
            ax.grid(alpha=0.3)
        for ax in axes.flat[len(metrics):]:
            ax.set_visible(False)
        for ax in axes[-1]:
            ax.set_xlabel(keys[0])
        fig.suptitle(title + ("; shaded: not unstable" if judged else ""), fontsize=9)
    elif result.kind == "grid" and len(keys) == 2:
        x, y = (np.unique(_sweep_column(rows, k)) for k in keys)
        # grid_samples: the first key varies slowest
        residual = _sweep_column(rows, "residual_tip_rms_m").reshape(x.size, y.size)
        fig, ax = plt.subplots(figsize=(7.5, 5.5))
        with np.errstate(divide="ignore", invalid="ignore"):
            mesh = ax.pcolormesh(x, y, np.log10(residual).T, shading="nearest", cmap="viridis")
        fig.colorbar(mesh, ax=ax, label="log10 residual tip RMS [m]")
        boundary = False
        if judged:
            z = _sweep_column(rows, "max_abs_z").reshape(x.size, y.size)
            boundary = x.size > 1 and y.size > 1 and np.nanmin(z) < 1 < np.nanmax(z)
            if boundary:
                ax.contour(x, y, z.T, levels=[1.0], colors="C3", linewidths=1.5)
            bad = ~verdicts.reshape(x.size, y.size)
            xx, yy = np.meshgrid(x, y, indexing="ij")
            ax.plot(xx[bad], yy[bad], "x", color="C3", ms=5, label="unstable (or no verdict)")
            if bad.any():
                ax.legend(fontsize=8, loc="upper right")
        ax.set_xlabel(keys[0])
        ax.set_ylabel(keys[1])
        if _geometric(x):
            ax.set_xscale("log")
        if _geometric(y):
            ax.set_yscale("log")
        ax.set_title(title + ("\nred line: stability boundary, max |z| = 1" if boundary else
                              "\nstable everywhere (max |z| < 1 on every sample)" if judged and not bad.any() else ""),
                     fontsize=9)
    else:
        panels = metrics + [k for k in keys]
        n_rows = math.ceil(len(panels) / 3)
        fig, axes = plt.subplots(n_rows, 3, figsize=(12, 2.8 * n_rows + 0.6), squeeze=False)
        worst = summary["worst"]
        for ax, m in zip(axes.flat, panels):
            v = _sweep_column(rows, m)
            v = v[np.isfinite(v)]
            label = _SWEEP_LABELS.get(m, m)
            if m.startswith("residual") and v.size and v.min() > 0:
                v, label = np.log10(v), "log10 " + label
            if v.size:
                bins = min(40, max(5, int(np.sqrt(v.size))))
                lo, hi = float(v.min()), float(v.max())
                # values equal but for round-off: numpy cannot cut that range into finite bins, so one bar
                # of a width that can be drawn (a relative 1e-6 of the value, or 1e-6 about zero)
                if hi - lo <= 1e-9 * max(abs(lo), abs(hi), 1e-300) * bins:
                    pad = 1e-6 * max(abs(lo), abs(hi)) or 1e-6
                    ax.hist(v, bins=1, range=(lo - pad, hi + pad), color="C0", alpha=0.8)
                else:
                    ax.hist(v, bins=bins, color="C0", alpha=0.8)
            if worst is not None:
                w = worst["values"].get(m, worst["metrics"].get(m))
                if isinstance(w, float):
                    ax.axvline(np.log10(w) if label.startswith("log10") and w > 0 else w, color="C3", lw=1)
            if m == "max_abs_z":
                ax.axvline(1.0, color="k", lw=0.8, ls="--")
            ax.set_xlabel(label, fontsize=8)
            ax.grid(alpha=0.3)
        for ax in axes.flat[len(panels):]:
            ax.set_visible(False)
        fig.suptitle(title + ("; red: the worst sample" if worst else ""), fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def plot_truncation_study(study, path: str | Path) -> Path:
    """Heat maps of a truncation study: log10 ζ* and log10 vibration reduction over mesh × design modes.

    Parameters
    ----------
    study : flexctrl.truncation.TruncationStudy
    path : str or Path

    Returns
    -------
    Path
    """
    from matplotlib.colors import TwoSlopeNorm

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    zeta = np.where(np.isinf(study.damping_margin), 1.0, study.damping_margin)
    panels = (
        (np.log10(np.clip(zeta, 1e-10, None)), "log10 ζ* (damping margin); ≤ −4: spillover-robust", "RdYlGn_r",
         TwoSlopeNorm(vcenter=-4.0, vmin=-10.0, vmax=0.0), lambda z, r: "none" if np.isinf(z) else f"{z:.1e}"),
        (np.log10(np.clip(study.reduction, 1e-3, None)), "log10 residual vibration reduction vs rigid bang-bang",
         "viridis", None, lambda z, r: f"{r:.3g}×"),
    )
    for ax, (data, title, cmap, norm, label) in zip(axes, panels):
        im = ax.imshow(np.ma.masked_invalid(data), cmap=cmap, norm=norm, aspect="auto", origin="lower")
        for i in range(len(study.elements)):
            for j in range(len(study.n_modes)):
                z, r = study.damping_margin[i, j], study.reduction[i, j]
                ax.text(j, i, "n/a" if np.isnan(z) else label(z, r), ha="center", va="center", fontsize=8)
        ax.set_xticks(range(len(study.n_modes)), [str(k) for k in study.n_modes])
        ax.set_yticks(range(len(study.elements)), [str(n) for n in study.elements])
        ax.set_xlabel("flexible modes in the design plant")
        ax.set_ylabel("elements of the full FE model")
        ax.set_title(title, fontsize=9)
        fig.colorbar(im, ax=ax, shrink=0.85)
    fig.suptitle(f"truncation study of [control.{study.spec.name}]", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_linearity(study: dict, path: str | Path, title: str = "") -> Path:
    """Linear-vs-nonlinear difference against the spin rate, with the validity limit.

    Parameters
    ----------
    study : dict
        :func:`flexctrl.nonlinear.linearity_study`.
    path : str or Path
        PNG file.
    title : str

    Returns
    -------
    Path
    """
    rate = np.asarray(study["peak_rate_rad_s"])
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for key, label in (("tip_deflection_rel", "tip deflection"), ("hub_angle_rel", "hub angle")):
        ax.loglog(rate, np.maximum(study[key], 1e-12), "o-", label=label)
    for tau, r, d in zip(study["torque_nm"], rate, study["tip_deflection_rel"]):
        ax.annotate(f"{tau:g} N m", (r, max(d, 1e-12)), textcoords="offset points", xytext=(4, -10), fontsize=7)
    ax.axhline(study["limit"], color="r", lw=1, ls="--", label=f"limit {100 * study['limit']:g} %")
    if study["first_invalid_rate_rad_s"] is not None:
        ax.axvspan(study["first_invalid_rate_rad_s"], rate.max() * 1.5, color="r", alpha=0.08,
                   label="linear model not valid")
    ax.set_xlabel("peak rotation rate [rad/s]")
    ax.set_ylabel("max |linear − nonlinear| / peak")
    ax.set_title(title or "Where the linear model stops being true")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_certificate(certificate, path: str | Path) -> Path:
    """The certificate's grid: each arm's spectral radius (heat map over the first two keys), unstable arms marked.

    One key: max |z| − 1 along it.  Two or more: a heat map of ``log10(1 − max |z|)`` (how far inside the unit
    circle the slowest pole is) over the first two keys, the unstable arms crossed; further keys take their
    worst value at each cell.
    """
    keys = list(certificate.ranges)
    arms = certificate.arms
    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    gap = np.array([a.max_abs_z - 1.0 for a in arms])
    if len(keys) == 1:
        x = np.array([a.values[keys[0]] for a in arms])
        order = np.argsort(x)
        ax.plot(x[order], gap[order], "o-")
        ax.axhline(0.0, color="r", lw=1)
        ax.set_xlabel(keys[0])
        ax.set_ylabel("max |z| − 1 (full-order loop)")
    else:
        xs = sorted({a.values[keys[0]] for a in arms})
        ys = sorted({a.values[keys[1]] for a in arms})
        worst = np.full((len(ys), len(xs)), -np.inf)
        for a, g in zip(arms, gap):
            i, j = ys.index(a.values[keys[1]]), xs.index(a.values[keys[0]])
            worst[i, j] = max(worst[i, j], g)
        inside = np.log10(np.clip(-worst, 1e-16, None))
        mesh = ax.pcolormesh(xs, ys, inside, shading="nearest", cmap="viridis")
        fig.colorbar(mesh, ax=ax, label="log10(1 − max |z|)  (unstable: crossed)")
        bad = np.argwhere(worst >= 0)
        ax.plot([xs[j] for _, j in bad], [ys[i] for i, _ in bad], "rx", ms=10, mew=2)
        ax.set_xlabel(keys[0])
        ax.set_ylabel(keys[1])
    ax.set_title(f"certificate: {100 * certificate.stable_fraction:.0f} % of {certificate.n_arms} arms stable")
    return _save(fig, path)


def plot_identification(result, path: str | Path) -> Path:
    """Measured against fitted, per channel, with the residual beneath (``flexctrl identify --out``).

    Parameters
    ----------
    result : flexctrl.identify.Identification
        Its ``channels``: per channel ``(t, measured, fitted)``.
    path : str or Path

    Returns
    -------
    Path
    """
    names = list(result.channels)
    fig, axes = plt.subplots(2 * len(names), 1, sharex=True, figsize=(7.5, 3.6 * len(names)), squeeze=False)
    for i, name in enumerate(names):
        t, measured, fitted = result.channels[name]
        top, bottom = axes[2 * i, 0], axes[2 * i + 1, 0]
        top.plot(t, measured, color="0.5", lw=0.8, label="measured")
        top.plot(t, fitted, color="C0", lw=0.8, ls="--", label="fitted model")
        top.set_ylabel(name)
        top.legend(fontsize=8)
        bottom.plot(t, measured - fitted, color="C3", lw=0.5)
        bottom.set_ylabel(f"residual (rms {result.fit_rms[name]:.3g})")
        for ax in (top, bottom):
            ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t [s]")
    axes[0, 0].set_title("identify: " + ", ".join(result.keys))
    fig.tight_layout()
    return _save(fig, path)
