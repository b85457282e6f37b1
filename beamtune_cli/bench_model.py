"""`beamtune bench model`: the agents' model on a real replay buffer, chronological 80/20 split."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from beamtune_cli.app import bench_app


@bench_app.command("model")
def bench_model(
    data: Path = typer.Option(..., "--data", help="FERMI-style pickled replay buffer (obs1, acts, rews, obs2, done)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the ensemble's initialisation and split."),
    members: int = typer.Option(3, "--members", min=1, max=32, help="Ensemble size M."),
    sigma_eps: float | None = typer.Option(None, "--sigma-eps", min=1e-6, help="Aleatoric noise, standardised "
                                           "target units (default: benchmarks/model_fit.py's real-data value)."),
    max_epochs: int | None = typer.Option(None, "--max-epochs", min=1, help="Epochs at most per fit (early "
                                          "stopping usually ends it sooner; default: the real-data value)."),
    physics_restarts: int = typer.Option(8, "--physics-restarts", min=5, help="Seeded starts of the physics fit."),
    state_target: str = typer.Option("commanded", "--state-target", help="commanded (clip(obs+a)) or readback (obs2)."),
    json_path: Path | None = typer.Option(None, "--json", help="Write the report here."),
) -> None:
    """Fit on the first 80 % in time order; reward/state RMSE and 95 % coverage on the last 20 %.

    `ensemble` is the model AE-DYNA-SAC and ME-TRPO fit by default (the physics-residual ensemble);
    beside it: the MLP ensemble and its variants, a constant, and the physics peer (the 17-parameter
    ridge, least squares)."""
    from rich.console import Console
    from rich.table import Table

    from agents.data import InvalidBufferError, UnsafePickleError
    from benchmarks import model_fit

    console = Console()
    if sigma_eps is None:
        sigma_eps = float(model_fit.DEFAULT_REAL_DATA["sigma_eps"])
    if max_epochs is None:
        max_epochs = int(model_fit.DEFAULT_REAL_DATA["max_epochs"])
    if state_target not in ("commanded", "readback"):
        raise ValueError(f"--state-target must be 'commanded' or 'readback', not '{state_target}'")
    if not data.is_file():
        raise ValueError(f"no such buffer file: {data}")
    try:
        report = model_fit.main(str(data), str(json_path) if json_path else None, seed=seed, members=members,
                                state_target=state_target, physics_restarts=physics_restarts,
                                ensemble={"sigma_eps": sigma_eps, "max_epochs": max_epochs})
    except (InvalidBufferError, UnsafePickleError) as exc:
        raise ValueError(f"{data}: {exc}") from None
    table = Table("model", "reward RMSE", "state RMSE", "read-back RMSE", "coverage 95 %",
                  title=f"{data.name}: train {report['n_train']}, test {report['n_test']} (chronological)")
    for key in ("ensemble", "mlp_ensemble", "ensemble_joint_reward", "single_network", "constant", "physics"):
        r = report[key]
        states = [f"{r[k]:.4f}" if k in r else "-" for k in ("state_rmse", "state_rmse_readback")]
        table.add_row(key, f"{r['reward_rmse']:.3f}", *states, f"{r['coverage_95']:.1%}")
    console.print(table)
    if json_path is not None:
        console.print(f"wrote {json_path}")
    elif not console.is_terminal:
        keys = ("reward_rmse", "state_rmse", "coverage_95", "n_train", "n_test", "ensemble_vs_physics",
                "mlp_ensemble_vs_physics")
        physics = {"physics_reward_rmse": report["physics"]["reward_rmse"]}
        typer.echo(json.dumps({**{k: report[k] for k in keys}, **physics}))
