"""The ``tdagger campaign`` command line of the end-to-end tests: a fresh interpreter, a clean environment."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "configs" / "tiny.yaml"
CLI = "import sys\nfrom tdagger_dist.cli import main\nsys.exit(main(sys.argv[1:]))\n"


def campaign_cmd(run_dir: Path, overrides: list[str], config: Path = TINY) -> list[str]:
    """``tdagger campaign --config CONFIG --run-dir RUN_DIR --set ...`` in this interpreter."""
    cmd = [sys.executable, "-c", CLI, "campaign", "--config", str(config), "--run-dir", str(run_dir)]
    for o in overrides:
        cmd += ["--set", o]
    return cmd


def clean_env(home: Path) -> dict[str, str]:
    """An environment with nothing of the caller's: W&B off, no Ray cluster, offline hubs."""
    return {"WANDB_MODE": "disabled", "RAY_ADDRESS": "", "PATH": "/usr/bin:/bin", "HOME": str(home),
            "MS_SKIP_ASSET_DOWNLOAD_PROMPT": "1", "HF_HUB_OFFLINE": "1"}  # fmt: skip


def run_campaign(run_dir: Path, overrides: list[str], home: Path, timeout: float = 900) -> subprocess.CompletedProcess:
    """Run ``tdagger campaign`` to its end in :func:`clean_env`; the completed process (output captured)."""
    cmd = campaign_cmd(run_dir, overrides)
    return subprocess.run(cmd, cwd=ROOT, env=clean_env(home), capture_output=True, text=True, timeout=timeout)
