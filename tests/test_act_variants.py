"""benchmarks.act_variants: one training, verified per variant, reproduces the bench's stop rule."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
import torch

from benchmarks import act_variants

torch.set_num_threads(1)
SMALL_NAF = {"hidden_sizes": [16, 16], "batch_size": 16}


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("ck")
    act_variants.train("naf", "sim", seed=0, budget=30, out=folder, eval_every=10, params=SMALL_NAF)
    return folder


def test_training_saves_a_checkpoint_where_the_bench_verifies(checkpoints: Path) -> None:
    assert sorted(p.name for p in checkpoints.iterdir()) == ["naf_s0_10.zip", "naf_s0_20.zip", "naf_s0_30.zip"]


@pytest.mark.slow
def test_every_checkpoint_extends_the_bench_curve_without_changing_it(checkpoints: Path) -> None:
    bench = act_variants.verify("naf", "sim", 0, checkpoints, {}, eval_every=10)
    full = act_variants.verify("naf", "sim", 0, checkpoints, {}, eval_every=10, every_checkpoint=True)
    assert [p[0] for p in full["learning_curve"]] == [10, 20, 30]
    assert full["learning_curve"][: len(bench["learning_curve"])] == bench["learning_curve"]
    assert full["steps_to_solve"] == bench["steps_to_solve"]
    assert full["steps_used"] == bench["steps_used"]  # the final check is of the checkpoint the bench stops at
    assert full["final_success_rate"] == bench["final_success_rate"]
    mean = act_variants.aggregate([full], mean_from=20)
    expected = (full["learning_curve"][1][3] + full["learning_curve"][2][3]) / 2
    assert mean["per_seed_mean_confirmed"] == [pytest.approx(expected)]


def test_mean_from_without_every_checkpoint_is_refused(checkpoints: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        act_variants.main(["verify", "--algo", "naf", "--env", "sim", "--seeds", "0", "--dir", str(checkpoints),
                           "--json", str(checkpoints / "out.json"), "--mean-from", "20"])
    assert exit_info.value.code == 2
    assert "--mean-from needs --every-checkpoint" in capsys.readouterr().err


def test_merge_joins_seeds_and_refuses_other_protocols(checkpoints: Path) -> None:
    out = checkpoints / "seed0.json"
    assert act_variants.main(["verify", "--algo", "naf", "--env", "sim", "--seeds", "0", "--dir", str(checkpoints),
                              "--eval-every", "10", "--every-checkpoint", "--mean-from", "20", "--json", str(out)]) == 0
    document = json.loads(out.read_text())
    other_seed = copy.deepcopy(document)
    other_seed["variants"]["policy"]["per_seed"][0]["seed"] = 7
    merged = act_variants.merge([other_seed, document])
    assert merged["seeds"] == [0, 7]
    policy = merged["variants"]["policy"]
    assert policy["solved"].endswith("/2") and len(policy["per_seed_mean_confirmed"]) == 2
    noisy = {**document, "noise": 0.03}
    with pytest.raises(ValueError, match="merge only runs of one protocol"):
        act_variants.merge([document, noisy])


def test_train_records_its_wall_time_per_real_step(tmp_path: Path) -> None:
    out = tmp_path / "train.json"
    assert act_variants.main(["train", "--algo", "naf", "--env", "sim", "--seed", "1", "--budget", "10",
                              "--eval-every", "10", "--out", str(tmp_path / "ck"), "--json", str(out)]) == 0
    record = json.loads(out.read_text())
    assert record["budget"] == 10 and record["threads"] == 1 and record["wall_s"] > 0
    assert record["wall_s_per_real_step"] == pytest.approx(record["wall_s"] / 10)
    assert (tmp_path / "ck" / "naf_s1_10.zip").exists()
    assert record["command"].startswith("python -m benchmarks.act_variants train --algo naf")
