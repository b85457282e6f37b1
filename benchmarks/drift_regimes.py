"""Where the drift regimes of machine_interface.drift come from: measured on the 2020 buffers.

1. The buffers (2020-07-20, one session, no timestamps) are split in time order into halves; the
   twin's ridge is fitted on each, and the halves are compared: the largest principal angles
   between their stiff subspaces (the two stiff directions, sigma ~0.1), the centre shift along
   those stiff directions (along the flat ones the centre is not identified), widths, peak, and
   the R^2 of one half's fit on the other half's data (noise included; 0.93 within a half).
2. Each regime is run on the committed twin for several seeds: the noise-free landscape at a clock
   t predicts the one at 0 on the July states with R^2(t), and the ridge's stiff subspace turns
   by angle(t). The day regime is set for R^2(24 h) ~ 0.83 (the middle of the 0.77-0.89 of July
   runs), the month regime for the 40 deg of July -> October in 24 h and R^2(24 h) < 0.

Reproduce: python -m benchmarks.drift_regimes --json benchmarks/results/drift_regimes.json
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from machine_interface.fermi_twin import FermiTwin, FermiTwinOptions, _unpack, fit_landscape, r_squared, twin_intensity

BUFFERS = ["data/fermi2020/naf2_double_q_training_buffer.pkl", "data/fermi2020/naf2_double_q_verification_buffer.pkl"]
HOURS = (1.0, 4.0, 8.0, 24.0)


def _stiff(matrix: NDArray[np.float64], k: int = 2) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    eigval, eigvec = np.linalg.eigh(matrix)
    order = np.argsort(eigval)[::-1]
    return eigvec[:, order[:k]], 1.0 / np.sqrt(eigval[order])


def principal_angles(a: NDArray[np.float64], b: NDArray[np.float64]) -> list[float]:
    """Principal angles (deg, largest first) between the stiff subspaces of two curvatures."""
    cosines = np.linalg.svd(_stiff(a)[0].T @ _stiff(b)[0], compute_uv=False)
    return sorted((float(x) for x in np.degrees(np.arccos(np.clip(cosines, -1, 1)))), reverse=True)


def measure_buffers(seed: int = 0) -> dict[str, Any]:
    from agents.data import load_fermi_buffers

    obs, actions, _, intensity, _ = load_fermi_buffers(BUFFERS)
    states = np.clip(obs + actions, 0.0, 1.0)
    halves = np.array_split(np.arange(len(intensity)), 2)
    fits = [_unpack(fit_landscape(states[h], intensity[h], seed)[0], 4) for h in halves]
    (amp_a, _, c_a, m_a), (amp_b, _, c_b, m_b) = fits
    stiff_a, widths_a = _stiff(m_a)
    _, widths_b = _stiff(m_b)
    # The same comparison between random halves: what fitting noise alone gives (no time between them).
    noise: dict[str, list[float]] = {"angle": [], "centre": [], "r2": []}
    for k in range(5):
        order = np.random.default_rng([seed, k]).permutation(len(intensity))
        a, b = order[: len(order) // 2], order[len(order) // 2 :]
        fa, fb = (_unpack(fit_landscape(states[h], intensity[h], seed)[0], 4) for h in (a, b))
        noise["angle"].append(principal_angles(fa[3], fb[3])[0])
        noise["centre"].append(float(np.linalg.norm(_stiff(fa[3])[0].T @ (fb[2] - fa[2]))))
        noise["r2"].append(r_squared(twin_intensity(states[b], *fa), intensity[b]))
    return {
        "random_halves_median": {k: float(np.median(v)) for k, v in noise.items()},
        "transitions": [len(h) for h in halves],
        "machine_time_s_at_least": round(len(intensity) * (0.5 + 0.02 * 11 + 0.25), 1),
        "stiff_subspace_angles_deg": principal_angles(m_a, m_b),
        "centre_shift_along_stiff": float(np.linalg.norm(stiff_a.T @ (c_b - c_a))),
        "widths_first": widths_a[:2].tolist(), "widths_second": widths_b[:2].tolist(),
        "width_ratio": (widths_b[:2] / widths_a[:2]).tolist(),
        "peak_ratio": amp_b / amp_a,
        "r2_first_on_second": r_squared(twin_intensity(states[halves[1]], *fits[0]), intensity[halves[1]]),
        "r2_second_on_first": r_squared(twin_intensity(states[halves[0]], *fits[1]), intensity[halves[0]]),
        "r2_within_second": r_squared(twin_intensity(states[halves[1]], *fits[1]), intensity[halves[1]]),
    }


def landscape_at(twin: FermiTwin, raw: NDArray[np.float64], clock_s: float) -> NDArray[np.float64]:
    twin.clock_s = clock_s
    return np.array([twin.true_intensity(r) for r in raw])


def measure_regime(regime: str, seeds: range) -> dict[str, Any]:
    from agents.data import load_fermi_buffers

    obs, actions, *_ = load_fermi_buffers(BUFFERS)
    twin0 = FermiTwin(FermiTwinOptions(seed=0))
    states = np.clip(obs + actions, 0.0, 1.0)
    raw = (states - 0.5) * 2 * twin0.params.half_range + np.asarray(twin0.params.reference)
    rows: dict[str, list[float]] = {f"r2_{h:g}h": [] for h in HOURS}
    rows |= {f"angle_{h:g}h": [] for h in HOURS}
    for seed in seeds:
        twin = FermiTwin(FermiTwinOptions(seed=seed, drift_regime=regime))
        start = landscape_at(twin, raw, 0.0)
        for h in HOURS:
            rows[f"r2_{h:g}h"].append(r_squared(start, landscape_at(twin, raw, h * 3600)))
            drift = twin._clock_drift(twin.params.matrix())
            assert drift is not None
            _, rotation, _, _ = drift.frame(h * 3600, np.asarray(twin.params.center))
            turned = rotation @ twin.params.matrix() @ rotation.T
            rows[f"angle_{h:g}h"].append(principal_angles(twin.params.matrix(), turned)[0])
    return {"rates": twin._drift_rates.model_dump(), "seeds": len(seeds),
            **{k: {"median": float(np.median(v)), "min": float(np.min(v)), "max": float(np.max(v))}
               for k, v in rows.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--seeds", type=int, default=10)
    args = parser.parse_args()
    result = {
        "command": "python -m benchmarks.drift_regimes" + (f" --json {args.json}" if args.json else ""),
        "buffers": measure_buffers(),
        "regimes": {r: measure_regime(r, range(args.seeds)) for r in ("day", "month")},
        "load_average": list(os.getloadavg()),
    }
    text = json.dumps(result, indent=2)
    if args.json:
        args.json.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
