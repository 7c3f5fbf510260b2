"""The `tdagger` command end to end (in-process, through `main`)."""

import json
from pathlib import Path

import pytest

from tdagger_dist.cli import main
from tdagger_dist.storage import EpisodeStore


def test_tasks_lists_the_suite(capsys):
    assert main(["tasks"]) == 0
    out = capsys.readouterr().out
    assert "StackPyramid-Blue-Late" in out and "stage_triggered" in out


def test_oracle_prints_a_table_and_writes_json(capsys, tmp_path):
    assert (
        main(["oracle", "--task", "PickCube-Goal", "--condition", "ood", "--episodes", "2", "--run-dir", str(tmp_path)])
        == 0
    )
    out = capsys.readouterr().out
    assert "PickCube-Goal" in out and "2/2 (100%)" in out
    rows = json.loads((tmp_path / "oracle.json").read_text())
    assert rows[0]["successes"] == 2 and rows[0]["condition"] == "ood"


def test_bad_input_is_a_clear_error_and_exit_2(capsys):
    assert main(["oracle", "--task", "Nope", "--episodes", "1"]) == 2
    assert "unknown task 'Nope'; choose one of" in capsys.readouterr().err
    assert main(["oracle", "--task", "PickCube-Goal", "--episodes", "0"]) == 2
    assert "--episodes=0 must be >= 1" in capsys.readouterr().err


def test_demos_fill_a_store_and_a_rerun_adds_nothing(capsys, tmp_path):
    store_dir = tmp_path / "store"
    assert main(["demos", "--task", "StackCube-Red", "--episodes", "2", "--out", str(store_dir)]) == 0
    assert "2 new id_demo episodes (0 already stored)" in capsys.readouterr().out
    assert main(["demos", "--task", "StackCube-Red", "--episodes", "2", "--out", str(store_dir)]) == 0
    assert "0 new id_demo episodes (2 already stored)" in capsys.readouterr().out
    with EpisodeStore.open(store_dir) as store:
        assert store.n_episodes == 2
        ep = store.episode(0)
        assert ep.source == "id_demo" and ep.success and ep.expert.all() and ep.takeover_step == 0
        assert ep.instruction.startswith("pick up the red cube")
        assert ep.env_state.shape[0] == ep.length


def test_demos_and_train_refuse_a_store_of_another_task(capsys, tmp_path):
    store_dir = tmp_path / "store"
    assert main(["demos", "--task", "PickCube-Goal", "--episodes", "1", "--out", str(store_dir)]) == 0
    capsys.readouterr()
    assert main(["demos", "--task", "PickCube-Yaw", "--episodes", "1", "--out", str(store_dir)]) == 2
    assert "holds episodes of task 'PickCube-Goal', not task='PickCube-Yaw'" in capsys.readouterr().err
    args = ["train", "--store", str(store_dir), "--out", str(tmp_path / "ckpt"), "--steps", "1"]
    assert main([*args, "--task", "StackCube-Red"]) == 2
    assert "cannot take task='StackCube-Red' of family 'stack_cube'" in capsys.readouterr().err
    assert main([*args, "--task", "Bogus"]) == 2
    assert "unknown task 'Bogus'" in capsys.readouterr().err
    assert not (tmp_path / "ckpt").exists()
    with EpisodeStore.open(store_dir) as store:
        assert store.n_episodes == 1 and store.task == "PickCube-Goal"


