"""`pointd analyze`: a report (markdown, PNG plots, JSON) of recorded sessions.

The plots follow the thesis's figures: distance to target over time per segment with the
mean curve per group (Figs 3.7, 6.6), trajectories in plan and side view (Figs 3.9, 3.10,
6.3), time to target and relative length per segment (Fig 6.4), per-subject medians and
means of two groups against each other (Fig 3.8), the landing error with its
radial and tangential parts (Fig 6.2), and the localization residual and estimate error
over time. The tables give per-session segments, per-subject medians and means per group
(Table 3.1) and the paired Wilcoxon signed-rank tests (see pointd.record.analysis.compare).
matplotlib (the `analysis` extra) draws with the Agg backend: no display needed.
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from pointd.record.analysis import (
    LANDING_METRICS,
    SEGMENT_METRICS,
    SessionAnalysis,
    analyze_recording,
    compare,
    group_label,
    mean_curve,
)
from pointd.runtime import versions

log = logging.getLogger(__name__)

#: File names of the plots in the output folder.
PLOTS = {
    "distance": "distance-to-target.png",
    "trajectories": "trajectories.png",
    "segments": "segments.png",
    "subjects": "per-subject.png",
    "landing": "landing-error.png",
    "localization": "localization.png",
}
METRIC_LABELS = {
    "relative_length": "trajectory length [relative to straight line]",
    "time_to_target_s": "time to target [s]",
    "landing_error_m": "landing error [m]",
    "landing_radial_abs_m": "radial |error| [m]",
    "landing_tangential_abs_m": "tangential |error| [m]",
}


def _pyplot() -> Any:
    try:
        import matplotlib
    except ImportError as exc:  # an optional extra
        raise RuntimeError(
            "pointd analyze needs matplotlib: pip install 'pointd[analysis]'"
        ) from exc
    if problem := versions.problem("matplotlib", needed_by="pointd analyze"):
        raise RuntimeError(problem)
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _groups(
    analyses: Sequence[SessionAnalysis], group: str | None
) -> dict[str, list[SessionAnalysis]]:
    out: dict[str, list[SessionAnalysis]] = {}
    for a in analyses:
        out.setdefault(group_label(a, group), []).append(a)
    return dict(sorted(out.items()))


def _color(i: int) -> str:
    return f"C{i % 10}"


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return path


# ----------------------------------------------------------------------------- plots


def plot_distance(
    analyses: Sequence[SessionAnalysis], path: Path, group: str | None
) -> Path | None:
    """Distance to target over time: every segment per group, then the groups' means."""
    groups = {g: [s for a in v for s in a.segments] for g, v in _groups(analyses, group).items()}
    groups = {g: v for g, v in groups.items() if v}
    if not groups:
        return None
    plt = _pyplot()
    n = len(groups)
    cols = n + 1 if n > 1 else 1  # a panel comparing the means when there are groups
    fig, axes = plt.subplots(1, cols, figsize=(4.6 * cols, 3.6), sharey=True, squeeze=False)
    axes = axes[0]
    for i, (g, segs) in enumerate(groups.items()):
        ax = axes[i]
        for s in segs:
            ax.plot(s.times, s.distance, color=_color(i), alpha=0.35, lw=0.9)
        grid, mean, _ = mean_curve([(s.times, s.distance) for s in segs])
        ax.plot(grid, mean, color="k", lw=1.6, label="mean")
        ax.set_title(f"{g} (N = {len(segs)})" if n > 1 else f"all segments (N = {len(segs)})")
        ax.legend(loc="upper right", fontsize=8)
        if n > 1:
            axes[-1].plot(grid, mean, color=_color(i), lw=1.8, label=g)
    axes[0].set_ylabel("distance to target [m]")
    if n > 1:
        axes[-1].set_title("mean over segments")
        axes[-1].legend(fontsize=8)
    for ax in axes:
        ax.set_xlabel("time since t0 [s]")
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0)
    return _save(fig, path)


