"""The package as a user installs it: ``pip install .`` without torch, from a built wheel.

A wheel is built from this checkout and installed with its core dependencies only (no
``[train]`` extra) into a fresh virtual environment outside the source tree. There, every
registered env id is made, reset and stepped, the estimation agents' package imports, torch and
LeRobot are absent, and the files the package needs at run time (the Menagerie manifest, the
shipped tracker checkpoint) are inside the installed package.
"""

from __future__ import annotations

import os
import pathlib
import shutil
import subprocess
import sys
import zipfile

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
UV = shutil.which("uv", path=str(pathlib.Path(sys.executable).parent)) or shutil.which("uv")

SMOKE = r'''
import importlib.util, pathlib, sys
import gymnasium as gym
import numpy as np
import activepose_envs
assert "site-packages" in activepose_envs.__file__, activepose_envs.__file__
for env_id in sorted(activepose_envs.ENV_IDS):
    kw = {"config": __import__("activepose_envs.envs.tracking", fromlist=["TrackingConfig"]).TrackingConfig(n_steps=20)} \
        if "/Track" in env_id else {"image_size": (160, 120), **({"placement": "random"} if "Estimation" in env_id else {})}
    env = gym.make(env_id, **kw)
    obs, info = env.reset(seed=0)
    env.action_space.seed(0)
    env.step(env.action_space.sample())
    env.close()
import policies.estimation
assert importlib.util.find_spec("torch") is None and importlib.util.find_spec("lerobot") is None
from activepose_envs.assets import MANIFEST_PATH
assert MANIFEST_PATH.is_file()
ckpt = pathlib.Path(policies.__file__).parent / "tracking" / "pretrained" / "diffusion_tracker" / "pretrained_model"
assert (ckpt / "model.safetensors").stat().st_size > 1e6 and (ckpt / "config.json").is_file()
print("core install ok")
'''


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> pathlib.Path:
    if UV is None:
        pytest.skip("uv is not installed (make setup installs it into .venv)")
    out = tmp_path_factory.mktemp("wheel")
    res = subprocess.run([UV, "build", "--wheel", "--out-dir", str(out), str(ROOT)], capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    shutil.rmtree(ROOT / "build", ignore_errors=True)  # setuptools' staging folder
    (whl,) = out.glob("activepose_gym-*.whl")
    return whl


def test_the_wheel_holds_the_run_time_files(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for f in ("activepose_envs/menagerie_manifest.json", "activepose_envs/py.typed", "activepose_apps/inspect.py",
              "policies/tracking/pretrained/diffusion_tracker/pretrained_model/model.safetensors",
              "policies/tracking/pretrained/diffusion_tracker/pretrained_model/config.json"):
        assert f in names, f"{f} missing from the wheel"
    assert not any(n.startswith(("tests/", "data/", "outputs/")) for n in names)


@pytest.mark.timeout(1200)
def test_a_core_install_without_torch_runs_every_env(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([UV, "venv", "--python", sys.executable, str(venv)], check=True, capture_output=True, timeout=300)
    py = venv / "bin" / "python"
    res = subprocess.run([UV, "pip", "install", "--python", str(py), str(wheel)], capture_output=True, text=True,
                         timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    res = subprocess.run([str(py), "-c", SMOKE], capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env)
    assert res.returncode == 0 and "core install ok" in res.stdout, res.stdout[-2000:] + res.stderr[-4000:]