def test_train_then_rollout_then_fine_tune_init(capsys, tmp_path):
    store_dir, ckpt = tmp_path / "store", tmp_path / "ckpt"
    assert main(["demos", "--task", "PickCube-Goal", "--episodes", "3", "--out", str(store_dir)]) == 0
    assert (
        main(
            [
                "train",
                "--store",
                str(store_dir),
                "--task",
                "PickCube-Goal",
                "--out",
                str(ckpt),
                "--steps",
                "5",
                "--batch-size",
                "16",
            ]
        )
        == 0
    )
    assert "trained 5 steps" in capsys.readouterr().out
    meta = json.loads((ckpt / "meta.json").read_text())
    assert meta["version"] == 0 and meta["extra"]["ratio"] == [1, 0]
    assert (
        main(["rollout", "--ckpt", str(ckpt), "--task", "PickCube-Goal", "--condition", "id", "--episodes", "1"]) == 0
    )
    assert "PickCube-Goal (id): " in capsys.readouterr().out
    rollouts = ["rollouts", "--ckpt", str(ckpt), "--task", "PickCube-Goal", "--episodes", "1", "--samples", "2"]
    assert main([*rollouts, "--out", str(tmp_path / "set")]) == 0
    out = capsys.readouterr().out
    assert "PickCube-Goal (ood): " in out and "2 rollouts, " in out
    assert main([*rollouts, "--out", str(tmp_path / "set")]) == 2  # written once
    assert "already exists" in capsys.readouterr().err
    assert main([*rollouts[:-1], "1", "--out", str(tmp_path / "other")]) == 2
    assert "--samples=1 must be 0 or >= 2" in capsys.readouterr().err
    detect = ["detect", "--rollouts", str(tmp_path / "set"), "--store", str(store_dir), "--ckpt", str(ckpt)]
    assert main([*detect, "--out", str(tmp_path / "det"), "--monitors", "nope"]) == 2
    assert "--monitors ['nope']: unknown" in capsys.readouterr().err
    tuned = tmp_path / "tuned"
    assert (
        main(
            [
                "train",
                "--store",
                str(store_dir),
                "--task",
                "PickCube-Goal",
                "--out",
                str(tuned),
                "--steps",
                "2",
                "--batch-size",
                "8",
                "--init",
                str(ckpt),
            ]
        )
        == 0
    )
    assert json.loads((tuned / "meta.json").read_text())["version"] == 1
    # a checkpoint for other observations is refused with both shapes named
    assert main(["rollout", "--ckpt", str(ckpt), "--task", "StackCube-Red", "--episodes", "1"]) == 2
    assert "obs_dim" in capsys.readouterr().err


@pytest.mark.slow  # two full-horizon episodes rendered at every step: 130 s on a loaded machine
def test_rollout_and_rollouts_run_a_camera_checkpoint_on_a_camera_env(capsys, tmp_path):
    import numpy as np

    from tdagger_dist.policy.checkpoint import save_checkpoint
    from tdagger_dist.policy.config import PolicyConfig, make_policy
    from tdagger_dist.policy.normalize import Normalizer
    from tdagger_dist.sim.factory import camera_kwargs, task_dims

    dims = task_dims("PickCube-Goal", **camera_kwargs(16))  # a camera env's obs_dim, not the state env's
    assert dims["obs_dim"] != task_dims("PickCube-Goal")["obs_dim"]
    config = PolicyConfig(obs_dim=dims["obs_dim"], act_dim=dims["act_dim"], image_size=16, image_patch=8)
    rng = np.random.default_rng(0)
    normalizer = Normalizer().fit(rng.normal(size=(50, dims["obs_dim"])), rng.uniform(-0.5, 0.5, size=(50, 7)))
    ckpt = save_checkpoint(tmp_path / "cam", make_policy("vla_flow", config), config, normalizer, version=0)
    assert main(["rollout", "--ckpt", str(ckpt), "--task", "PickCube-Goal", "--episodes", "1"]) == 0
    assert "PickCube-Goal (id): " in capsys.readouterr().out
    rollouts = ["rollouts", "--ckpt", str(ckpt), "--task", "PickCube-Goal", "--episodes", "1", "--condition", "id"]
    assert main([*rollouts, "--out", str(tmp_path / "set")]) == 0
    assert "1 rollouts, " in capsys.readouterr().out


def test_campaign_config_errors_exit_2_before_anything_runs(capsys, tmp_path):
    run = tmp_path / "run"
    assert main(["campaign", "--set", "resources.backend=local", "--address", "ray://x:1", "--run-dir", str(run)]) == 2
    assert "--address='ray://x:1' needs resources.backend=ray" in capsys.readouterr().err
    assert main(["campaign", "--set", "acquisition.rule=oracle", "--run-dir", str(run)]) == 2
    assert "acquisition.rule='oracle' is not registered" in capsys.readouterr().err
    assert not run.exists()  # nothing written


def _write(path, data: bytes):
    path.write_bytes(data)
    return str(path)