def plot_trajectories(
    analyses: Sequence[SessionAnalysis], path: Path, group: str | None
) -> Path | None:
    """Segment trajectories in plan view (x-y) and side view (distance from user vs height)."""
    groups = {g: v for g, v in _groups(analyses, group).items() if any(a.segments for a in v)}
    if not groups:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(len(groups), 2, figsize=(10, 4.6 * len(groups)), squeeze=False)
    for row, (g, sessions) in enumerate(groups.items()):
        plan, side = axes[row]
        targets: dict[str, np.ndarray] = {}
        for k, a in enumerate(sessions):  # one colour and one legend entry per session
            targets.update(a.targets)
            c = _color(k)
            for j, s in enumerate(a.segments):
                p = s.positions
                label = f"{a.name} ({len(a.segments)} segments)" if j == 0 else None
                plan.plot(p[:, 0], p[:, 1], color=c, lw=0.9, alpha=0.8, label=label)
                side.plot(np.hypot(p[:, 0], p[:, 1]), p[:, 2], color=c, lw=0.9, alpha=0.8)
        for name, t in targets.items():
            plan.plot(t[0], t[1], "k+", ms=12, mew=1.5)
            plan.annotate(name, (t[0], t[1]), xytext=(4, 4), textcoords="offset points")
            side.plot(math.hypot(t[0], t[1]), t[2], "k+", ms=12, mew=1.5)
            side.annotate(
                name, (math.hypot(t[0], t[1]), t[2]), xytext=(4, 4), textcoords="offset points"
            )
        plan.plot(0, 0, "k*", ms=14)
        side.plot([0, 0], [0, 1.83], "k-", lw=4, alpha=0.5)
        plan.set_aspect("equal", adjustable="datalim")
        plan.set_title(f"{g}: plan view (user = star)")
        plan.set_xlabel("x [m]")
        plan.set_ylabel("y [m]")
        side.set_title(f"{g}: side view (user = bar)")
        side.set_xlabel("horizontal distance from the user [m]")
        side.set_ylabel("height [m]")
        for ax in (plan, side):
            ax.grid(alpha=0.3)
        plan.legend(fontsize=7, loc="best")
    return _save(fig, path)


def _boxes(ax: Any, data: dict[str, list[float]], title: str) -> None:
    """A box per column with at least two values (a box of one value says nothing); every
    value is drawn as a dot, and each column is labelled with its n."""
    names = list(data)
    vals = [data[n] for n in names]
    boxed = [i for i, v in enumerate(vals) if len(v) >= 2]
    if boxed:
        ax.boxplot([vals[i] for i in boxed], positions=[i + 1 for i in boxed], showmeans=True)
    ax.set_xlim(0.5, max(len(names), 1) + 0.5)  # an empty panel says so, not a singular axis
    if not names:
        ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center")
    ax.set_xticks(
        range(1, len(names) + 1), [f"{n}\nn={len(v)}" for n, v in zip(names, vals, strict=True)],
        rotation=20,
    )  # fmt: skip
    for i, v in enumerate(vals):
        ax.plot(np.full(len(v), i + 1.0), v, ".", color=_color(i), alpha=0.6)
    ax.set_title(title)
    ax.grid(alpha=0.3, axis="y")


def plot_segments(
    analyses: Sequence[SessionAnalysis], path: Path, group: str | None
) -> Path | None:
    """Time to target and relative length per segment index and group (Fig 6.4 style)."""
    groups = _groups(analyses, group)
    cols: dict[str, dict[tuple, list[float]]] = {k: {} for k in SEGMENT_METRICS}
    for g, sessions in groups.items():
        for a in sessions:
            for s in a.segments:
                label = f"{s.segment.start}-{s.segment.end}" + (f"\n{g}" if group else "")
                for k, attr in SEGMENT_METRICS.items():
                    v = getattr(s.segment, attr)
                    if v is not None and math.isfinite(v):  # by group, then flight order
                        cols[k].setdefault((g, s.segment.index, label), []).append(v)
    if not any(cols.values()):
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, (k, data) in zip(axes, cols.items(), strict=True):
        _boxes(ax, {key[2]: v for key, v in sorted(data.items())}, METRIC_LABELS[k])
    return _save(fig, path)


