"""Figures of runs, in the style of the paper's Section V.

* :func:`plot_run`: handle paths in the x-y plane (paper Figs. 4-6, 8), joint angles versus
  time (Fig. 9), delay-aligned tracking and prediction errors, and the drawn delays.
* :func:`plot_compare`: delay-aligned RMS error of every method, grouped by robot.
* :func:`plot_paths_grid`: master versus slave path, one panel per run (method comparison).
* :func:`plot_log`: paths, joints and realized delays from logs (``teleop-replay report``).

Figures are built on :class:`matplotlib.figure.Figure` with an Agg canvas, so nothing here
touches pyplot's global state or the user's backend. Every function accepts runs that
diverged (NaN tails, short logs) or in which the slave never applied a command.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from common.channel.spec import format_spec
from common.control.methods import shows_force
from common.metrics import at_position
from common.sim import SimResult
from common.units import NS_PER_S

DPI = 120
JOINT_COLORS = ("tab:blue", "tab:red")
MASTER_COLOR = "tab:blue"
SLAVE_COLOR = "tab:orange"
REFERENCE_COLOR = "0.45"


# --------------------------------------------------------------------------- helpers


def _figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


def _note(ax: Axes, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", color="0.3")


def profile_label(result: SimResult) -> str:
    """Delay profile of a run as one line: one SPEC, or one per direction if they differ.

    Args:
        result: a finished run.

    Returns:
        For example ``"gaussian:0.5,0.025"`` or ``"m2s constant:0.1 / s2m constant:0.2"``.
    """
    m2s, s2m = (format_spec(p) for p in result.profiles)
    return m2s if m2s == s2m else f"m2s {m2s} / s2m {s2m}"


def run_title(result: SimResult) -> str:
    """Title naming robot, method and delay profile (and the divergence, if any)."""
    run = result.config.run
    title = f"{run.robot}, {run.method}, delay {profile_label(result)}"
    if result.log.diverged:
        title += f" (diverged at t = {_n_valid(result) * result.log.dt_s:.2f} s)"
    return title


def _n_valid(result: SimResult) -> int:
    # Guards against arrays of unequal length in degenerate (zero-period) runs.
    log = result.log
    return min(log.n, len(log.master.q_rad), len(log.slave.q_rad))


def _aligned(result: SimResult, a_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Master-side array at the command each slave period applied, minus the slave's ``q``.

    Returns:
        ``(t, a_m[cmd_pos] - q_s)`` over the periods with an applied command (``a_m``
        blended at fractional positions). [s], [rad]
    """
    log = result.log
    n = min(_n_valid(result), len(log.slave.cmd_pos))
    pos = np.asarray(log.slave.cmd_pos[:n])
    valid = (pos >= 0) & (pos <= len(a_m) - 1)
    return log.t_s[:n][valid], at_position(a_m, pos[valid]) - log.slave.q_rad[:n][valid]


def _draw_path(ax: Axes, result: SimResult, *, legend: bool) -> None:
    m, s = result.log.master, result.log.slave
    n = _n_valid(result)
    ax.plot(*m.x_ref_m[:n].T, ":", color=REFERENCE_COLOR, lw=1.2, label="reference")
    ax.plot(*m.x_m[:n].T, "-", color=MASTER_COLOR, lw=1.5, label="master")
    ax.plot(*s.x_m[:n].T, "--", color=SLAVE_COLOR, lw=1.5, label="slave")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    if legend:
        ax.legend(loc="best", fontsize="small")


# --------------------------------------------------------------------------- one run


