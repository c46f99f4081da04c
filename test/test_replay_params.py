"""``posegraph-replay --params A --params B``: files applied in order, as ``--params-file``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from conftest import REPO_ROOT

from posegraph_ros.backend.config import Config, ConfigError
from posegraph_ros.offline import replay

BAGS = REPO_ROOT / "bags"
ROBUST = REPO_ROOT / "config" / "robust.yaml"


def write_params(path: Path, values: dict) -> Path:
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": values}}))
    return path


def test_later_file_overrides_only_the_names_it_sets(tmp_path):
    base = write_params(
        tmp_path / "base.yaml", {"min_translation_m": 0.7, "robust_kernel": "huber"}
    )
    config = Config.from_yaml_files([base, ROBUST])
    assert config.min_translation_m == 0.7  # kept from base.yaml (was dropped before)
    robust = Config.from_yaml(ROBUST)
    assert config.robust_kernel == robust.robust_kernel != "huber"
    assert config.loop_chi2_gate == robust.loop_chi2_gate
    # The other order: base.yaml wins where both set a name.
    assert Config.from_yaml_files([ROBUST, base]).robust_kernel == "huber"


def test_an_invalid_value_names_its_file(tmp_path):
    good = write_params(tmp_path / "good.yaml", {"min_translation_m": 0.7})
    bad = write_params(tmp_path / "bad.yaml", {"min_translation_m": -1.0})
    with pytest.raises(ConfigError, match=r"bad\.yaml"):
        Config.from_yaml_files([good, bad])


@pytest.mark.skipif(not (BAGS / "intel").is_dir(), reason="bags/intel not present")
def test_replay_applies_every_params_file_in_order(tmp_path):
    base = write_params(tmp_path / "base.yaml", {"min_translation_m": 0.7})
    out = tmp_path / "out"
    argv = [str(BAGS / "intel"), "--out", str(out), "--progress", "off", "--duration", "2"]
    argv += ["--params", str(base), "--params", str(ROBUST), "--no-output-bag", "--no-plot"]
    argv += ["-p", "robust_scale:=3.0"]
    assert replay.main(argv) == 0
    report = json.loads((out / "report.json").read_text())
    params = report["parameters"]
    assert params["min_translation_m"] == 0.7
    assert params["robust_kernel"] == Config.from_yaml(ROBUST).robust_kernel
    assert params["robust_scale"] == 3.0  # -p comes after every file
    assert report["params_file"] == f"{base}, {ROBUST}"
