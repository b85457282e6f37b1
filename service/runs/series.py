"""What a run looks like as data: intensity per real step and its episodes (the live view, plots, SSE).

Derived from the replay store (transitions and episodes rows), so it is the same for a run
still in progress, one that failed, and one that finished — and needs nothing from the job.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.db.models import Episode, Run, TransitionRow

WINDOW = 10  # episodes in the rolling success rate of a training curve


def points(session: Session, run_id: int, after_id: int = 0, offset: int = 0) -> list[dict[str, Any]]:
    """Transitions with id > after_id as {id, step, intensity, episode}; `offset` = steps already sent."""
    rows = session.execute(
        select(TransitionRow.id, TransitionRow.intensity, TransitionRow.episode_id)
        .where(TransitionRow.run_id == run_id, TransitionRow.id > after_id).order_by(TransitionRow.id)
    ).all()
    return [{"id": int(r.id), "step": offset + i + 1, "intensity": None if r.intensity is None else float(r.intensity),
             "episode": r.episode_id} for i, r in enumerate(rows)]


EPISODE_COLUMNS = (Episode.id, Episode.index, Episode.length, Episode.success, Episode.initial_intensity,
                   Episode.final_intensity, Episode.ended_at)


def episodes(session: Session, run_id: int) -> list[dict[str, Any]]:
    """Episodes in order, with the real steps at their end and the rolling success rate over `WINDOW`."""
    return episode_table(session.execute(select(*EPISODE_COLUMNS).where(Episode.run_id == run_id)
                                         .order_by(Episode.id)).all())


def episode_table(rows: Sequence[Any]) -> list[dict[str, Any]]:
    """`episodes` from rows of `EPISODE_COLUMNS` (or Episode objects), in order."""
    out: list[dict[str, Any]] = []
    steps, recent = 0, list[bool]()
    for e in rows:
        start = steps
        steps += int(e.length)
        if e.length:
            recent = [*recent, bool(e.success)][-WINDOW:]
        out.append({
            "id": int(e.id), "index": e.index, "length": int(e.length), "success": e.success,
            "initial_intensity": e.initial_intensity, "final_intensity": e.final_intensity, "real_steps": steps,
            "start_step": start,  # real steps before it: where its starting point (initial intensity) goes
            "ended": e.ended_at is not None,  # terminated or truncated; an unfinished one is no episode to plot
            "success_rate": sum(recent) / len(recent) if recent else None,
        })
    return out


def run_series(session: Session, run: Run) -> dict[str, Any]:
    return {"run_id": run.id, "kind": run.kind, "status": run.status, "points": points(session, run.id),
            "episodes": episodes(session, run.id)}