def plot_run(result: SimResult, out_dir: Path, prefix: str = "") -> list[Path]:
    """Write the figures of one run as PNG files.

    Files (each name preceded by ``prefix``): ``path.png`` (handle paths, master solid,
    slave dashed, reference dotted, equal axes), ``joints.png`` (joint angles versus time),
    ``errors.png`` (``q_m[cmd_pos] - q_s`` and ``p_est[cmd_pos] - q_s`` versus time),
    ``delays.png`` (histograms of the drawn one-way delays, lost messages left out) and
    ``playout.png`` (each receiver's playout delay and its target over time, on the drawn
    delays).

    Args:
        result: a finished run (from :func:`common.sim.run`).
        out_dir: directory to write into (created if missing).
        prefix: prepended to every file name, e.g. ``"smo_"``.

    Returns:
        The paths written, in the order above.
    """
    out_dir = Path(out_dir)
    title = run_title(result)
    return [
        _save(_path_figure(result, title), out_dir / f"{prefix}path.png"),
        _save(_joints_figure(result, title), out_dir / f"{prefix}joints.png"),
        _save(_errors_figure(result, title), out_dir / f"{prefix}errors.png"),
        _save(_delays_figure(result, title), out_dir / f"{prefix}delays.png"),
        _save(_playout_figure(result, title), out_dir / f"{prefix}playout.png"),
        *(
            [_save(_run_force_figure(result, title), out_dir / f"{prefix}force.png")]
            if _has_force(result)
            else []
        ),
    ]


def _has_force(result: SimResult) -> bool:
    """An object to touch, or a force-reflecting method."""
    return shows_force(result.config.environment.kind, result.config.run.method)


def _force_figure(
    title: str,
    t_m: np.ndarray,
    t_s: np.ndarray,
    f_display: np.ndarray,
    f_contact: np.ndarray,
    f_hat: np.ndarray,
    penetration_m: np.ndarray,
    passivity_m: np.ndarray,
    passivity_s: np.ndarray,
) -> Figure:
    """Displayed vs contact force, penetration and port energies (master and slave times)."""
    fig = _figure(8.0, 7.0)
    ax_f, ax_p, ax_e = fig.subplots(3, 1, sharex=True)
    ax_f.plot(t_s, np.hypot(*f_contact.T), "-", color=SLAVE_COLOR, lw=1.4,
              label="contact at the slave")  # fmt: skip
    ax_f.plot(t_m, np.hypot(*f_display.T), "--", color=MASTER_COLOR, lw=1.2,
              label="displayed at the master")  # fmt: skip
    ax_f.plot(t_s, np.hypot(*f_hat.T), ":", color="0.3", lw=1.0,
              label="slave's estimate (sent back)")  # fmt: skip
    ax_f.set_ylabel("|force| [N]", fontsize="small")
    ax_f.legend(loc="best", fontsize="x-small")
    ax_p.plot(t_s, 1e3 * np.nan_to_num(penetration_m), color=SLAVE_COLOR, lw=1.2)
    ax_p.set_ylabel("penetration [mm]", fontsize="small")
    if np.isfinite(passivity_m).any() or np.isfinite(passivity_s).any():
        ax_e.plot(t_m, passivity_m, color=MASTER_COLOR, lw=1.2, label="master port")
        ax_e.plot(t_s, passivity_s, color=SLAVE_COLOR, lw=1.2, label="slave port")
        ax_e.legend(loc="best", fontsize="x-small")
    else:
        _note(ax_e, "no energy observer (pf, smo-fr)")
    ax_e.set_ylabel("energy [J]", fontsize="small")
    ax_e.set_xlabel("time [s]")
    for ax in (ax_f, ax_p, ax_e):
        ax.grid(True, alpha=0.3)
    fig.suptitle(title, fontsize="medium")
    return fig


def _run_force_figure(result: SimResult, title: str) -> Figure:
    log = result.log
    n = _n_valid(result)
    t = log.t_s[:n]
    m, s = log.master, log.slave
    return _force_figure(
        f"Force reflection\n{title}", t, t, m.f_display_n[:n], s.f_contact_n[:n],
        s.f_ext_hat_n[:n], s.penetration_m[:n], m.passivity_j[:n], s.passivity_j[:n],
    )  # fmt: skip


