"""A run's code record: the modules its process imported, by a digest that a move or rename keeps and a
code edit changes."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

from marl_vlcm.provenance import code_changes, module_digest, package_root, refreshed, source_digest

SOURCE = '''"""A module."""
from marl_vlcm.envs.info import world_family  # where the world's family comes from


def family(name):
    """The family."""
    return world_family(name)
'''


def test_the_digest_ignores_comments_docstrings_layout_and_package_paths() -> None:
    same = SOURCE.replace("# where the world's family comes from", "").replace('"""The family."""', "") \
        .replace("from marl_vlcm.envs.info import", "from marl_vlcm.envs.moved.info import") + "\n\n"
    assert module_digest(same) == module_digest(SOURCE)
    assert module_digest(SOURCE.replace("return world_family(name)", "return world_family(name) or 'x'")) \
        != module_digest(SOURCE)
    assert module_digest(SOURCE.replace("import world_family", "import world_family as wf")) != module_digest(SOURCE)
    assert module_digest(SOURCE.replace("marl_vlcm.envs.info", "numpy.info")) != module_digest(SOURCE)


def package_copy(tmp_path: Path) -> Path:
    root = tmp_path / "marl_vlcm"
    shutil.copytree(package_root(), root, ignore=shutil.ignore_patterns("__pycache__", "conf"))
    return root


def test_a_move_keeps_the_record_and_a_code_edit_does_not(tmp_path: Path) -> None:
    record = {"modules": {"marl_vlcm.metrics": module_digest((package_root() / "metrics.py").read_text()),
                          "marl_vlcm.keys": module_digest((package_root() / "keys.py").read_text())}}
    moved = package_copy(tmp_path / "moved")
    (moved / "shared").mkdir()
    shutil.move(moved / "metrics.py", moved / "shared" / "metrics.py")  # moved, its importers would follow
    assert code_changes(record, moved) == []
    edited = package_copy(tmp_path / "edited")
    text = (edited / "metrics.py").read_text()
    (edited / "metrics.py").write_text(text.replace("def ", "def _unused():\n    return 0\n\n\ndef ", 1))
    assert code_changes(record, edited) == ["marl_vlcm.metrics"]
    assert code_changes(refreshed(record, edited), edited) == []  # a replay's refresh: this code's digests
    assert refreshed(record, moved)["modules"].keys() == {"marl_vlcm.shared.metrics", "marl_vlcm.keys"}
    assert source_digest(edited) != source_digest(moved) != source_digest(package_copy(tmp_path / "same"))


def test_a_train_run_records_the_modules_it_imported(tmp_path: Path, tiny_train: list[str]) -> None:
    run_dir = tmp_path / "run"
    # a fresh interpreter, as a grid runs it (this one has imported whatever other tests imported)
    subprocess.run([sys.executable, "-m", "marl_vlcm.cli", "train", "env=offroad-2ag", "critic=mlp",
                    f"run_dir={run_dir}", *tiny_train, "eval.episodes=0"], capture_output=True, check=True)
    modules = json.loads((run_dir / "code.json").read_text())["modules"]
    assert {"marl_vlcm.jobs.train", "marl_vlcm.algorithms.mappo", "marl_vlcm.critics.mlp.model"} <= set(modules)
    assert not [m for m in modules if m.startswith(("marl_vlcm.experiments", "marl_vlcm.critics.vlcm.model"))]
    assert code_changes({"modules": modules}) == []