def plot_subjects(comparison: dict, path: Path) -> Path | None:
    """Per-subject medians (dots) and means (crosses) of group A vs group B (Fig 3.8).

    Error bars span the 25th to 75th percentile; points below the diagonal are better in B.
    """
    groups = comparison["groups"]
    keys = [k for k in SEGMENT_METRICS if all(comparison["overall"][g][k]["n"] for g in groups[:2])]
    if len(groups) < 2 or not keys:
        return None
    ga, gb = groups[:2]
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(keys), figsize=(4.6 * len(keys), 4.4), squeeze=False)
    for ax, k in zip(axes[0], keys, strict=False):
        lo, hi = math.inf, -math.inf
        for s in comparison["subjects"]:
            a = comparison["per_subject"][s].get(ga, {}).get(k)
            b = comparison["per_subject"][s].get(gb, {}).get(k)
            if not a or not b or not a["n"] or not b["n"]:
                continue
            xerr = [[a["median"] - a["p25"]], [a["p75"] - a["median"]]]
            yerr = [[b["median"] - b["p25"]], [b["p75"] - b["median"]]]
            ax.errorbar(a["median"], b["median"], xerr=xerr, yerr=yerr, fmt="ko", ms=4, lw=0.7)
            ax.plot(a["mean"], b["mean"], "bx", ms=7)
            lo = min(lo, a["p25"], b["p25"], a["mean"], b["mean"])
            hi = max(hi, a["p75"], b["p75"], a["mean"], b["mean"])
        if math.isfinite(lo):
            pad = 0.05 * (hi - lo or 1.0)
            ax.plot([lo - pad, hi + pad], [lo - pad, hi + pad], "k--", lw=0.8)
        ax.set_xlabel(f"{ga}")
        ax.set_ylabel(f"{gb}")
        ax.set_title(METRIC_LABELS[k], fontsize=10)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_landing(analyses: Sequence[SessionAnalysis], path: Path, group: str | None) -> Path | None:
    """Landing error and its radial and tangential parts per group (Fig 6.2)."""
    parts = {"error": {}, "radial": {}, "tangential": {}}
    for g, sessions in _groups(analyses, group).items():
        for a in sessions:
            for s in a.segments:
                le = s.segment.landing
                if le is not None:
                    parts["error"].setdefault(g, []).append(le.error)
                    parts["radial"].setdefault(g, []).append(le.radial)
                    parts["tangential"].setdefault(g, []).append(le.tangential)
    if not parts["error"]:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(11, 4), sharey=True)
    titles = ("landing error [m]", "radial part [m] (+ = beyond)", "tangential part [m] (+ = left)")
    for ax, (_, data), title in zip(axes, parts.items(), titles, strict=True):
        _boxes(ax, data, title)
        ax.axhline(0.0, color="k", lw=0.8)
    return _save(fig, path)


def plot_localization(analyses: Sequence[SessionAnalysis], path: Path) -> Path | None:
    """Residual over time and, with ground truth, the estimate's error over time."""
    traces = [(a, loc) for a in analyses for loc in a.localization if len(loc.times)]
    if not traces:
        return None
    with_truth = any(loc.truth is not None for _, loc in traces)
    plt = _pyplot()
    n = 3 if with_truth else 1
    fig, axes = plt.subplots(1, n, figsize=(4.6 * n, 3.8), squeeze=False)
    axes = axes[0]
    for i, (a, loc) in enumerate(traces):
        t0 = loc.started_t if loc.started_t is not None else float(loc.times[0])
        t = loc.times - t0
        mark = "" if loc.identified_t is not None else " (not chosen)"
        label = f"{a.name}:{loc.robot}{mark}"
        style = "-" if loc.identified_t is not None else ":"
        axes[0].plot(t, loc.residual_deg, style, color=_color(i), label=label)
        err = loc.errors()
        if err is not None:
            axes[1].plot(t, err["translation_m"], style, color=_color(i), label=label)
            axes[2].plot(t, err["yaw_deg"], style, color=_color(i), label=label)
        # the identification itself, as the report's table gives it: the curves end there
        final = loc.final()
        if loc.identified_t is not None:
            ti = loc.identified_t - t0
            values = (final.get("residual_deg"), final.get("translation_m"), final.get("yaw_deg"))
            for ax, v in zip(axes, values, strict=False):
                if v is not None and math.isfinite(v) and v > 0:
                    ax.plot([ti], [v], "o", color=_color(i), ms=5)
        for ax in axes:
            if loc.identified_t is not None:
                ax.axvline(loc.identified_t - t0, color=_color(i), lw=0.8, alpha=0.6)
    axes[0].set_ylabel("residual [deg]")
    axes[0].set_title("localization residual")
    if with_truth:
        axes[1].set_ylabel("translation error [m]")
        axes[1].set_title("estimate convergence: translation")
        axes[2].set_ylabel("yaw error [deg]")
        axes[2].set_title("estimate convergence: yaw")
    for ax in axes:
        ax.set_xlabel("time since localization start [s]")
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=7)
    return _save(fig, path)


# ----------------------------------------------------------------------------- text


