"""The run's figure (matplotlib, Agg): a correction's or verification's intensity trace, a training's
learning curve.

`GET /api/v1/runs/{id}/plot.png` and `beamtune plot ID --out FILE` return these bytes. The traces draw
what the page's chart draws (service/web/static/app.js): one line per episode, not joined to the
next, each from its starting point (the intensity before its first step, at the real steps before
it: step 0 for the first); integer step ticks; a training's curve leaves out the episode still
running. A verification's title and legend give its success rate.

`run_figure` builds a `matplotlib.figure.Figure` without pyplot: no global state to lock, and the
server's first figure skips pyplot's import.
"""

from __future__ import annotations

import io
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

from service.runs.requests import VerifyOptions

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

THRESHOLD = 0.95
EPISODE_GID = "episode"  # gid prefix of each episode's line (`episode 3`): what tests and readers look for
COLOURS = {True: "tab:green", False: "tab:red", None: "tab:orange"}  # reached, not reached, still running
LABELS = {True: "reached", False: "not reached", None: "running"}


def episode_traces(series: dict[str, Any], initial_intensity: float | None = None) -> list[dict[str, Any]]:
    """Each episode's trace as {index, success, ended, x, y}: its starting point, then its steps.

    Points without an episode row (none was recorded) form one trace from step 0 at
    `initial_intensity`, when given."""
    by_id = {e["id"]: e for e in series["episodes"]}
    traces: list[dict[str, Any]] = []
    current: dict[str, Any] | None = None
    for p in series["points"]:
        if current is None or p["episode"] != current["episode"]:
            e = by_id.get(p["episode"])
            start, first = (e["start_step"], e["initial_intensity"]) if e else (p["step"] - 1, initial_intensity)
            current = {"episode": p["episode"], "index": e["index"] if e else len(traces),
                       "success": e["success"] if e and e["ended"] else None, "ended": bool(e and e["ended"]),
                       "x": [] if first is None else [start], "y": [] if first is None else [first]}
            traces.append(current)
        if p["intensity"] is not None:
            current["x"].append(p["step"])
            current["y"].append(p["intensity"])
    seen = {t["episode"] for t in traces}
    for e in series["episodes"]:  # an episode that started at the target takes no step: its start alone
        if e["id"] not in seen and e["initial_intensity"] is not None:
            traces.append({"episode": e["id"], "index": e["index"], "success": e["success"] if e["ended"] else None,
                           "ended": e["ended"], "x": [e["start_step"]], "y": [e["initial_intensity"]]})
    return sorted(traces, key=lambda t: (t["x"][0] if t["x"] else 0, t["index"]))


def success_words(series: dict[str, Any]) -> str | None:
    """'success 17 of 20 episodes (0.85)' over the ended episodes; None before the first has ended."""
    ended = [e for e in series["episodes"] if e["ended"]]
    if not ended:
        return None
    won = sum(1 for e in ended if e["success"])
    return f"success {won} of {len(ended)} episodes ({won / len(ended):.2f})"


def _integer_steps(axes: Iterable[Axes]) -> None:
    from matplotlib.ticker import MaxNLocator

    for ax in axes:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))


def _training(fig: Figure, series: dict[str, Any]) -> Axes:
    from matplotlib.ticker import MaxNLocator

    top, bottom = fig.subplots(2, 1, sharex=True)
    eps = [e for e in series["episodes"] if e["length"] and e["ended"]]  # not the episode still running
    x = [e["real_steps"] for e in eps]
    top.plot(x, [e["success_rate"] for e in eps], marker=".", color="tab:green")
    top.set_ylabel("success rate (last 10 ep.)")
    top.set_ylim(-0.05, 1.05)
    bottom.plot(x, [e["length"] for e in eps], marker=".", color="tab:blue")
    bottom.set_ylabel("episode length")
    bottom.set_xlabel("real machine steps")
    bottom.yaxis.set_major_locator(MaxNLocator(integer=True))
    bottom.set_ylim(bottom=0)  # whole steps from 0: a flat curve of 10-step episodes shows no 9.45..10.55
    bottom.set_xlim(left=0)  # from the start of the training
    _integer_steps((top, bottom))
    return top


def _intensity(fig: Figure, run: dict[str, Any], series: dict[str, Any]) -> Axes:
    ax = fig.subplots()
    traces = episode_traces(series, (run.get("metrics") or {}).get("initial_intensity"))
    labelled: set[bool | None] = set()
    counts = {key: sum(1 for t in traces if t["success"] is key) for key in COLOURS}
    for t in traces:
        key = t["success"]
        label = None
        if run["kind"] == "verify" and key not in labelled:
            label = f"{LABELS[key]} ({counts[key]})"
            labelled.add(key)
        ax.plot(t["x"], t["y"], marker="o", ms=3, color=COLOURS[key], label=label, gid=f"{EPISODE_GID} {t['index']}")
    starts = [t for t in traces if t["x"]]
    ax.scatter([t["x"][0] for t in starts], [t["y"][0] for t in starts], marker="^", s=40, color="black",
               zorder=3, label="starting point")
    ax.axhline(THRESHOLD, color="grey", ls="--", lw=1, label=f"threshold {THRESHOLD}")
    ax.set_xlabel("real machine step")
    ax.set_ylabel("intensity / reference")
    _integer_steps((ax,))
    ax.legend(loc="lower right", fontsize=8)
    return ax


def run_figure(run: dict[str, Any], series: dict[str, Any]) -> Figure:
    """The figure of `run` (a RunOut as JSON) from its series (service.runs.series.run_series)."""
    from matplotlib.figure import Figure

    title = f"run {run['id']}: {run['kind']} {run['algorithm']} on {run['machine']} ({run['status']})"
    if run["kind"] == "train":
        fig = Figure(figsize=(7, 5.5))
        top = _training(fig, series)
    else:
        fig = Figure(figsize=(7, 4))
        top = _intensity(fig, run, series)
    words = success_words(series) if run["kind"] == "verify" else run.get("outcome")
    if run["kind"] == "verify" and words:  # while it runs too: the episodes ended so far
        target = (run.get("metrics") or {}).get("target", VerifyOptions.model_validate(
            run.get("options") or {}).target_success_rate)
        words += f", target {float(target):.2f}" if target is not None else ""
    if words:
        title += f"\n{words}"
    top.set_title(title, fontsize=10)
    for ax in fig.axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def run_figure_png(run: dict[str, Any], series: dict[str, Any]) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = run_figure(run, series)
    buffer = io.BytesIO()
    FigureCanvasAgg(fig).print_png(buffer)
    return buffer.getvalue()