def test_user_mistakes_are_one_message_and_exit_2_before_anything_is_written(capsys, tmp_path, monkeypatch):
    """Each case of the reliability issue's "found" list that used to end in a traceback or start Ray first."""
    monkeypatch.chdir(tmp_path)
    afile = _write(tmp_path / "afile", b"x")
    cases = [
        (["campaign", "--config", _write(tmp_path / "bad.yaml", b"rounds: [1\n")],
         "config '" + str(tmp_path / "bad.yaml") + "' is not valid YAML at line 2, column 1"),
        (["campaign", "--config", _write(tmp_path / "tab.yaml", b"rounds:\n\t- 1\n")],
         "(YAML indents with spaces, not tabs)"),
        (["campaign", "--config", _write(tmp_path / "latin.yaml", b"name: caf\xe9\n")],
         "is not UTF-8 text (byte 9): save it as UTF-8"),
        (["campaign", "--set", "rounds=[1"], "--set 'rounds=[1' is not valid YAML at line 1, column 3"),
        (["campaign", "--set", "gate.rank=999"], "gate.rank=999 must be < policy.d_model=128"),
        (["campaign", "--set", "rounds=x", "--set", "bogus=1"], "rounds: Input should be a valid integer"),
        (["campaign", "--run-dir", afile], "is a file, not a directory"),
        (["bench", "--run-dir", afile], "is a file, not a directory"),
        (["bench", "--shard", "2/2", "--archive", str(tmp_path / "arch"), "--run-dir", str(tmp_path / "r")],
         "shard 2/2: want K/N with N >= 1 and 0 <= K < N"),
        (["bench", "--shard", "0/2", "--run-dir", str(tmp_path / "r")], "shards meet in one archive (--archive DIR)"),
        (["demos", "--task", "PickCube-Goal", "--episodes", "1", "--out", afile], "exists and is not an episode store"),
        (["train", "--store", str(tmp_path / "none"), "--task", "PickCube-Goal", "--out", afile],
         "--out='" + afile + "' is a file; a checkpoint is a directory"),
        (["rollout", "--ckpt", str(tmp_path / "none"), "--task", "PickCube-Goal", "--episodes", "1"],
         "no checkpoint in"),
    ]  # fmt: skip
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (argv, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "bad.yaml", "latin.yaml", "tab.yaml"]


def test_a_ray_address_that_does_not_answer_is_refused_at_once(capsys, tmp_path, monkeypatch):
    import time

    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:1")  # nothing listens on port 1
    start = time.monotonic()
    assert main(["campaign", "--run-dir", str(tmp_path / "run")]) == 2
    assert time.monotonic() - start < 60
    assert "$RAY_ADDRESS='127.0.0.1:1' does not answer" in capsys.readouterr().err
    assert main(["campaign", "--address", "nohostport", "--run-dir", str(tmp_path / "run")]) == 2
    assert "--address='nohostport' must look like host:port" in capsys.readouterr().err


def test_help_says_what_the_tool_does(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    assert capsys.readouterr().out.split("\n\n")[1].startswith("Robot-gated DAgger with timing-aware expert takeover")


@pytest.mark.parametrize("command", ["campaign", "demos"])
def test_no_vulkan_device_is_one_message_that_says_how_to_install_one(tmp_path, command):
    """An ICD list naming no driver hides every Vulkan device from SAPIEN, as on a machine without one."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "VK_ICD_FILENAMES": str(tmp_path / "none.json"), "RAY_ADDRESS": "", "WANDB_MODE": "disabled"}
    args = {
        "campaign": ["campaign", "--config", "configs/tiny.yaml", "--run-dir", str(tmp_path / "run")],
        "demos": ["demos", "--task", "PickCube-Goal", "--episodes", "1", "--out", str(tmp_path / "store")],
    }
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, "-m", "tdagger_dist.cli", *args[command]], env=env, cwd=root,
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 1, done.stdout + done.stderr
    assert "Traceback" not in done.stderr and done.stderr.count("error:") == 1, done.stderr
    assert "needs a Vulkan device" in done.stderr and "mesa-vulkan-drivers" in done.stderr, done.stderr
    assert not (tmp_path / "store").exists()  # nothing written


def test_teleop_without_a_running_page_says_what_to_start(capsys, tmp_path):
    assert main(["teleop", "--run-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no teleop.json" in err and "experts.kind=human or mixed" in err


def test_teleop_of_a_local_campaign_points_to_its_own_page(capsys, tmp_path):
    from tdagger_dist.storage.run_dir import RunDir

    RunDir(tmp_path).write_teleop({"url": "http://127.0.0.1:1234/?token=t", "backend": "local"})
    assert main(["teleop", "--run-dir", str(tmp_path)]) == 0
    assert "serves its own page: http://127.0.0.1:1234/?token=t" in capsys.readouterr().out


def test_an_expert_pool_needs_fewer_experts_than_robots(capsys, tmp_path):
    argv = ["campaign", "--run-dir", str(tmp_path / "r"), "--set", "experts.kind=oracle", "--set", "experts.count=2"]
    assert main(argv) == 2
    assert "experts.count=2 must be < resources.collectors=2" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
