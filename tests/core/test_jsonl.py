"""JSON-lines files: appends round-trip (numpy scalars included), a torn last line is dropped, corruption raises."""

import numpy as np
import pytest

from tdagger_dist.core.jsonl import append_jsonl, read_jsonl


def test_appends_round_trip_in_order_with_numpy_scalars(tmp_path):
    path = tmp_path / "log.jsonl"
    assert read_jsonl(path) == []  # absent: empty
    append_jsonl(path, {"seq": 0, "gamma": np.float32(1.5)})
    append_jsonl(path, {"seq": 1, "n": np.int64(3)}, fsync=False)
    assert read_jsonl(path) == [{"seq": 0, "gamma": 1.5}, {"seq": 1, "n": 3}]


def test_torn_last_line_is_dropped_and_an_earlier_bad_line_raises(tmp_path):
    path = tmp_path / "log.jsonl"
    append_jsonl(path, {"seq": 0})
    with path.open("a") as f:
        f.write('{"seq": 1, "ga')  # a kill mid-write
    assert read_jsonl(path) == [{"seq": 0}]
    with path.open("a") as f:
        f.write("\n[1, 2]\n")  # the torn line now has its newline: corruption, and a non-object line
    with pytest.raises(ValueError, match="line 2 is not valid JSON"):
        read_jsonl(path)
    path.write_text('{"a": 1}\n[1, 2]\n')
    with pytest.raises(ValueError, match="line 2 is a JSON list, not an object"):
        read_jsonl(path)
