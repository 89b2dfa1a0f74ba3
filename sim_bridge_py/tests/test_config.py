"""The typed task configuration: defaults, strict parsing of the YAML files, the shipped files; and the
pytest configuration this suite runs under."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from sim_bridge_py.cli import main
from sim_bridge_py.config import (
    TASK_DEFAULTS,
    TASK_NAMES,
    ConfigError,
    PushTEnvConfig,
    RobosuiteEnvConfig,
    RosNames,
    apply_config,
    default_config,
    load_config,
)
from sim_bridge_py.transport.base import QosSpec

REPO = Path(__file__).resolve().parents[2]
SIM_CONFIGS = sorted((REPO / "config" / "sim").glob("*.yaml"))


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "task.yaml"
    path.write_text(text)
    return path


def test_defaults_are_applied(tmp_path: Path):
    # an empty file is the built-in defaults
    cfg = load_config("pusht", _write(tmp_path, ""))
    assert cfg == default_config("pusht")
    assert cfg.max_steps == 300 and cfg.env == PushTEnvConfig(render_size=96, camera="top")
    assert cfg.qos.publish == QosSpec(reliable=True, depth=5)
    assert cfg.qos.action_chunk == QosSpec(reliable=False, depth=10)
    assert (cfg.eval.n_episodes, cfg.eval.start_seed, cfg.collect.start_seed) == (50, 100000, 0)
    assert cfg.reset_timeout_s == 2.0
    lift = load_config("lift", _write(tmp_path, "task: lift\n"))
    assert lift.env == RobosuiteEnvConfig(cameras=("agentview", "robot0_eye_in_hand"), image_size=84)
    assert lift.max_steps == 400 and load_config("transport", _write(tmp_path, "")).max_steps == 700


def test_a_file_overrides_single_keys_of_a_section(tmp_path: Path):
    cfg = load_config("lift", _write(tmp_path, "max_steps: 12\nqos:\n  publish: {depth: 3}\nenv: {image_size: 64}\n"
                                               "reset_timeout_s: 1\n"))
    assert cfg.max_steps == 12
    assert cfg.qos.publish == QosSpec(reliable=True, depth=3)  # reliable kept from the defaults
    assert cfg.qos.action_chunk == default_config("lift").qos.action_chunk
    assert cfg.env == RobosuiteEnvConfig(cameras=("agentview", "robot0_eye_in_hand"), image_size=64)
    assert cfg.reset_timeout_s == 1.0 and isinstance(cfg.reset_timeout_s, float)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("max_step: 10\n", "'max_step'"),
        ("qos:\n  publish: {reliable: true, dept: 5}\n", "'qos.publish.dept'"),
        ("env: {image_size: 64}\n", "'env.image_size'"),  # a robosuite key for PushT
        ("control_rate_hz: 10\n", "'control_rate_hz'"),  # the simulator's, not a setting
        ("topics: {images: x}\n", "'topics.images'"),
        ("names: {namespace: /x}\n", "'names'"),  # the CLI's, not the file's
    ],
)
def test_unknown_keys_are_refused_naming_the_key_and_the_file(tmp_path: Path, text: str, key: str):
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_config("pusht", path)
    assert f"unknown key {key}" in str(e.value) and str(path) in str(e.value)


@pytest.mark.parametrize(
    ("task", "text", "key", "expected"),
    [
        ("pusht", "max_steps: 10.5\n", "max_steps", "an integer"),
        ("pusht", "max_steps: true\n", "max_steps", "an integer"),
        ("pusht", "max_steps: '300'\n", "max_steps", "an integer"),
        ("pusht", "reset_timeout_s: fast\n", "reset_timeout_s", "a number"),
        ("pusht", "qos: {action_chunk: {reliable: 1}}\n", "qos.action_chunk.reliable", "true or false"),
        ("pusht", "env: {camera: 3}\n", "env.camera", "a string"),
        ("lift", "env: {cameras: agentview}\n", "env.cameras", "a list of strings"),
        ("lift", "env: {cameras: [agentview, 2]}\n", "env.cameras", "a list of strings"),
        ("pusht", "topics: {cameras: {top: [a]}}\n", "topics.cameras", "a mapping of strings to strings"),
        ("pusht", "qos: [1, 2]\n", "qos", "a mapping"),
        ("pusht", "eval:\n", "eval", "a mapping"),
    ],
)
def test_wrong_types_are_refused_naming_the_key(tmp_path: Path, task: str, text: str, key: str, expected: str):
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError, match=f"{path}: {key} must be {expected}"):
        load_config(task, path)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("max_steps: 0\n", "max_steps must be positive"),
        ("qos: {publish: {depth: 0}}\n", "qos.publish: depth must be at least 1"),
        ("env: {render_size: -1}\n", "env: render_size must be positive"),
        ("topics: {image: '{cam}/image_raw'}\n", "topics: image '{cam}/image_raw' is not a template"),
        ("task: lift\n", "is for task 'lift', not 'pusht'"),
        ("- a\n- b\n", "must be a mapping"),
        ("max_steps: [\n", "not valid YAML"),
    ],
)
def test_bad_values_are_refused_naming_the_file(tmp_path: Path, text: str, message: str):
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError, match=str(path)) as e:
        load_config("pusht", path)
    assert message in str(e.value)


def test_a_missing_file_is_a_config_error(tmp_path: Path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config("pusht", tmp_path / "nope.yaml")


def test_overrides_are_checked_like_files():
    assert load_config("pusht", overrides={"env": {"render_size": 64}}).env.render_size == 64
    with pytest.raises(ConfigError, match="overrides: unknown key 'env.size'"):
        load_config("pusht", overrides={"env": {"size": 64}})


def test_the_configuration_is_frozen():
    cfg = load_config("pusht")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.max_steps = 3
    with pytest.raises(TypeError):
        cfg.topics.cameras["top"] = "/x"


def test_topic_names_resolve_under_namespace_and_node():
    cfg = load_config("lift", overrides={"topics": {"cameras": {"agentview": "front/rgb"}}},
                      names=RosNames(namespace="/robot1", node_name="policy"))
    t = cfg.ros_topics
    assert (t.state, t.action_chunk, t.reset_service, t.clock) == (
        "/robot1/joint_states", "/robot1/policy/action_chunk", "/robot1/policy/reset", "/clock")
    assert cfg.image_topic("robot0_eye_in_hand") == "/robot1/robot0_eye_in_hand/image_raw"
    assert cfg.image_topic("agentview") == "/robot1/front/rgb"
    plain = load_config("pusht").ros_topics
    assert (plain.state, plain.action_chunk, plain.reset_service) == (
        "/joint_states", "/mtdp_node/action_chunk", "/mtdp_node/reset")


def test_unknown_task():
    with pytest.raises(ConfigError, match="unknown task"):
        load_config("stack")
    assert list(TASK_DEFAULTS) == TASK_NAMES


@pytest.mark.parametrize("path", SIM_CONFIGS, ids=lambda p: p.name)
def test_every_shipped_sim_config_loads(path: Path):
    task = yaml.safe_load(path.read_text())["task"]
    cfg = load_config(task, path)
    assert cfg.task == task
    # the shipped files hold no value that repeats a default: each key changes something
    data = {k: v for k, v in yaml.safe_load(path.read_text()).items() if k != "task"}
    defaults = default_config(task)
    for key, value in data.items():
        assert apply_config(defaults, {key: value}, str(path)) != defaults, f"{path.name}: {key} repeats a default"
    if path.stem in TASK_NAMES:
        assert load_config(task) == cfg  # read by default


def test_the_64_pixel_variants():
    assert load_config("pusht", REPO / "config/sim/pusht_64.yaml").env == PushTEnvConfig(render_size=64)
    lift64 = load_config("lift", REPO / "config/sim/lift_64.yaml")
    assert lift64.env == dataclasses.replace(default_config("lift").env, image_size=64)


def test_show_config_round_trips(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    for task, path in [("transport", None), ("lift", REPO / "config/sim/lift_64.yaml")]:
        args = ["show-config", "--task", task] + (["--config", str(path)] if path else [])
        assert main(args) == 0
        printed = _write(tmp_path, capsys.readouterr().out)
        assert load_config(task, printed) == load_config(task, path)


def test_the_cli_reports_a_bad_config_without_a_traceback(tmp_path: Path, caplog: pytest.LogCaptureFixture):
    path = _write(tmp_path, "eval: {n_episode: 3}\n")
    assert main(["expert-eval", "--task", "pusht", "--config", str(path)]) == 2
    assert "unknown key 'eval.n_episode'" in caplog.text


def test_the_repository_pytest_config_is_in_effect(pytestconfig: pytest.Config, tmp_path: Path):
    assert pytestconfig.inipath == REPO / "pytest.ini"
    assert any(m.startswith("robosuite:") for m in pytestconfig.getini("markers"))
    assert pytestconfig.getoption("strict_markers")
    # an unregistered marker is an error under it
    test = tmp_path / "test_marker.py"
    test.write_text("import pytest\n\n\n@pytest.mark.not_registered\ndef test_x():\n    pass\n")
    r = subprocess.run([sys.executable, "-m", "pytest", "-c", str(REPO / "pytest.ini"), "--rootdir", str(tmp_path),
                        "-p", "no:cacheprovider", str(test)], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode != 0 and "not_registered" in r.stdout + r.stderr, r.stdout + r.stderr
