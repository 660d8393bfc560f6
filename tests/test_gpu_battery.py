"""scripts/gpu_battery.sh's training step, run on the CPU: a script that otherwise only runs on scarce GPU
time must not fail there on its own bash."""

import os
import pathlib
import shutil
import subprocess
import sys

import torch

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_named_train_run_keeps_its_options_and_brings_back_policy_and_log(tmp_path):
    name = f"ci{os.getpid()}"
    out = tmp_path / "out"
    # The python running the tests first on PATH: the script calls python3.
    env = {**os.environ, "OUT": str(out), "PATH": os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"]}
    try:
        # A later --device overrides the script's cuda:0; 0.01 minutes is one PPO iteration.
        result = subprocess.run(
            ["bash", "scripts/gpu_battery.sh", "train", "0.01", "4", name, "--device", "cpu",
             "--env", "residual_scale=0.1", "--env", "action_clip=5"],
            cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
        assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
        run = out / f"run-{name}"
        assert sorted(p.name for p in run.iterdir()) == ["log.csv", "policy.pt"]  # no checkpoint parts
        policy = torch.load(run / "policy.pt", map_location="cpu", weights_only=False)
        assert policy["env_config"]["residual_scale"] == 0.1 and policy["env_config"]["action_clip"] == 5.0
        assert "iteration" in (run / "log.csv").read_text().splitlines()[0]
        assert not (out / "warp_cache.tar.xz").exists()
    finally:
        shutil.rmtree(f"/tmp/gwrun-{name}", ignore_errors=True)
        shutil.rmtree(f"/tmp/warpcache-{name}", ignore_errors=True)
