"""The wheel carries the Hydra presets: built, unpacked outside the source tree, and run from elsewhere.

The full check (a fresh venv with every dependency) is CI's (``.ci/run``); this one installs only the
package itself into a temporary folder and uses the test venv's dependencies."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.e2e  # builds and installs the wheel

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    source, out = tmp_path_factory.mktemp("source"), tmp_path_factory.mktemp("dist")
    for name in ("pyproject.toml", "README.md"):  # a copy, so that setuptools' build/ stays out of the tree
        shutil.copy(ROOT / name, source / name)
    shutil.copytree(ROOT / "marl_vlcm", source / "marl_vlcm", ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(out),
                    str(source)], check=True, cwd=out)
    return next(out.glob("marl_vlcm-*.whl"))


def test_wheel_ships_presets_and_splits(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    for preset in ROOT.glob("marl_vlcm/conf/*/*.yaml"):
        assert preset.relative_to(ROOT).as_posix() in names


def test_installed_wheel_runs_a_preset_from_outside_the_tree(wheel: Path, tmp_path: Path) -> None:
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(wheel)],
                   check=True)
    env = {**os.environ, "PYTHONPATH": str(target)}  # the unpacked wheel, not the source tree
    work = tmp_path / "elsewhere"
    work.mkdir()
    code = "import marl_vlcm, sys; print(marl_vlcm.__file__); from marl_vlcm.cli import main; main(sys.argv[1:])"
    result = subprocess.run([sys.executable, "-c", code, "train", "preset=benchmarl", "--cfg", "job"], cwd=work,
                            env=env, capture_output=True, text=True, check=True)
    assert result.stdout.splitlines()[0].startswith(str(target))
    assert "frames_per_batch: 6000" in result.stdout and "lr: 5.0e-05" in result.stdout