def plot_contact_forces(results: Sequence[SimResult], path: Path) -> Path:
    """The contact comparison: displayed vs contact force per (object, method) [N]."""
    envs = list(dict.fromkeys(r.config.environment.kind for r in results))
    methods = list(dict.fromkeys(r.config.run.method for r in results))
    fig = _figure(3.2 * len(methods) + 1.0, 2.6 * len(envs) + 1.0)
    axes = np.atleast_2d(fig.subplots(len(envs), len(methods), sharex=True, squeeze=False))
    for result in results:
        i = envs.index(result.config.environment.kind)
        j = methods.index(result.config.run.method)
        ax = axes[i][j]
        log = result.log
        n = _n_valid(result)
        ax.plot(log.t_s[:n], np.hypot(*log.slave.f_contact_n[:n].T), "-", color=SLAVE_COLOR,
                lw=1.2, label="contact")  # fmt: skip
        ax.plot(log.t_s[:n], np.hypot(*log.master.f_display_n[:n].T), "--", color=MASTER_COLOR,
                lw=1.0, label="displayed")  # fmt: skip
        ax.axhline(result.config.reference.press_force_n, color="0.5", lw=0.6, ls=":")
        ax.set_title(f"{result.config.run.method}, {envs[i]}", fontsize="small")
        ax.grid(True, alpha=0.3)
    axes[0][0].legend(loc="best", fontsize="x-small")
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    for row in axes:
        row[0].set_ylabel("|force| [N]")
    spec = format_spec(results[0].profiles[0]) if results else ""
    fig.suptitle(f"Pressing under {spec} each way (dotted: the hand's target)", fontsize="medium")
    return _save(fig, path)


def draw_playout(
    ax: Axes,
    t_s: np.ndarray,
    offset_ns: np.ndarray,
    target_ns: np.ndarray,
    label: str,
    drawn: tuple[np.ndarray, np.ndarray] | None = None,
) -> None:
    """One receiver's playout: its delay ``D`` and target ``D*`` over time [ms].

    ``drawn`` (send time [s], one-way delay [ns]) adds the messages' delays as dots.
    """
    if drawn is not None and len(drawn[0]):
        ax.plot(drawn[0], drawn[1] / 1e6, ".", ms=1.0, color="0.7", label="message delays")
    played = offset_ns != 0.0
    if not played.any():
        _note(ax, "nothing received")
    else:
        ax.plot(t_s[played], target_ns[played] / 1e6, ":", color="k", lw=1.0, label="target")
        ax.plot(t_s[played], offset_ns[played] / 1e6, "-", color=MASTER_COLOR, lw=1.4,
                label="playout delay")  # fmt: skip
        ax.legend(loc="best", fontsize="small")
    ax.set_ylabel(f"{label} [ms]", fontsize="small")
    ax.grid(True, alpha=0.3)


def _playout_figure(result: SimResult, title: str) -> Figure:
    log = result.log
    n = _n_valid(result)
    t = log.t_s[:n]
    fig = _figure(8.0, 5.5)
    axes = fig.subplots(2, 1, sharex=True)
    rows = (
        (log.slave, log.m2s_delay_ns, "m2s (slave)"),
        (log.master, log.s2m_delay_ns, "s2m (master)"),
    )
    for ax, (cols, drawn, label) in zip(axes, rows, strict=True):
        sent = drawn[:n] >= 0
        draw_playout(ax, t, cols.playout_offset_ns[:n], cols.playout_target_ns[:n], label,
                     (t[sent], drawn[:n][sent]))  # fmt: skip
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"Receiver playout delay\n{title}", fontsize="medium")
    return fig


def _path_figure(result: SimResult, title: str) -> Figure:
    fig = _figure(6.0, 5.5)
    ax = fig.add_subplot()
    _draw_path(ax, result, legend=True)
    ax.set_title("Handle path", fontsize="medium")
    fig.suptitle(title, fontsize="medium")
    return fig


