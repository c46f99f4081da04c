"""config/robust.yaml defends against the false loop closures of the bundled simulated bag."""

import json
from pathlib import Path

import pytest

from posegraph_ros.backend.config import Config
from posegraph_ros.offline.replay import main as replay_main

REPO = Path(__file__).resolve().parent.parent
BAG = REPO / "bags" / "simulated"
PRESET = REPO / "config" / "robust.yaml"


def _ate(tmp_path: Path, params: Path, name: str) -> tuple[float, float]:
    out = tmp_path / name
    argv = [str(BAG), "--params", str(params), "--out", str(out), "--gt-topic", "/ground_truth"]
    assert replay_main([*argv, "--no-output-bag", "--no-plot", "--progress", "off"]) == 0
    metrics = json.loads((out / "report.json").read_text())["metrics"]
    return metrics["optimized"]["ate"]["rmse"], metrics["odometry"]["ate"]["rmse"]


def test_preset_only_overrides_the_robustness_parameters():
    preset, defaults = Config.from_yaml(PRESET), Config()
    changed = {k for k, v in preset.to_dict().items() if defaults.to_dict()[k] != v}
    assert changed == {"robust_kernel", "robust_scale", "loop_chi2_gate"}


@pytest.mark.skipif(not BAG.is_dir(), reason="bundled simulated bag missing")
def test_robust_preset_rejects_the_false_closures_that_ruin_the_default(tmp_path):
    robust_ate, odom_ate = _ate(tmp_path, PRESET, "robust")
    default_ate, _ = _ate(tmp_path, REPO / "config" / "posegraph.yaml", "default")
    # 10 % false closures: without a defence the map is worse than odometry alone;
    # the preset must beat odometry by a wide margin (measured: 0.097 m vs 1.254 m).
    assert default_ate > odom_ate
    assert robust_ate < 0.2 * odom_ate
