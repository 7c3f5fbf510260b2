import subprocess
import sys

import numpy as np
import pytest

from tdagger_dist.policy.instruction import embed_instruction, embed_instructions, tokenize

TEXT = "pick up the red cube and stack it on the green cube"
SCRIPT = (
    "from tdagger_dist.policy.instruction import embed_instruction; import sys; "
    f"sys.stdout.write(embed_instruction({TEXT!r}, 64).tobytes().hex())"
)


def test_deterministic_across_fresh_interpreters():
    # Different hash salts: a Python-`hash`-based embedding would differ between these two processes.
    outs = []
    for salt in ("1", "2"):
        run = subprocess.run(
            [sys.executable, "-c", SCRIPT],
            capture_output=True,
            text=True,
            check=True,
            timeout=120,
            env={"PYTHONHASHSEED": salt, "PATH": "/usr/bin:/bin"},
        )
        outs.append(run.stdout.strip())
    assert outs[0] == outs[1] == embed_instruction(TEXT, 64).tobytes().hex()


def test_unit_norm_float32_and_dim():
    e = embed_instruction(TEXT, 48)
    assert e.shape == (48,) and e.dtype == np.float32
    assert np.linalg.norm(e) == pytest.approx(1.0, abs=1e-6)


def test_different_strings_differ_and_word_order_matters():
    a = embed_instruction(TEXT)
    b = embed_instruction("pick up the green cube and stack it on the red cube")  # same words and bigrams
    c = embed_instruction("push the cube to the goal")
    assert not np.array_equal(a, b)
    assert float(a @ b) < 0.99
    assert float(a @ c) < float(a @ b)  # sharing more grams means closer


def test_case_and_punctuation_do_not_matter():
    assert tokenize("Pick up, the RED cube!") == ["pick", "up", "the", "red", "cube"]
    assert np.array_equal(embed_instruction("Pick up the red cube."), embed_instruction("pick up the red cube"))


def test_seed_changes_the_projection():
    assert not np.array_equal(embed_instruction(TEXT, seed=0), embed_instruction(TEXT, seed=1))


def test_errors_and_batch():
    with pytest.raises(ValueError, match="no word tokens"):
        embed_instruction("  ,. ")
    with pytest.raises(ValueError, match="dim=0"):
        embed_instruction(TEXT, 0)
    with pytest.raises(TypeError, match="must be a str"):
        embed_instruction(3)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="sequence of strings"):
        embed_instructions(TEXT)
    batch = embed_instructions([TEXT, "push the cube"], 16)
    assert batch.shape == (2, 16)
    assert np.array_equal(batch[0], embed_instruction(TEXT, 16))