def _joints_figure(result: SimResult, title: str) -> Figure:
    log = result.log
    n = _n_valid(result)
    t = log.t_s[:n]
    fig = _figure(8.0, 5.5)
    axes = fig.subplots(2, 1, sharex=True)
    m, s = log.master, log.slave
    for i, ax in enumerate(axes):
        ax.plot(t, m.q_ref_rad[:n, i], ":", color=REFERENCE_COLOR, lw=1.2, label="reference")
        ax.plot(t, m.q_rad[:n, i], "-", color=MASTER_COLOR, lw=1.5, label="master")
        ax.plot(t, s.q_rad[:n, i], "--", color=SLAVE_COLOR, lw=1.5, label="slave")
        ax.set_ylabel(f"q{i + 1} [rad]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"Joint angles\n{title}", fontsize="medium")
    return fig


def _errors_figure(result: SimResult, title: str) -> Figure:
    log = result.log
    fig = _figure(8.0, 5.5)
    axes = fig.subplots(2, 1, sharex=True)
    panels = (
        (log.master.q_rad, "tracking q_m[j] - q_s [rad]"),
        (log.master.p_e_rad, "prediction p_est[j] - q_s [rad]"),
    )
    for ax, (a_m, label) in zip(axes, panels, strict=True):
        t, e = _aligned(result, a_m)
        if len(t) == 0:
            _note(ax, "no command applied by the slave")
        else:
            for i in range(2):
                ax.plot(t, e[:, i], color=JOINT_COLORS[i], lw=1.0, label=f"joint {i + 1}")
            ax.legend(loc="best", fontsize="small")
        ax.axhline(0.0, color="0.5", lw=0.6)
        ax.set_ylabel(label, fontsize="small")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    axes[-1].set_xlim(0.0, max((log.n - 1) * log.dt_s, log.dt_s))
    fig.suptitle(
        f"Delay-aligned errors (j = seq of the command applied)\n{title}", fontsize="medium"
    )
    return fig


def _delays_figure(result: SimResult, title: str) -> Figure:
    log = result.log
    fig = _figure(8.0, 4.5)
    axes = fig.subplots(1, 2, sharey=False)
    directions = (
        ("master to slave", log.m2s_delay_ns, result.profiles[0], MASTER_COLOR),
        ("slave to master", log.s2m_delay_ns, result.profiles[1], SLAVE_COLOR),
    )
    for ax, (name, delay_ns, profile, color) in zip(axes, directions, strict=True):
        delay_ns = np.asarray(delay_ns)
        d = delay_ns[delay_ns >= 0] / NS_PER_S
        lost = int(np.count_nonzero(delay_ns < 0))
        if d.size == 0:
            _note(ax, f"no message delivered ({lost} lost)")
        else:
            ax.hist(d, bins=min(50, max(5, int(math.sqrt(d.size)))), color=color, alpha=0.8)
            ax.axvline(float(np.mean(d)), color="k", lw=1.0, ls="--")
            ax.text(
                0.98,
                0.97,
                f"n = {d.size}, lost = {lost}\nmean = {np.mean(d):.4f} s\nstd = {np.std(d):.4f} s",
                transform=ax.transAxes,
                ha="right",
                va="top",
                fontsize="small",
            )
        ax.set_title(f"{name}\n{format_spec(profile)}", fontsize="small")
        ax.set_xlabel("one-way delay [s]")
        ax.set_ylabel("messages [-]")
        ax.grid(True, alpha=0.3)
    fig.suptitle(f"Drawn delays\n{title}", fontsize="medium")
    return fig


# --------------------------------------------------------------------------- comparisons


def _truthy(value: Any) -> bool:
    # Rows may come back from CSV, where booleans are strings.
    if isinstance(value, str):
        return value.strip().lower() in ("true", "1", "yes", "y")
    return bool(value)


def _float(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def plot_compare(rows: Sequence[Mapping[str, Any]], out_dir: Path) -> list[Path]:
    """Write ``compare.png``: delay-aligned RMS error per method, one bar group per robot.

    The y axis is logarithmic. Unstable runs (``stable`` false) are hatched and labelled
    "unstable"; a value that cannot go on a log axis (NaN, infinite, <= 0) gets no bar but
    a label. Several rows with the same robot and method give several bars of one colour.

    Args:
        rows: one dict per run with at least ``robot``, ``method`` and
            ``delay_aligned_rms_rad`` [rad]; ``stable`` (default true) and
            ``final_error_rad`` [rad] are used when present.
        out_dir: directory to write into (created if missing).

    Returns:
        ``[out_dir / "compare.png"]``.
    """
    out_dir = Path(out_dir)
    robots = list(dict.fromkeys(str(r["robot"]) for r in rows))
    methods = list(dict.fromkeys(str(r["method"]) for r in rows))
    palette = matplotlib.colormaps["tab20" if len(methods) > 10 else "tab10"]
    colors = {m: palette(i % palette.N) for i, m in enumerate(methods)}
    groups = {
        robot: sorted(
            (r for r in rows if str(r["robot"]) == robot),
            key=lambda r: methods.index(str(r["method"])),
        )
        for robot in robots
    }
    width_max = max((len(g) for g in groups.values()), default=1)
    bar_w = 0.8 / width_max

    fig = _figure(max(6.0, 1.2 + 0.45 * sum(len(g) for g in groups.values())), 4.8)
    ax = fig.add_subplot()
    values = [_float(r["delay_aligned_rms_rad"]) for r in rows]
    positive = [v for v in values if math.isfinite(v) and v > 0.0]
    if positive:
        ax.set_yscale("log")
        floor = min(positive) / 3.0
        ax.set_ylim(floor, max(positive) * 8.0)
    else:
        floor = 0.0
        ax.set_ylim(0.0, 1.0)
        _note(ax, "no finite positive error to show")
    seen: set[str] = set()
    for g, robot in enumerate(robots):
        group = groups[robot]
        x0 = g - bar_w * (len(group) - 1) / 2.0
        for b, row in enumerate(group):
            method = str(row["method"])
            x = x0 + b * bar_w
            v = _float(row["delay_aligned_rms_rad"])
            stable = _truthy(row.get("stable", True))
            drawable = math.isfinite(v) and v > 0.0
            label = method if method not in seen else None
            seen.add(method)
            if drawable:
                ax.bar(
                    x,
                    v,
                    width=bar_w * 0.92,
                    color=colors[method],
                    edgecolor="k" if not stable else colors[method],
                    hatch=None if stable else "///",
                    alpha=0.55 if not stable else 0.9,
                    label=label,
                )
            else:
                # Keep the legend entry even if this method has no bar at all.
                ax.bar(x, 0.0, width=bar_w * 0.92, color=colors[method], label=label)
            diverged = row.get("diverged_at_s") not in (None, "", "None")
            text = "" if stable else ("diverged" if diverged else "unstable")
            text = text or ("" if drawable else "n/a")
            if text:
                y = v if drawable else floor
                ax.annotate(
                    text,
                    (x, y),
                    xytext=(0, 3),
                    textcoords="offset points",
                    ha="center",
                    va="bottom",
                    rotation=90,
                    fontsize="x-small",
                )
    ax.set_xticks(range(len(robots)), robots)
    ax.set_xlim(-0.6, len(robots) - 0.4)
    ax.set_xlabel("robot")
    ax.set_ylabel("delay-aligned RMS error [rad]")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    if methods:
        # outside the axes: inside, it covered the tallest bars' "unstable" labels
        fig.legend(
            *ax.get_legend_handles_labels(),
            title="method",
            fontsize="small",
            loc="outside lower center",
            ncols=min(9, len(methods)),
        )
    fig.suptitle("Delay-aligned tracking error by method (hatched: unstable)", fontsize="medium")
    return [_save(fig, out_dir / "compare.png")]


def plot_paths_grid(
    results: Sequence[SimResult], out_dir: Path, name: str = "compare_paths.png"
) -> list[Path]:
    """Write one figure with the master and slave handle paths of several runs.

    One panel per run, titled with its method (and robot, when the runs mix robots); the
    figure title names the delay profile(s).

    Args:
        results: the runs, e.g. one per method under the same delay.
        out_dir: directory to write into (created if missing).
        name: file name of the figure.

    Returns:
        ``[out_dir / name]``.

    Raises:
        ValueError: if ``results`` is empty.
    """
    if not results:
        raise ValueError("plot_paths_grid needs at least one result")
    out_dir = Path(out_dir)
    n = len(results)
    ncols = min(n, 3)
    nrows = math.ceil(n / ncols)
    fig = _figure(3.6 * ncols + 0.4, 3.4 * nrows + 0.8)
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
    mixed_robots = len({r.config.run.robot for r in results}) > 1
    for k, (ax, result) in enumerate(zip(axes, results, strict=False)):
        _draw_path(ax, result, legend=k == 0)
        run = result.config.run
        title = f"{run.robot}, {run.method}" if mixed_robots else run.method
        if result.log.diverged:
            title += " (diverged)"
        ax.set_title(title, fontsize="medium")
    for ax in axes[n:]:
        ax.set_visible(False)
    labels = list(dict.fromkeys(profile_label(r) for r in results))
    robots = "" if mixed_robots else f"{results[0].config.run.robot}, "
    fig.suptitle(
        f"Master (solid) vs slave (dashed): {robots}delay {' | '.join(labels)}",
        fontsize="medium",
    )
    return [_save(fig, out_dir / name)]


# --------------------------------------------------------------------------- logs


def plot_log(acc: dict[str, Any], summary: dict[str, Any], out: Path) -> list[Path]:
    """Paper figures from logs (paths: Figs. 4-6, 8; joints: Fig. 9) and realized delays.

    Args:
        acc: What :func:`tools.replay.report.collect` gathered.
        summary: Its :func:`tools.replay.report.build_summary`.
        out: Directory to write into.

    Returns:
        ``path.png``, ``joints.png``, ``delays.png``, ``playout.png`` in ``out``, and
        ``force.png`` for an object or a force-reflecting method.
    """
    title = (
        f"{summary.get('robot')}, {summary.get('method')}, delay "
        f"{summary.get('delay_m2s')} / {summary.get('delay_s2m')}"
    )
    # master: stamp, q, x, q_ref, x_ref, f_display, passivity; slave: stamp, q, x,
    # f_contact, f_ext_hat, penetration, passivity
    m = np.asarray(acc["plot_m"].rows, dtype=float).reshape(-1, 12)
    s = np.asarray(acc["plot_s"].rows, dtype=float).reshape(-1, 11)
    t0 = m[0, 0] if len(m) else (s[0, 0] if len(s) else 0.0)
    paths = []
    fig = _figure(6.0, 5.5)
    ax = fig.add_subplot()
    if len(m):
        ax.plot(m[:, 7], m[:, 8], ":", color=REFERENCE_COLOR, lw=1.2, label="reference")
        ax.plot(m[:, 3], m[:, 4], "-", color=MASTER_COLOR, lw=1.5, label="master")
    if len(s):
        ax.plot(s[:, 3], s[:, 4], "--", color=SLAVE_COLOR, lw=1.5, label="slave")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    if len(m) or len(s):
        ax.legend(loc="best", fontsize="small")
    else:
        _note(ax, "no master or slave state in the log")
    fig.suptitle(f"Handle path (log)\n{title}", fontsize="medium")
    paths.append(_save(fig, out / "path.png"))

    fig = _figure(8.0, 5.5)
    axes = fig.subplots(2, 1, sharex=True)
    for i, ax in enumerate(axes):
        if len(m):
            tm = (m[:, 0] - t0) / NS_PER_S
            ax.plot(tm, m[:, 5 + i], ":", color=REFERENCE_COLOR, lw=1.2, label="reference")
            ax.plot(tm, m[:, 1 + i], "-", color=MASTER_COLOR, lw=1.5, label="master")
        if len(s):
            ax.plot(
                (s[:, 0] - t0) / NS_PER_S,
                s[:, 1 + i],
                "--",
                color=SLAVE_COLOR,
                lw=1.5,
                label="slave",
            )  # noqa: E501
        ax.set_ylabel(f"q{i + 1} [rad]")
        ax.grid(True, alpha=0.3)
    if len(m) or len(s):
        axes[0].legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"Joint angles (log)\n{title}", fontsize="medium")
    paths.append(_save(fig, out / "joints.png"))

    fig = _figure(10.0, 7.0)
    axes = fig.subplots(2, 2)
    for col, (d, color) in enumerate((("m2s", MASTER_COLOR), ("s2m", SLAVE_COLOR))):
        acc_d = acc["delays"][d]
        edges, counts = acc_d.histogram()
        st = summary["realized_delay"][d]
        conf = st.get("configured", {})
        ax_h, ax_c = axes[0][col], axes[1][col]
        stats = ""
        if counts.size == 0:
            _note(ax_h, "no delivered message")
            _note(ax_c, "no delivered message")
        else:
            width = edges[1] - edges[0] if len(edges) > 1 else 1e-5
            # rebin to at most 100 bars
            k = max(1, int(math.ceil(len(counts) / 100)))
            pad = (-len(counts)) % k
            c2 = np.concatenate([counts, np.zeros(pad, dtype=counts.dtype)]).reshape(-1, k).sum(1)
            e2 = edges[0] + np.arange(len(c2)) * width * k
            dens = c2 / (c2.sum() * width * k)
            ax_h.bar(
                e2, dens, width=width * k, align="edge", color=color, alpha=0.8, label="realized"
            )  # noqa: E501
            mean_c, std_c = conf.get("mean_s"), conf.get("std_s")
            if mean_c is not None and std_c:
                x = np.linspace(e2[0], e2[-1] + width * k, 200)
                pdf = np.exp(-0.5 * ((x - mean_c) / std_c) ** 2) / (std_c * math.sqrt(2 * math.pi))
                ax_h.plot(x, pdf, "k--", lw=1.0, label="configured N(mean, std)")
            ax_h.legend(loc="best", fontsize="small")
            # the statistics go in the title: as text in the axes the legend covered them
            stats = (
                f"n = {st['count']}, lost = {st['lost']}, reordered = {st['reordered']}, "
                f"mean = {st['mean_s']:.4f} s, std = {st['std_s']:.4f} s"
            )
            cdf = np.cumsum(counts) / counts.sum()
            ax_c.plot(edges + width, cdf, color=color, lw=1.5, label="realized")
            if mean_c is not None and std_c:
                x = np.linspace(edges[0], edges[-1] + width, 200)
                z = (x - mean_c) / (std_c * math.sqrt(2))
                ax_c.plot(
                    x, 0.5 * (1 + np.vectorize(math.erf)(z)), "k--", lw=1.0, label="configured"
                )  # noqa: E501
            ax_c.legend(loc="best", fontsize="small")
        ax_h.set_title(f"{d}: {conf.get('spec')}\n{stats}", fontsize="small")
        ax_h.set_xlabel("one-way delay [s]")
        ax_h.set_ylabel("density [1/s]")
        ax_c.set_xlabel("one-way delay [s]")
        ax_c.set_ylabel("CDF [-]")
        for ax in (ax_h, ax_c):
            ax.grid(True, alpha=0.3)
    fig.suptitle(f"Realized one-way delays (sent -> delivered, by seq)\n{title}", fontsize="medium")
    paths.append(_save(fig, out / "delays.png"))

    fig = _figure(8.0, 5.5)
    axes = fig.subplots(2, 1, sharex=True)
    for ax, d, label in zip(axes, ("m2s", "s2m"), ("m2s (slave)", "s2m (master)"), strict=True):
        rows = np.asarray(acc["plot_playout"][d].rows, dtype=float).reshape(-1, 3)
        draw_playout(ax, (rows[:, 0] - t0) / NS_PER_S, rows[:, 1], rows[:, 2], label)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(
        f"Receiver playout delay (receiver clock minus sender clock)\n{title}", fontsize="medium"
    )
    paths.append(_save(fig, out / "playout.png"))

    if shows_force(summary.get("environment", "free"), summary.get("method")):
        tm, ts = (m[:, 0] - t0) / NS_PER_S, (s[:, 0] - t0) / NS_PER_S
        fig = _force_figure(
            f"Force reflection (log)\n{title}", tm, ts, m[:, 9:11], s[:, 5:7], s[:, 7:9],
            s[:, 9], m[:, 11], s[:, 10],
        )  # fmt: skip
        paths.append(_save(fig, out / "force.png"))
    return paths
