"""Configuration loading: the shipped default, overrides, and errors that name the key."""

from __future__ import annotations

import subprocess
import tomllib
from pathlib import Path

import pytest
from gateway_helpers import gateway_argv, subprocess_env

from gateway.config import (
    config_from_dict,
    default_config,
    default_config_text,
    load_config,
    with_overrides,
)
from gateway.errors import ConfigError


def _default_data() -> dict:
    return tomllib.loads(default_config_text())


def test_default_config_is_the_paper_arm() -> None:
    cfg = default_config()
    assert cfg.body.name == "paper_arm"
    assert cfg.body.agent_names == ("elbow", "wrist")
    assert cfg.zenoh.mode is None  # the defaults apply: peer, tcp/127.0.0.1:7447
    assert cfg.zenoh.listen is None
    assert cfg.zenoh.multicast_scouting is False
    assert cfg.record.dir is None
    d = cfg.to_dict()
    assert d["body"]["name"] == "paper_arm"
    assert d["serial"]["baudrate"] == 921600


@pytest.mark.parametrize(
    ("patch", "key"),
    [
        ({"serial": {"baudrate": "fast"}}, "serial.baudrate"),
        ({"serial": {"baudrate": 0}}, "serial.baudrate"),
        ({"serial": {"parity": "N"}}, "serial.parity"),
        ({"gateway": {"id": "a/b"}}, "gateway.id"),
        ({"solver": {"name": "magic"}}, "solver.name"),
        ({"solver": {"deadline_fraction": -1.0}}, "solver.deadline_fraction"),
        ({"solver": {"deadline_min_s": 1.0, "deadline_max_s": 0.1}}, "solver.deadline_min_s"),
        ({"predictor": {"name": "oracle"}}, "predictor.name"),
        ({"zenoh": {"mode": "broker"}}, "zenoh.mode"),
        ({"zenoh": {"listen": ["127.0.0.1:7447"]}}, "zenoh.listen[0]"),
        ({"antenna_delays": {"rx_ticks": [0.0, 1.0]}}, "antenna_delays.rx_ticks"),
        ({"antenna_delays": {"tx_ticks": {"knee": 3.0}}}, "antenna_delays.tx_ticks.knee"),
        ({"clock_groups": {"ankle": "x"}}, "clock_groups.ankle"),
        ({"body": {"builtin": "paper_arm", "clock_case": "sometimes"}}, "body.clock_case"),
        ({"body": {"builtin": "octopus"}}, "body"),
        ({"record": {"max_file_bytes": 10}}, "record.max_file_bytes"),
        ({"gateway": {"handoff_min_wait_s": -0.1}}, "gateway.handoff_min_wait_s"),
        ({"gateway": {"handoff_catch_up_s": -0.1}}, "gateway.handoff_catch_up_s"),
        ({"tracker": {"enabled": "yes"}}, "tracker.enabled"),
        ({"predictor": {"publish_smoothed": True}}, "predictor.publish_smoothed"),
        ({"surprise": {}}, "surprise"),
    ],
)
def test_errors_name_the_key(patch: dict, key: str) -> None:
    data = _default_data()
    for section, values in patch.items():
        if section == "body":
            data["body"] = values
        else:
            data.setdefault(section, {}).update(values)
    with pytest.raises(ConfigError) as err:
        config_from_dict(data, where="cfg.toml")
    assert str(err.value).startswith(f"cfg.toml: {key}"), str(err.value)


def test_body_needs_exactly_one_source() -> None:
    data = _default_data()
    data["body"] = {"builtin": "paper_arm", "file": "x.toml"}
    with pytest.raises(ConfigError, match="body: give exactly one"):
        config_from_dict(data)


def test_body_defaults_to_the_paper_arm() -> None:
    cfg = config_from_dict({"body": {"clock_case": "group"}})
    assert cfg.body.name == "paper_arm"
    assert cfg.body.clock_case == "group"


def test_inline_body_errors_name_the_body_key() -> None:
    data = _default_data()
    data["body"] = {
        "name": "b",
        "anchors": [{"name": "A", "position_m": [0, 0, 0]}],
        "joints": [{"name": "J", "position_m": [0, 0, 0]}],
        "agents": [{"name": "x", "radio_id": 1, "length_m": 0.3, "parent": "nowhere"}],
    }
    with pytest.raises(ConfigError, match=r"body\.agents\[0\]\.parent"):
        config_from_dict(data)