def _f(v: object, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def markdown(analyses: Sequence[SessionAnalysis], comparison: dict, plots: dict[str, Path]) -> str:
    """The report as markdown (plots referenced by file name)."""
    lines = ["# pointd session analysis", ""]
    lines += ["| recording | scenario | task | segments | trajectory | subject | group |"]
    lines += ["|---|---|---|---|---|---|---|"]
    for a in analyses:
        subject = group_label(a, comparison["subject"], a.name)
        g = group_label(a, comparison["group"])
        flag = " (cut short)" if a.truncated else ""
        lines.append(
            f"| {a.name}{flag} | {a.info.get('scenario', '-')} | {a.task} ({a.segmentation}) "
            f"| {len(a.segments)} | {a.track_source} | {subject} | {g} |"
        )
    lines.append("")
    if any(a.segments for a in analyses):
        lines += ["## Segments (Table 3.1 measures, ch. 6.4.1 landing error)", ""]
        lines += [
            "| recording | segment | time to target [s] | length [m] | straight [m] | relative"
            " | landing error [m] | radial [m] | tangential [m] |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for a in analyses:
            for s in a.segments:
                g = s.segment
                le = g.landing
                lines.append(
                    f"| {a.name} | {g.index}: {g.start}->{g.end} | {_f(g.time_to_target)} "
                    f"| {_f(g.path_length)} | {_f(g.straight)} | {_f(g.relative_length)} "
                    f"| {_f(le and le.error)} | {_f(le and le.radial)} | {_f(le and le.tangential)} |"
                )
        lines.append("")
    finals = [(a, a.landing) for a in analyses if a.landing is not None]
    if finals:
        lines += ["Final landing on the landing spot:", ""]
        for a, le in finals:
            lines.append(
                f"- {a.name}: {le.error:.3f} m (radial {le.radial:+.3f}, tangential {le.tangential:+.3f})"
            )
        lines.append("")
    locs = [(a, loc.final()) for a in analyses for loc in a.localization]
    if locs:
        lines += ["## Localization", ""]
        lines += [
            "| recording | robot | chosen | duration [s] | residual [deg] | translation error [m]"
            " | yaw error [deg] | head error [m] (4.4.4) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for a, f in locs:
            lines.append(
                f"| {a.name} | {f['robot']} | {'yes' if f['identified'] else 'no'} "
                f"| {_f(f.get('duration_s'))} | {_f(f.get('residual_deg'))} "
                f"| {_f(f.get('translation_m'), 3)} | {_f(f.get('yaw_deg'))} | {_f(f.get('head_m'), 3)} |"
            )
        lines.append("")
    lines += _comparison_md(comparison)
    if plots:
        lines += ["## Plots", ""]
        for p in plots.values():
            lines += [f"![{p.stem}]({p.name})", ""]
    return "\n".join(lines)


def _has(c: dict, subject: str, group: str, key: str) -> bool:
    v = c["per_subject"].get(subject, {}).get(group, {}).get(key)
    return bool(v and v["n"])


def _comparison_md(c: dict) -> list[str]:
    groups = c["groups"]
    lines: list[str] = []
    for k in (*SEGMENT_METRICS, *LANDING_METRICS):
        having = [g for g in groups if c["overall"][g][k]["n"]]
        if not having:
            continue
        if not lines:
            lines = [f"## Per subject, grouped by {c['group'] or '-'} (Table 3.1)", ""]
        lines += [f"{METRIC_LABELS[k]}, median / mean:", ""]
        lines += ["| subject | " + " | ".join(having) + " |", "|---|" + "---|" * len(having)]
        subjects = [s for s in c["subjects"] if any(_has(c, s, g, k) for g in having)]
        for s in [*subjects, "all"]:
            cells = []
            for g in having:
                v = (
                    c["overall"][g][k]
                    if s == "all"
                    else c["per_subject"].get(s, {}).get(g, {}).get(k)
                )
                cells.append("-" if not v or not v["n"] else f"{v['median']:.2f} / {v['mean']:.2f}")
            lines.append(f"| {s} | " + " | ".join(cells) + " |")
        lines.append("")
    if c["wilcoxon"]:
        lines += ["Paired Wilcoxon signed-rank tests (per-subject medians):", ""]
        for k, t in c["wilcoxon"].items():
            res = (
                f"W = {t['statistic']:.1f}, p = {t['p']:.3g}"
                if t["p"] is not None
                else t.get("reason", "-")
            )
            lines.append(f"- {METRIC_LABELS[k]}: {t['a']} vs {t['b']}, n = {t['n']}: {res}")
        lines.append("")
    return lines


# ----------------------------------------------------------------------------- output


def write_report(
    analyses: Sequence[SessionAnalysis],
    out: str | Path,
    *,
    group: str | None = None,
    subject: str = "subject",
) -> dict[str, Path]:
    """Write report.md, report.json and the PNG plots into `out`; returns the written paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    comparison = compare(analyses, group=group, subject=subject)
    makers: dict[str, Callable[[], Path | None]] = {
        "distance": lambda: plot_distance(analyses, out / PLOTS["distance"], group),
        "trajectories": lambda: plot_trajectories(analyses, out / PLOTS["trajectories"], group),
        "segments": lambda: plot_segments(analyses, out / PLOTS["segments"], group),
        "subjects": lambda: plot_subjects(comparison, out / PLOTS["subjects"]),
        "landing": lambda: plot_landing(analyses, out / PLOTS["landing"], group),
        "localization": lambda: plot_localization(analyses, out / PLOTS["localization"]),
    }
    plots = {k: p for k, make in makers.items() if (p := make()) is not None}
    md = out / "report.md"
    md.write_text(markdown(analyses, comparison, plots))
    js = out / "report.json"
    doc = {
        "sessions": [a.to_dict() for a in analyses],
        "comparison": comparison,
        "plots": {k: p.name for k, p in plots.items()},
    }
    js.write_text(json.dumps(_finite(doc), indent=2, default=_json_default, allow_nan=False))
    return {"markdown": md, "json": js, **plots}


def _finite(v: object) -> object:
    """A copy with NaN/inf floats as None (JSON has no NaN; e.g. a zero-length straight) and
    the others to 10 significant digits (53.48, not 53.480000000000004)."""
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite(x) for x in v]
    if isinstance(v, float | np.floating):
        return float(f"{float(v):.10g}") if math.isfinite(v) else None
    return v


def tidy_json(v: object, decimals: int = 4) -> object:
    """What `pointd sim --json` prints: floats rounded to `decimals` (0.1 mm, 0.1 ms: below
    anything the metrics resolve), NaN/inf as None."""
    if isinstance(v, dict):
        return {k: tidy_json(x, decimals) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [tidy_json(x, decimals) for x in v]
    if isinstance(v, float | np.floating):
        return round(float(v), decimals) if math.isfinite(v) else None
    return v


def _json_default(v: object) -> object:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return str(v)


class ReadProgress:
    """Progress of reading one recording: an updating line on a terminal, else one line per file."""

    def __init__(self, stream: IO[str], index: int, total: int, name: str) -> None:
        self.stream = stream
        self.prefix = f"[{index}/{total}] reading {name}"
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self.last = -1

    def __call__(self, fraction: float) -> None:
        """Show `fraction` read (terminal only: logs would fill up)."""
        pct = int(fraction * 100)
        if self.tty and pct != self.last:
            self.last = pct
            self.stream.write(f"\r{self.prefix}: {pct:3d}%")
            self.stream.flush()

    def done(self, text: str) -> None:
        """End the line with a summary."""
        end = "\r" if self.tty else ""
        self.stream.write(f"{end}{self.prefix}: {text} ({time.perf_counter() - self.t0:.1f} s)\n")
        self.stream.flush()


def run_cli(
    recordings: Sequence[str],
    out: str,
    group: str | None = None,
    subject: str = "subject",
    stream: IO[str] | None = None,
) -> int:
    """Entry point of `pointd analyze`: 0 on success, 2 if a recording cannot be read."""
    stream = stream if stream is not None else sys.stderr
    analyses = []
    for i, path in enumerate(recordings, 1):
        prog = ReadProgress(stream, i, len(recordings), Path(path).name)
        try:
            a = analyze_recording(path, progress=prog)
        except (OSError, ValueError) as exc:
            stream.write(f"\npointd analyze: cannot read {path}: {exc}\n")
            return 2
        prog.done(f"{a.task}, {len(a.segments)} segments, {len(a.localization)} localizations")
        analyses.append(a)
    try:
        written = write_report(analyses, out, group=group, subject=subject)
    except RuntimeError as exc:
        stream.write(f"pointd analyze: {exc}\n")
        return 2
    stream.write(f"report: {written['markdown']}\n")
    for k, p in written.items():
        if k not in ("markdown",):
            stream.write(f"  {p}\n")
    return 0
