"""The run figures (service/plots.py, `GET /runs/{id}/plot.png`, `beamtune plot`) checked on their data, not
their pixels: one line per episode from its starting point, not joined to the next; the verification's
success rate in the title and legend; integer step ticks; no unfinished episode on a training curve.
Real runs of the toy agent in embedded mode (SQLite)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from service.api.app import create_app
from service.api.routers import live
from service.plots import EPISODE_GID, run_figure
from service.settings import Settings
from tests.databases import migrated_sqlite
from tests.service import toy_agent
from tests.service.test_api import wait_run

toy_agent.register()
API = "/api/v1"


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    url = migrated_sqlite(tmp_path_factory.mktemp('plots') / 'beamtune.db')
    with TestClient(create_app(Settings(database_url=url, redis_url=None))) as c:
        yield c


@pytest.fixture(scope="module")
def policy(client: TestClient) -> int:
    r = client.post(f"{API}/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit",
                                          "budget": 100, "seed": 0, "verify_episodes": 0})
    train = wait_run(client, r.json()["id"])
    assert train["status"] == "succeeded", train
    return int(train["result_policy_id"])


def _figure(client: TestClient, run_id: int) -> tuple[Figure, dict[str, Any], dict[str, Any]]:
    run = client.get(f"{API}/runs/{run_id}").json()
    series = client.get(f"{API}/runs/{run_id}/series").json()
    return run_figure(run, series), run, series


def _episode_lines(ax: Axes) -> list[Any]:
    return [line for line in ax.get_lines() if str(line.get_gid() or "").startswith(EPISODE_GID)]


def _integer_ticks(ax: Axes) -> bool:
    ticks = list(ax.get_xticks())
    return len(ticks) > 1 and all(float(t).is_integer() for t in ticks)


def _detune(client: TestClient, seed: int) -> None:
    r = client.post(f"{API}/machines/fermi-sim/faults", json={"kind": "setting", "seed": seed})
    assert r.status_code == 200, r.text


def test_verify_plot_has_one_line_per_episode_from_its_start_and_the_success_rate(
        client: TestClient, policy: int) -> None:
    r = client.post(f"{API}/runs", json={"kind": "verify", "machine": "fermi-sim", "policy": policy, "budget": 6,
                                          "target_success_rate": 0.5})
    done = wait_run(client, r.json()["id"])
    assert done["status"] in ("succeeded", "not_reached"), done
    fig, run, series = _figure(client, done["id"])
    ax = fig.axes[0]
    lines, episodes = _episode_lines(ax), series["episodes"]
    assert len(episodes) == 6 and len(lines) == len(episodes)  # not one line joining them
    for line, e in zip(lines, episodes, strict=True):
        x, y = list(line.get_xdata()), list(line.get_ydata())
        assert x[0] == e["start_step"] and y[0] == pytest.approx(e["initial_intensity"])  # its starting point
        assert x == list(range(e["start_step"], e["real_steps"] + 1))  # its own steps, nothing of the next
    assert lines[0].get_xdata()[0] == 0  # type: ignore[index]
    won = sum(1 for e in episodes if e["success"])
    assert won / 6 == pytest.approx(run["metrics"]["success_rate"])  # the rows plotted are the ones it counted
    title = ax.get_title()
    assert f"success {won} of 6 episodes ({won / 6:.2f}), target 0.50" in title, title
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert f"reached ({won})" in legend and "starting point" in legend, legend
    assert _integer_ticks(ax), ax.get_xticks()


@pytest.mark.parametrize("how", ["policy", "cobyla"])
def test_correction_plot_starts_at_the_starting_point(client: TestClient, policy: int, how: str,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    _detune(client, 5)
    body = {"policy": policy, "max_steps": 10} if how == "policy" else {"optimizer": "cobyla", "max_steps": 10}
    r = client.post(f"{API}/machines/fermi-sim/correct", params={"wait": 60}, json={**body, "seed": 5})
    assert r.status_code == 200, r.text
    fig, run, series = _figure(client, r.json()["run"]["id"])
    ax = fig.axes[0]
    (line,) = _episode_lines(ax)  # a correction is one episode
    x, y = list(line.get_xdata()), list(line.get_ydata())
    assert x[0] == 0 and y[0] == pytest.approx(run["metrics"]["initial_intensity"])
    assert x[1:] == [p["step"] for p in series["points"]] and len(x) == run["metrics"]["steps"] + 1
    assert _integer_ticks(ax), ax.get_xticks()
    assert run["outcome"] and run["outcome"] in ax.get_title()
    drawn: list[dict[str, Any]] = []  # what plot.png (and so `beamtune plot`) draws from: the run as the API shows it
    monkeypatch.setattr(live, "run_figure_png", lambda run, series: drawn.append(run) or b"")
    assert client.get(f"{API}/runs/{run['id']}/plot.png").status_code == 200
    assert drawn[0]["outcome"] == run["outcome"]


def test_training_plot_leaves_out_the_episode_still_running_and_ticks_whole_steps() -> None:
    episodes = [{"id": i, "index": i, "length": 2, "success": i == 1, "initial_intensity": 0.5,
                 "final_intensity": 0.9, "real_steps": 2 * (i + 1), "start_step": 2 * i, "ended": i < 2,
                 "success_rate": 0.5} for i in range(3)]
    run = {"id": 1, "kind": "train", "algorithm": "quadfit", "machine": "fermi-sim", "status": "running"}
    fig = run_figure(run, {"points": [], "episodes": episodes})
    bottom = fig.axes[1]
    assert [list(line.get_xdata()) for line in bottom.get_lines()] == [[2, 4]]  # not the third (still running)
    assert bottom.get_xlim()[0] == 0 and _integer_ticks(bottom), bottom.get_xticks()

