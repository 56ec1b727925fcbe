"""The run configuration demo.py writes: configs/sitl.toml with a scenario's tables over it.

`boxtrack check-config` must accept it for every built-in scenario and both command modes,
without a tuning warning (the scenarios hold none: SITL flies the defaults, as `sim` does), and
print back the scenario's target size and camera, so what SITL flies is what `sim` ran.
"""

from __future__ import annotations

import subprocess
import tomllib

import pytest

from e2e import CREEP, boxtrack_bin, demo

SCENARIOS = sorted(p.stem for p in demo.SCENARIOS.glob("*.toml")) + [CREEP]


@pytest.mark.parametrize("scenario", SCENARIOS)
@pytest.mark.parametrize("mode", ["velocity", "body-rate"])
def test_the_generated_config_is_valid_and_carries_the_scenario(scenario, mode, tmp_path):
    scn = demo.load_scenario(scenario)
    cfg = demo.run_config(scn, mode)
    text = demo.toml_dumps(cfg)
    assert tomllib.loads(text) == cfg  # the writer round-trips
    path = tmp_path / "run.toml"
    path.write_text(text)
    out = subprocess.run([boxtrack_bin(), "check-config", str(path)], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert "warning:" not in out.stderr, out.stderr  # no tuning key: the defaults fly
    effective = tomllib.loads(out.stdout[out.stdout.index("["):])
    assert effective["runtime"]["mode"] == mode
    for key, value in scn.get("estimator", {}).get("target", {}).items():
        assert effective["estimator"]["target"][key] == value, key
    if "camera" in scn:
        assert effective["camera"]["intrinsics"] == scn["camera"]
    assert effective["link"]["url"] == tomllib.loads(demo.SITL_CONFIG.read_text())["link"]["url"]