def test_clock_case_groups_and_delays_apply() -> None:
    data = _default_data()
    data["body"] = {"builtin": "paper_arm", "clock_case": "synchronous"}
    data["clock_groups"] = {"wrist": "arm"}
    data["antenna_delays"] = {"rx_ticks": [1.0, 2.0, 3.0, 4.0], "tx_ticks": {"elbow": 5.5}}
    cfg = config_from_dict(data)
    assert [a.clock_group for a in cfg.body.agents] == ["anchors", "arm"]
    assert [a.rx_delay_ticks for a in cfg.body.anchors] == [1.0, 2.0, 3.0, 4.0]
    assert cfg.body.agents[0].tx_delay_ticks == 5.5


def test_load_file_resolves_relative_paths(tmp_path: Path) -> None:
    body = tmp_path / "bodies" / "arm.toml"
    body.parent.mkdir()
    from importlib import resources

    body.write_text(resources.files("solver").joinpath("bodies", "paper_arm.toml")
                    .read_text("utf-8"))
    cfg_file = tmp_path / "gw.toml"
    cfg_file.write_text(
        '[gateway]\nid = "left"\n[body]\nfile = "bodies/arm.toml"\n'
        '[record]\ndir = "rec"\n[zenoh]\nconfig_file = "z.json5"\n'
    )
    cfg = load_config(cfg_file)
    assert cfg.gateway_id == "left"
    assert cfg.record.dir == str(tmp_path / "rec")
    assert cfg.zenoh.config_file == str(tmp_path / "z.json5")
    assert cfg.zenoh.mode is None and cfg.zenoh.listen is None


def test_load_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[serial\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_overrides() -> None:
    cfg = with_overrides(default_config(), port="/dev/ttyUSB3", gateway_id="right",
                         mode="client", listen=[], connect=["tcp/127.0.0.1:7448"])
    assert cfg.serial.port == "/dev/ttyUSB3"
    assert cfg.gateway_id == "right"
    assert cfg.zenoh.mode == "client"
    assert cfg.zenoh.listen == ()
    assert cfg.zenoh.connect == ("tcp/127.0.0.1:7448",)
    with pytest.raises(ConfigError, match="--connect"):
        with_overrides(cfg, connect=["7448"])
    with pytest.raises(ConfigError, match="--id"):
        with_overrides(cfg, gateway_id="a b")


def test_max_iterations_is_set_in_solver_only(tmp_path: Path) -> None:
    data = _default_data()
    data["solver"]["options"] = {"max_iterations": 5}
    with pytest.raises(ConfigError) as err:
        config_from_dict(data, where="cfg.toml")
    assert str(err.value) == ("cfg.toml: solver.options.max_iterations: not a solver option "
                              "here; set solver.max_iterations (the one place for it)")
    f = tmp_path / "gw.toml"
    f.write_text("[solver]\nmax_iterations = 7\noptions = { max_iterations = 5 }\n")
    with pytest.raises(ConfigError, match=rf"^{f}: solver\.options\.max_iterations: .*"
                                          r"set solver\.max_iterations"):
        load_config(f)
    f.write_text("[solver]\nmax_iterations = 7\n")
    assert load_config(f).solver.max_iterations == 7


def test_solver_options_refuse_every_solver_key_and_pass_the_others() -> None:
    data = _default_data()
    data["solver"]["options"] = {"deadline_fraction": 0.3}
    with pytest.raises(ConfigError, match=r"^config: solver\.options\.deadline_fraction: .*"
                                          r"set solver\.deadline_fraction"):
        config_from_dict(data)
    data["solver"]["options"] = {"robust": "huber"}
    assert dict(config_from_dict(data).solver.options) == {"robust": "huber"}


def test_the_first_error_is_that_of_the_first_section_in_file_order() -> None:
    # Sections are validated in the order of the shipped file, [gateway] first.
    data = _default_data()
    data["serial"]["baudrate"] = 0
    data["gateway"]["stats_window"] = 1
    with pytest.raises(ConfigError, match=r"^config: gateway\.stats_window: 1 outside"):
        config_from_dict(data)
    # ... but unknown keys anywhere come before any value.
    data["record"]["path"] = "x"
    with pytest.raises(ConfigError, match=r"^config: record\.path: unknown key"):
        config_from_dict(data)


def test_check_config_refuses_max_iterations_in_options(tmp_path: Path) -> None:
    f = tmp_path / "gw.toml"
    f.write_text("[solver]\noptions = { max_iterations = 5 }\n")
    r = subprocess.run(gateway_argv("check-config", str(f)), env=subprocess_env(),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert f"{f}: solver.options.max_iterations: not a solver option here" in r.stderr
