"""`beamtune twin fit DATA... --out PARAMS.json`: fit the FERMI twin to logged replay buffers.

A lab refits the twin on its own days (the landscape moves between days) and points a
machines-file entry at the result: `backend = "fermi_twin"` with `[machines.twin]
params = "PARAMS.json"`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import typer

from beamtune_cli.app import app

twin_app = typer.Typer(help="The FERMI twin fitted to real data.", no_args_is_help=True)
app.add_typer(twin_app, name="twin")


@twin_app.command("fit")
def fit(
    data: list[Path] = typer.Argument(..., help="Replay buffers (FERMI pickles: obs1, acts, rews, obs2, done)."),
    out: Path = typer.Option(..., "--out", help="Parameters file to write (JSON)."),
    report: Path | None = typer.Option(None, "--report", help="Also write the fit report here (JSON)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the random held-out split and of the fit's starts."),
    shots: int = typer.Option(11, "--shots", min=1, help="Shots per intensity reading in the data."),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON."),
) -> None:
    """Fit the super-Gaussian landscape and the measured imperfections; report held-out R^2."""
    import numpy as np

    from agents.data import load_fermi_buffers
    from machine_interface.fermi_twin import fit_twin

    obs, actions, next_obs, intensity, done = load_fermi_buffers(data)
    params, fit_report = fit_twin(
        obs, actions, next_obs, intensity, seed=seed, shots=shots, sources=[p.name for p in data], done=done
    )
    command = ["beamtune twin fit", *map(str, data), f"--out {out}", f"--seed {seed}", f"--shots {shots}"]
    if report is not None:
        command.append(f"--report {report}")
    fit_report["command"] = " ".join(command)
    fit_report["load_average"] = list(os.getloadavg())
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"params": params.model_dump(), "report": fit_report}, indent=2) + "\n")
    if report is not None:
        report.parent.mkdir(parents=True, exist_ok=True)
        report.write_text(json.dumps(fit_report, indent=2) + "\n")
    if as_json:
        typer.echo(json.dumps(fit_report))
        return
    held = fit_report["held_out"]
    typer.echo(f"fitted {fit_report['transitions']} transitions -> {out}")
    typer.echo(f"amp {params.amp:.3f}  beta {params.beta:.2f}  centre {np.round(params.center, 3).tolist()}")
    typer.echo(f"sigmas (stiff first) {np.round(fit_report['sigmas'], 3).tolist()}")
    typer.echo(
        f"held-out R^2: random {held['random']['r2_test']:.3f}, chronological {held['chronological']['r2_test']:.3f}"
        f" (all data {fit_report['r2_all']:.3f})"
    )
    imp = fit_report["imperfections"]
    typer.echo(
        f"stale read-backs {imp['lag']:.1%} (P(stale|stale) {imp['lag_persistence']:.2f}), frozen {imp['frozen']:.1%},"
        f" noise {imp['noise']:.1%} near the top, pedestal {imp['pedestal']:.1e} ± {imp['noise_floor']:.1e}"
    )
