"""Figures in the spirit of the paper's Figs. 1-8, drawn with matplotlib (headless-safe).

Every function returns a :class:`matplotlib.figure.Figure`; :func:`write_episode_figures` saves
the set for one simulated episode as PNG files.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib as mpl
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from scipy.spatial import ConvexHull

from flatmpc.config import ApproximationConfig, ModelConfig
from flatmpc.fileio import atomic_open
from flatmpc.reference import Reference
from flatmpc.sets import Polytope, vc_inner
from flatmpc.simulate import Episode
from flatmpc.synthesis import TubeDesign

AXES = ("x", "y", "z")


def _polygon(ax: Axes, P: Polytope, **kw: object) -> None:
    V = P.vertices if P.vertices is not None else P.with_vertices().vertices
    assert V is not None
    hull = ConvexHull(V)
    loop = np.append(hull.vertices, hull.vertices[0])
    ax.plot(V[loop, 0], V[loop, 1], **kw)  # type: ignore[arg-type]


def fig_input_sets(model: ModelConfig, approx: ApproximationConfig) -> Figure:
    """Fig. 1: ``V_c`` (eq. 6) and its inner polytope ``V_c^in`` (eq. 7), in 3-D."""
    fig = Figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    V = vc_inner(model, approx).vertices
    assert V is not None  # from_vertices keeps them
    hull = ConvexHull(V)
    ax.plot_trisurf(*V.T, triangles=hull.simplices, alpha=0.35, color="tab:blue")
    ax.scatter(*V.T, color="tab:blue", s=12, label="generating points of $V_c^{in}$")
    e, T, g = model.eps_max, model.T_max, model.g
    th = np.linspace(0, 2 * np.pi, 60)
    for frac in np.linspace(0, 1, 6):
        r = frac * T * np.sin(e)
        ax.plot(r * np.cos(th), r * np.sin(th), np.sqrt(T**2 - r**2) - g, color="k", lw=0.5)
    ax.plot(
        T * np.sin(e) * np.cos(th),
        T * np.sin(e) * np.sin(th),
        T * np.cos(e) - g,
        "k",
        lw=1,
        label="boundary of $V_c$",
    )
    ax.set(
        xlabel="$v_1$ (m/s$^2$)",
        ylabel="$v_2$ (m/s$^2$)",
        zlabel="$v_3$ (m/s$^2$)",
        title=f"$V_c$ and $V_c^{{in}}$ (s1 = {approx.s1}, s2 = {approx.s2})",
    )
    ax.legend(loc="upper left", fontsize=8)
    return fig


def fig_tube_sets(designs: Sequence[TubeDesign]) -> Figure:
    """Fig. 4: projections of ``Z`` and ``E_f`` onto the first two error axes, one per design."""
    fig = Figure(figsize=(6, 5))
    ax = fig.subplots()
    colors = mpl.rcParams["axes.prop_cycle"].by_key()["color"]
    for d, c in zip(designs, colors, strict=False):
        label = f"mu_K = {d.config.tuning.mu_K}"
        _polygon(ax, d.Z_axes[0], color=c, label=f"Z, {label}")
        # projection of E_f = {x : x'Px <= eps_f} onto (x1, x2): (P^-1)_{12 block} scaled
        S = np.linalg.inv(d.P)[:2, :2] * d.eps_f
        th = np.linspace(0, 2 * np.pi, 200)
        pts = np.linalg.cholesky(S) @ np.vstack([np.cos(th), np.sin(th)])
        ax.plot(pts[0], pts[1], "--", color=c, label=f"$E_f$, {label}")
    ax.set(xlabel="$^1\\tilde x$ (m)", ylabel="$^2\\tilde x$ (m/s)", title="Tube Z and terminal set $E_f$")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return fig


def fig_references(refs: Sequence[Reference]) -> Figure:
    """Fig. 2: the reference positions in 3-D."""
    fig = Figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    for ref in refs:
        p = ref.positions
        ax.plot(p[:, 0], p[:, 1], p[:, 2], label=ref.name)
        ax.scatter(*p[0], marker="o", s=20)
    ax.set(xlabel="x (m)", ylabel="y (m)", zlabel="z (m)", title="References")
    ax.legend()
    return fig


def fig_vref(ref: Reference) -> Figure:
    """Fig. 3: ``v_ref`` per axis and its bounding box ``V_c^ref`` (eq. 20b)."""
    fig = Figure(figsize=(7, 6))
    axes = fig.subplots(3, 1, sharex=True)
    box = ref.vref_box()
    hi, lo = box.support(np.eye(3)), -box.support(-np.eye(3))
    t = ref.t[:-1]
    for i, ax in enumerate(axes):
        ax.step(t, ref.v_ref[:, i], where="post", label=f"$v^{{ref}}_{i + 1}$")
        ax.axhline(hi[i], color="r", ls="--", lw=1, label="$V_c^{ref}$ bounds")
        ax.axhline(lo[i], color="r", ls="--", lw=1)
        ax.set_ylabel(f"$v_{i + 1}$ (m/s$^2$)")
        ax.legend(loc="upper right", fontsize=7)
        ax.grid(alpha=0.3)
    axes[0].set_title(f"Virtual input reference: {ref.name}")
    axes[-1].set_xlabel("t (s)")
    return fig


def fig_tracking(ep: Episode) -> Figure:
    """Fig. 5: position and its reference per axis."""
    fig = Figure(figsize=(7, 6))
    axes = fig.subplots(3, 1, sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(ep.t, ep.x_ref[:, 2 * i], "k--", label="reference")
        ax.plot(ep.t, ep.x[:, 2 * i], label="flight (simulated)")
        ax.set_ylabel(f"{AXES[i]} (m)")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
    axes[0].set_title(f"Position tracking: {ep.reference}  (RMS {100 * ep.rms_axis_mean_m():.2f} cm)")
    axes[-1].set_xlabel("t (s)")
    return fig


def fig_error_tube(ep: Episode, design: TubeDesign) -> Figure:
    """Fig. 6: the error ``x~_k`` inside the tube ``x~*_k (+) Z`` (eq. 26), per position axis."""
    fig = Figure(figsize=(7, 6))
    axes = fig.subplots(3, 1, sharex=True)
    half = design.Z_halfwidths
    t = ep.t[:-1]
    err = ep.x[:-1] - ep.x_ref[:-1]
    for i, ax in enumerate(axes):
        j = 2 * i
        nom = ep.x_nom[:, j]
        ax.fill_between(
            t,
            nom - half[j],
            nom + half[j],
            color="tab:green",
            alpha=0.25,
            label="tube $\\tilde x^*_k \\oplus Z$",
        )
        ax.plot(t, nom, color="tab:green", lw=1, label="nominal $\\tilde x^*_k$")
        ax.plot(t, err[:, j], color="tab:blue", label="error $\\tilde x_k$")
        ax.set_ylabel(f"$\\tilde{{{AXES[i]}}}$ (m)")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
    axes[0].set_title(f"Tracking error inside the tube: {ep.reference}")
    axes[-1].set_xlabel("t (s)")
    return fig


def fig_solve_times(ep: Episode) -> Figure:
    """Fig. 7: solve time of each control step."""
    fig = Figure(figsize=(7, 3.5))
    ax = fig.subplots()
    ax.plot(ep.t[:-1], ep.solve_us, ".", ms=3)
    ax.axhline(
        np.median(ep.solve_us), color="k", ls="--", lw=1, label=f"median {np.median(ep.solve_us):.1f} us"
    )
    ax.set(xlabel="t (s)", ylabel="solve time (us)", title=f"MPC computation time: {ep.reference}")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    return fig


def fig_inputs(ep: Episode, model: ModelConfig) -> Figure:
    """Fig. 8: ``T, phi, theta`` against the bounds of ``U`` (eq. 3)."""
    fig = Figure(figsize=(7, 6))
    axes = fig.subplots(3, 1, sharex=True)
    t = ep.t[:-1]
    labels = ("T (m/s$^2$)", "$\\phi$ (rad)", "$\\theta$ (rad)")
    bounds = ((0.0, model.T_max), (-model.eps_max, model.eps_max), (-model.eps_max, model.eps_max))
    for i, ax in enumerate(axes):
        ax.step(t, ep.u[:, i], where="post", label="command")
        for b in bounds[i]:
            ax.axhline(b, color="r", ls="--", lw=1)
        ax.set_ylabel(labels[i])
        ax.grid(alpha=0.3)
    axes[0].plot([], [], "r--", label="bounds of U")
    axes[0].legend(loc="upper right", fontsize=7)
    axes[0].set_title(f"Inputs: {ep.reference}")
    axes[-1].set_xlabel("t (s)")
    return fig


def write_episode_figures(
    ep: Episode, design: TubeDesign, reference: Reference, out: str | Path
) -> list[Path]:
    """Save Figs. 2, 3, 5, 6, 7, 8 for one episode as PNG files in ``out``; returns the paths."""
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    name = reference.name
    figures = {
        f"fig2_reference_{name}.png": fig_references([reference]),
        f"fig3_vref_{name}.png": fig_vref(reference),
        f"fig5_tracking_{name}.png": fig_tracking(ep),
        f"fig6_error_tube_{name}.png": fig_error_tube(ep, design),
        f"fig7_solve_times_{name}.png": fig_solve_times(ep),
        f"fig8_inputs_{name}.png": fig_inputs(ep, design.config.model),
    }
    paths = []
    for file, fig in figures.items():
        path = folder / file
        fig.tight_layout()
        with atomic_open(path, "wb") as f:
            fig.savefig(f, format="png", dpi=110)
        paths.append(path)
    return paths
