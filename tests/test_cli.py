"""The `tdagger` command end to end (in-process, through `main`)."""

import json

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
