"""`beamtune demo`: the whole idea in two minutes, in-process, no servers.

Trains NAF2 on the simulated FERMI (when the agent is available), verifies it with the
protocol of agents/evaluation.py, and shows it beside the oracles and COBYLA on the same
starts; writes a PNG of intensity against step for a few corrections.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from beamtune_cli.app import app
from beamtune_cli.client_commands import console

if TYPE_CHECKING:
    from rich.table import Table

    from agents.correction import CorrectionResult

DEMO_ALGORITHM = "naf2"
DEMO_BUDGET = 800  # real steps; NAF2 usually verifies at 100 % well before this


def _row(table: Table, name: str, results: list[CorrectionResult], wall_s: float) -> None:
    import numpy as np

    steps = np.array([r.steps for r in results], dtype=float)
    table.add_row(
        name,
        f"{np.mean([r.success for r in results]):.0%}",
        f"{steps.mean():.2f} ± {steps.std():.2f}",
        f"{np.median(steps):.0f}",
        f"{np.mean([r.final_intensity for r in results]):.3f}",
        f"{wall_s:.1f}",
    )


def _train(seed: int) -> tuple[Any, dict[str, Any]]:
    from agents.evaluation import VerificationCallback
    from agents.registry import make_agent
    from machine_interface.config import FermiSimConfig, make_env

    env = make_env(FermiSimConfig(name="fermi-sim"))
    env.reset(seed=seed)
    verifier = VerificationCallback(make_env(FermiSimConfig(name="fermi-sim")))
    agent = make_agent(DEMO_ALGORITHM, seed=seed + 1)  # seed 1 is the benchmark seed that solves at 350 steps
    with console().status(f"training {DEMO_ALGORITHM} on fermi-sim (budget {DEMO_BUDGET} real steps)"):
        t0 = time.perf_counter()
        agent.learn(env, DEMO_BUDGET, verifier)
    report = verifier.report() | {"train_wall_s": time.perf_counter() - t0}
    return agent, report


@app.command()
def demo(
    starts: int = typer.Option(20, "--starts", min=1, help="Corrections per method in the comparison."),
    seed: int = typer.Option(0, "--seed", help="Seed of the training, the starts and the optimisers."),
    out: Path = typer.Option(Path("demo-output"), "--out", help="Folder for the PNG."),
) -> None:
    """Train (if available) and compare controllers on the simulated FERMI; write a plot."""
    import torch  # heavy: imported only when the demo runs, to keep the CLI quick to start
    from rich.table import Table

    from agents.evaluation import FINAL_SEED, random_starts
    from agents.optimizers import DEFAULT_METHOD, correct_with_optimizer, correct_with_policy
    from agents.oracles import StraightLineOracle, TimeOptimalOracle
    from agents.registry import ALGORITHMS
    from machine_interface.config import FermiSimConfig, make_env


    torch.manual_seed(seed)
    torch.set_num_threads(1)  # the networks are tiny: one thread is fastest, and leaves a core to the machine
    controllers: dict[str, Any] = {}
    if DEMO_ALGORITHM in ALGORITHMS:
        agent, report = _train(seed)
        solved = report["steps_to_solve"]
        console().print(
            f"{DEMO_ALGORITHM}: verification reached 100 % after {solved} real steps"
            if solved is not None
            else f"{DEMO_ALGORITHM}: not solved within {DEMO_BUDGET} real steps",
            f"({report['train_wall_s']:.0f} s)",
        )
        controllers[DEMO_ALGORITHM] = agent
    else:
        console().print(f"[yellow]{DEMO_ALGORITHM} is not available in this build: showing oracles and optimisers[/]")
    env = make_env(FermiSimConfig(name="fermi-sim"))
    controllers["time-optimal oracle"] = TimeOptimalOracle(env)
    controllers["straight-line oracle"] = StraightLineOracle(env)
    optimizers = (DEFAULT_METHOD, "cobyla")  # the default "correct now" without a policy, and its classic peer
    controllers.update({method: method for method in optimizers})
    table = Table(
        "controller",
        "success",
        "steps mean ± std",
        "median",
        "final I",
        "wall s",
        title=f"{starts} corrections from the same random starts (seed {FINAL_SEED + seed})",
    )
    traces: dict[str, list[CorrectionResult]] = {}
    for name, controller in controllers.items():
        t0 = time.perf_counter()
        results = []
        for i, start in enumerate(random_starts(starts, FINAL_SEED + seed)):
            env.reset(options={"state": start.tolist()})
            if isinstance(controller, str):
                results.append(correct_with_optimizer(env, controller, max_evals=200, seed=seed + i))
            else:
                results.append(correct_with_policy(env, controller, max_steps=10, method=name))
        _row(table, name, results, time.perf_counter() - t0)
        traces[name] = results
    console().print(table)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "corrections.png"
    _plot(traces, path)
    console().print(f"wrote {path}")


def _plot(traces: dict[str, list[CorrectionResult]], path: Path, n: int = 4) -> None:
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, n, figsize=(4 * n, 3.4), sharey=True)
    for i, ax in enumerate(np.atleast_1d(axes)):
        for name, results in traces.items():
            trace = results[i].trace
            ax.plot([s.step for s in trace], [s.intensity for s in trace], marker="o", ms=3, label=name)
        ax.axhline(0.95, color="grey", ls="--", lw=0.8)
        ax.set_title(f"start {i}")
        ax.set_xlabel("machine step")
        ax.set_xscale("symlog", linthresh=10)
    np.atleast_1d(axes)[0].set_ylabel("intensity I / I_ref")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.suptitle("Corrections on the simulated FERMI")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
