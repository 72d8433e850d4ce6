"""``marl-vlcm evaluate-critic``: a critic without an interval (a pretrain-mlp checkpoint), the splits it
evaluates (``splits.ood=[]``: none out of distribution), and the checkpoints it refuses."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from marl_vlcm import cli
from marl_vlcm.critics.mlp.config import MlpCriticConfig
from marl_vlcm.critics.mlp.model import ObservationValueNet, save_pretrained

from conftest import ROOT, fails

QUICK = ["clips=4", "bootstrap_resamples=10"]


@pytest.fixture(scope="module")
def mlp_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An (untrained) pretrain-mlp checkpoint: a value per state, no interval."""
    torch.manual_seed(0)
    cfg = MlpCriticConfig(inputs="observations", hidden=[8])
    return save_pretrained(tmp_path_factory.mktemp("mlp") / "checkpoint", ObservationValueNet(cfg), cfg,
                           {"gamma": 0.99, "target": "mc"})


def test_a_critic_without_an_interval_reports_no_picp_or_mpiw(mlp_checkpoint: Path, tiny_dataset,
                                                              tmp_path: Path) -> None:
    data, out = tiny_dataset("offroad-2ag"), tmp_path / "evaluation"
    cli.main(["evaluate-critic", f"checkpoint={mlp_checkpoint}", "~splits", f"+splits={{id: [{data}]}}", *QUICK,
              "adapt_episodes=[0, 1]", f"run_dir={out}"])
    table = (out / "table.md").read_text()
    title, rows = table.splitlines()[0], [line for line in table.splitlines() if line.startswith("| ID |")]
    assert "MA-VLCM" not in title and title.startswith("mlp-observations critic"), title
    family = rows[0].split(" | ")
    assert family[6:8] == ["n/a", "n/a"], rows[0]  # MPIW, PICP
    assert "0.000 [0.000, 0.000]" not in table
    k0 = next(r for r in rows if r.split(" | ")[2] == "0")
    assert k0.split(" | ")[5:7] == ["n/a", "n/a"], k0  # k = 0 is the critic's own interval
    results = json.loads((out / "evaluation.json").read_text())
    assert results["interval"] is False
    m = results["splits"]["id"]["families"]["offroad"]
    assert math.isnan(m["picp"]) and math.isnan(m["mpiw"]) and math.isfinite(m["mse"])


def test_splits_ood_empty_means_no_ood_split(mlp_checkpoint: Path, tiny_dataset, tmp_path: Path,
                                             capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # no default split folder (runs/data/...) here
    data, out = tiny_dataset("offroad-2ag"), tmp_path / "evaluation"
    cli.main(["evaluate-critic", f"checkpoint={mlp_checkpoint}", f"splits.id=[{data}]", "splits.ood=[]", *QUICK,
              "adapt_episodes=[]", f"run_dir={out}"])
    assert list(json.loads((out / "evaluation.json").read_text())["splits"]) == ["id"]
    # splits={id: [...]} merges with the default splits: the default OOD folder is missing, and the error says
    # how to leave the split out
    fails(["evaluate-critic", f"checkpoint={mlp_checkpoint}", f"splits={{id: [{data}]}}", *QUICK,
           f"run_dir={tmp_path / 'merged'}"], capsys,
          r"splits.ood is the default.*splits.ood=\[\] to leave the split out")
    fails(["evaluate-critic", f"checkpoint={mlp_checkpoint}", "splits.id=[]", "splits.ood=[]", *QUICK,
           f"run_dir={tmp_path / 'none'}"], capsys, r"expected at least one split with a dataset directory")
    assert not (tmp_path / "merged").exists() and not (tmp_path / "none").exists()


def test_the_checkpoint_names_its_critic(mlp_checkpoint: Path, tiny_dataset, tmp_path: Path,
                                         capsys: pytest.CaptureFixture) -> None:
    """evaluate-critic finds the critic in the checkpoint's config.json: a folder of none, of a critic not
    registered, or an MLP on the env's state (it values no dataset clip) is refused before anything is written."""
    data = tiny_dataset("offroad-2ag")
    args = ["evaluate-critic", "~splits", f"+splits={{id: [{data}]}}", *QUICK, "adapt_episodes=[]"]
    unknown = tmp_path / "unknown"
    shutil.copytree(mlp_checkpoint, unknown)
    (unknown / "config.json").write_text(json.dumps({**json.loads((unknown / "config.json").read_text()),
                                                     "critic": "nobody"}))
    fails([*args, f"checkpoint={unknown}", f"run_dir={tmp_path / 'a'}"], capsys, r"critic='nobody' is invalid; valid")
    state = tmp_path / "state"
    cfg = MlpCriticConfig(hidden=[8])
    save_pretrained(state, torch.nn.Sequential(torch.nn.Linear(5, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1)), cfg, {})
    fails([*args, f"checkpoint={state}", f"run_dir={tmp_path / 'b'}"], capsys, r"holds an MLP on the env's state")
    fails([*args, f"checkpoint={tmp_path}", f"run_dir={tmp_path / 'c'}"], capsys,
          r"not a pretrained-critic checkpoint \(no config.json\)")
    fails([*args, f"checkpoint={mlp_checkpoint}", "backbone=tiny", f"run_dir={tmp_path / 'd'}"], capsys,
          r"backbone=tiny is invalid with checkpoint=.*critic 'mlp', which has no backbone")
    assert not any((tmp_path / name).exists() for name in "abcd")


def run_on_a_terminal(command: list[str], timeout: float) -> tuple[int | None, str]:
    """Run ``command`` with a pseudo-terminal as stdin, stdout and stderr (so a library that asks the user
    would prompt and wait); ``(exit code or None when it was still waiting at timeout, its output)``."""
    import pty
    import select

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    controller, terminal = pty.openpty()
    process = subprocess.Popen(command, stdin=terminal, stdout=terminal, stderr=terminal, env=env, close_fds=True)
    os.close(terminal)
    output, deadline = b"", time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([controller], [], [], 0.2)
        if ready:
            try:
                chunk = os.read(controller, 65536)
            except OSError:  # the child closed the terminal
                break
            if not chunk:
                break
            output += chunk
        elif process.poll() is not None:
            break
    try:
        code = process.wait(timeout=max(1.0, deadline - time.monotonic()))
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
        code = None
    os.close(controller)
    return code, output.decode(errors="replace")


@pytest.mark.faults
@pytest.mark.slow
@pytest.mark.parametrize("critic_on_a_backbone_with_code", ["config", "tokenizer"], indirect=True)
def test_evaluate_critic_on_a_terminal_runs_no_code_and_never_prompts(
        critic_on_a_backbone_with_code: tuple[Path, Path], dataset: Path, tmp_path: Path) -> None:
    checkpoint, marker = critic_on_a_backbone_with_code
    code, output = run_on_a_terminal(
        [sys.executable, "-m", "marl_vlcm.cli", "evaluate-critic", f"checkpoint={checkpoint}",
         "~splits", f"+splits={{id: [{dataset}]}}", "clips=4", "bootstrap_resamples=10", "adapt_episodes=[]",
         f"run_dir={tmp_path / 'evaluation'}"], timeout=120)
    assert code is not None, f"still waiting after 120 s (a prompt?):\n{output[-2000:]}"
    assert code != 0 and "marl-vlcm never runs code from a model" in output, output[-2000:]
    assert "[y/N]" not in output and not marker.exists()
    assert not (tmp_path / "evaluation" / "evaluation.json").exists()
