"""The bench YAML: shipped configs load, bad ones name the key and the fix."""

from pathlib import Path

import pytest
import yaml

from microdreamer.bench.cli import CONFIGS
from microdreamer.bench.config import BenchConfigError, bench_config, load_bench_config

SHIPPED = sorted(CONFIGS.glob("*.yaml"))


def test_configs_are_shipped():
    assert {p.stem for p in SHIPPED} >= {"example", "example_channels", "twin_maze"}


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_shipped_configs_validate(path):
    cfg = load_bench_config(path, twin=True)
    assert cfg.limits.n_pzt == 8
    assert cfg.env.frame_skip >= 1


def test_real_bench_needs_resource_and_port(tmp_path):
    data = yaml.safe_load((CONFIGS / "twin_maze.yaml").read_text())
    p = tmp_path / "b.yaml"
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(BenchConfigError, match=r"generators\[0\]\.resource.*--twin"):
        load_bench_config(p, twin=False)
    data["generators"][0]["resource"] = "USB0::0x0699::0x0346::C0::INSTR"
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(BenchConfigError, match=r"switch\.port.*list_ports"):
        load_bench_config(p, twin=False)


@pytest.mark.parametrize("patch, match", [
    ({"camera": {"roi": [0, 0, -5, 10]}}, r"camera\.roi"),
    ({"camera": {"fps": "fast"}}, r"camera\.fps"),
    ({"camera": {"resolution": 3}}, r"camera\.resolution"),
    ({"generators": [{"family": "rigol_dg1000"}]}, r"generators\[0\]\.family.*keysight_33500"),
    ({"generators": [{"channels": [3]}]}, r"generators\[0\]\.channels"),
    ({"switch": {"kind": "usb"}}, r"switch\.kind"),
    ({"switch": {"kind": "channels", "channel_map": {1: [0, 1]}}}, r"switch\.channel_map"),
    ({"limits": {"vpp": [0, 5]}}, r"env\.drive_vpp.*limits\.vpp"),
    ({"limits": {"volts": 3}}, r"limits\.volts"),
    ({"env": {"frame_skip": 0}}, r"env\.frame_skip"),
    ({"env": {"reset": "magic"}}, r"env\.reset.*planner"),
    ({"env": {"layout": "nowhere/chip.npz"}}, r"env\.layout.*not found.*microdreamer segment"),
    ({"env": {"drive_freq_hz": 5e6}}, r"env\.drive_freq_hz"),
    ({"safety": {"lost_frames": 0}}, r"safety\.lost_frames"),
    ({"bogus": {}}, r"unknown section"),
])
def test_bad_keys_are_named(patch, match):
    data = {"env": {"layout": "maze"}}
    for k, v in patch.items():
        data[k] = {**data.get(k, {}), **v} if isinstance(v, dict) and k in data else v
    with pytest.raises(BenchConfigError, match=match):
        bench_config(data, twin=True)


def test_channel_map_checks_duplicates():
    data = {"env": {"layout": "maze"},
            "generators": [{"family": "keysight_33500", "channels": [1, 2]}],
            "switch": {"kind": "channels",
                       "channel_map": {i: [0, 1 if i % 2 else 2] for i in range(1, 9)}}}
    with pytest.raises(BenchConfigError, match="mapped twice"):
        bench_config(data, twin=True)


def test_yaml_syntax_error_names_the_file(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text("camera: [1, 2\n")
    with pytest.raises(BenchConfigError, match="broken.yaml: not valid YAML"):
        load_bench_config(p)
    with pytest.raises(BenchConfigError, match="not found"):
        load_bench_config(tmp_path / "missing.yaml")


def test_overrides_and_relative_layout(tmp_path):
    from microdreamer.layouts import maze

    maze(cells=2).save(tmp_path / "chip.npz")
    p = tmp_path / "b.yaml"
    p.write_text(yaml.safe_dump({"env": {"layout": "chip.npz"}}))
    cfg = load_bench_config(p, twin=True, overrides={"env.max_steps": 25})
    assert cfg.env.max_steps == 25
    assert Path(cfg.env.layout) == tmp_path / "chip.npz"
