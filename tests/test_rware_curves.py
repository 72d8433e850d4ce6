"""``marl-vlcm rware-curves``: each run's train config, built as a dataclass, is the config its kept run was made
with (the runs under ``benchmarks/runs`` continue and are reused from a fresh clone)."""

from __future__ import annotations

import dataclasses
import json

from omegaconf import OmegaConf

from marl_vlcm.checkpoint import flatten
from marl_vlcm.experiments.rware_curves import RUNS, grid_runs


def test_a_kept_runs_config_is_the_one_the_grid_builds() -> None:
    run = grid_runs(RUNS / "rware-curves-gru", ["rware-tiny-2ag"], [0], 20_000_000, "gru")[0]
    step = run.steps[0]
    assert step.choices == {"env": "rware-tiny-2ag", "critic": "mlp"} and step.args == []
    built = flatten({k: v for k, v in json.loads(json.dumps(dataclasses.asdict(step.config))).items()
                     if k != "defaults"})
    kept = flatten(OmegaConf.to_container(OmegaConf.load(run.run_dir / "config.yaml")))
    assert built["actor.rnn"] is True and built["frames_per_batch"] == 16_000 and built["run_dir"] == str(run.run_dir)
    # fields added since the runs were made, at their defaults (the deprecated ``critic.frozen``: unset)
    since = {"critic.constraints": [], "critic.mode": "full", "eval.sampled": False, "overwrite": False,
             "critic.frozen": None, "seeds": None}
    # the preset's evaluation interval: the runs evaluated every 1,000,000 frames, which the budget check now
    # refuses (not a multiple of the 16,000-frame batch); the preset evaluates every 1,008,000
    since["eval.every_frames"] = 1_008_000
    # and run_dir, which names the checkout the run was made in (a clone elsewhere continues the same run)
    assert {k: v for k, v in built.items() if kept.get(k, "<absent>") != v and k != "run_dir"} == since
