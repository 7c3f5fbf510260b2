import importlib.util
import os

import pytest

os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ["WANDB_MODE"] = "disabled"


@pytest.fixture
def hide_lerobot(monkeypatch):
    """Make lerobot look uninstalled (``importlib.util.find_spec("lerobot")`` is None), installed or not."""
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "lerobot" else real(name, *a))
