"""The run's figure (matplotlib, Agg): a correction's intensity trace, a training's learning curve.

`GET /api/v1/runs/{id}/plot.png` and `beamtune runs plot ID --out FILE` return these bytes.
"""

from __future__ import annotations

import io
import threading
from typing import Any

THRESHOLD = 0.95
_LOCK = threading.Lock()  # pyplot's state is global: one figure at a time per process


def run_figure_png(run: dict[str, Any], series: dict[str, Any]) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    title = f"run {run['id']}: {run['kind']} {run['algorithm']} on {run['machine']} ({run['status']})"
    with _LOCK:
        if run["kind"] == "train":
            fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
            eps = [e for e in series["episodes"] if e["length"]]
            x = [e["real_steps"] for e in eps]
            top.plot(x, [e["success_rate"] for e in eps], marker=".", color="tab:green")
            top.set_ylabel(f"success rate (last {10} ep.)")
            top.set_ylim(-0.05, 1.05)
            bottom.plot(x, [e["length"] for e in eps], marker=".", color="tab:blue")
            bottom.set_ylabel("episode length")
            bottom.set_xlabel("real machine steps")
            top.set_title(title, fontsize=10)
            for ax in (top, bottom):
                ax.grid(alpha=0.3)
        else:
            fig, ax = plt.subplots(figsize=(7, 4))
            pts = [p for p in series["points"] if p["intensity"] is not None]
            ax.plot([p["step"] for p in pts], [p["intensity"] for p in pts], marker="o", ms=3, color="tab:orange")
            ax.axhline(THRESHOLD, color="grey", ls="--", lw=1, label=f"threshold {THRESHOLD}")
            ax.set_xlabel("real machine step")
            ax.set_ylabel("intensity / reference")
            ax.set_title(title, fontsize=10)
            ax.grid(alpha=0.3)
            ax.legend(loc="lower right")
        fig.tight_layout()
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png", dpi=100)
        plt.close(fig)
    return buffer.getvalue()
