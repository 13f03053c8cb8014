"""The configuration's one declaration: docs tables, --print, defaults and ranges derive from it."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from gateway_helpers import gateway_argv, subprocess_env

from gateway.config import (
    KEYS,
    KNOWN_PREDICTORS,
    KNOWN_SOLVERS,
    SECTIONS,
    GatewayConfig,
    config_from_dict,
    default_config,
    default_config_text,
    render_docs,
    render_table,
)
from gateway.errors import ConfigError
from solver import registry

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs" / "config.md"
_PLAIN = [s for s in SECTIONS if s.cls is not None]


def test_docs_tables_are_the_declaration() -> None:
    text = DOCS.read_text(encoding="utf-8")
    assert render_docs(text) == text, (
        "docs/config.md is stale: run python -m gateway.config --write-docs docs/config.md")
    for section in SECTIONS:
        assert render_table(section) in text, section.name


def test_every_declared_key_has_a_row_with_its_range() -> None:
    text = DOCS.read_text(encoding="utf-8")
    for key in KEYS.values():
        row = next((line for line in text.splitlines() if line.startswith(f"| `{key.name}` |")
                    and key.doc.replace("|", "\\|") in line), None)
        assert row is not None, key.dotted
        assert key.doc, key.dotted
        if key.kind in ("integer", "number"):
            assert key.lo is not None and key.hi is not None, f"{key.dotted}: no range"
            assert ".." in row.split("|")[2], row


def test_check_docs_fails_on_a_stale_table(tmp_path: Path) -> None:
    ok = subprocess.run([sys.executable, "-m", "gateway.config", "--check-docs", str(DOCS)],
                        capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    stale = tmp_path / "config.md"
    stale.write_text(DOCS.read_text(encoding="utf-8").replace(
        "| `baudrate` | integer, 50..20,000,000 baud | `921600` |",
        "| `baudrate` | integer, 50..20,000,000 baud | `115200` |"), encoding="utf-8")
    r = subprocess.run([sys.executable, "-m", "gateway.config", "--check-docs", str(stale)],
                       capture_output=True, text=True)
    assert r.returncode == 1 and "stale" in r.stderr, r.stderr
    w = subprocess.run([sys.executable, "-m", "gateway.config", "--write-docs", str(stale)],
                       capture_output=True, text=True)
    assert w.returncode == 0, w.stderr
    assert stale.read_text(encoding="utf-8") == DOCS.read_text(encoding="utf-8")


def test_docs_without_a_section_table_are_refused() -> None:
    text = DOCS.read_text(encoding="utf-8")
    start = text.index("<!-- keys of [record]")
    marker = "<!-- end of generated keys -->"
    end = text.index(marker, start) + len(marker)
    with pytest.raises(ConfigError, match=r"no generated key table for \[record\]"):
        render_docs(text[:start] + text[end:])
    with pytest.raises(ConfigError, match=r"\[nowhere\], which is not a section"):
        render_docs(text + text[start:end].replace("[record]", "[nowhere]"))


def test_to_dict_has_exactly_the_declared_keys() -> None:
    d = default_config().to_dict()
    assert list(d) == ["source", "gateway", "body", "serial", "solver", "predictor", "tracker",
                       "zenoh", "record"]
    for s in _PLAIN:
        assert list(d[s.name]) == [k.name for k in s.keys], s.name


def test_check_config_print_is_to_dict(tmp_path: Path) -> None:
    f = tmp_path / "gw.toml"
    f.write_text('[zenoh]\nlisten = "tcp/127.0.0.1:7450"\n'
                 '[solver]\noptions = { robust = "huber" }\n')
    r = subprocess.run(gateway_argv("check-config", str(f), "--print"), env=subprocess_env(),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    printed = json.loads(r.stdout)
    from gateway.config import load_config

    assert printed == load_config(f).to_dict()
    assert printed["zenoh"]["listen"] == ["tcp/127.0.0.1:7450"]
    assert printed["solver"]["options"] == {"robust": "huber"}
    for s in _PLAIN:
        assert list(printed[s.name]) == [k.name for k in s.keys]


def test_the_shipped_file_sets_the_declared_defaults() -> None:
    # default.toml is hand-written (comments); its values must be the declaration's.
    shipped = default_config().to_dict()
    declared = GatewayConfig(body=default_config().body).to_dict()
    for s in _PLAIN:
        assert shipped[s.name] == declared[s.name], s.name
    for s in _PLAIN:
        for k in s.keys:
            assert shipped[s.name][k.name] == json.loads(json.dumps(
                list(k.default) if isinstance(k.default, tuple) else k.default)), k.dotted


def test_the_shipped_file_mentions_every_plain_key() -> None:
    text = default_config_text()
    for s in _PLAIN:
        for k in s.keys:
            assert f"{k.name} =" in text, f"{k.dotted} missing from default.toml"


def _numeric_keys() -> list[str]:
    return [k.dotted for k in KEYS.values()
            if k.kind in ("integer", "number") and k.parse is not None]


@pytest.mark.parametrize("dotted", _numeric_keys())
def test_every_numeric_key_enforces_its_declared_range(dotted: str) -> None:
    key = KEYS[dotted]
    assert key.lo is not None and key.hi is not None
    step = 1 if key.kind == "integer" else max(abs(key.hi) * 1e-6, 1e-9)
    attr = str(key.attr)
    for inside in (key.lo, key.hi):
        value = int(inside) if key.kind == "integer" else float(inside)
        data = _with(key.section, key.name, value)
        # The two deadline bounds are also ordered: keep the other one out of the way.
        if dotted == "solver.deadline_min_s":
            data["solver"]["deadline_max_s"] = 10.0
        if dotted == "solver.deadline_max_s":
            data["solver"]["deadline_min_s"] = 0.0
        cfg = config_from_dict(data)
        got = getattr(cfg if key.section == "gateway" else getattr(cfg, key.section), attr)
        assert got == value
    for outside in (key.lo - step, key.hi + step):
        with pytest.raises(ConfigError, match=rf"^cfg\.toml: {dotted}: .* outside "):
            config_from_dict(_with(key.section, key.name, outside), where="cfg.toml")
    with pytest.raises(ConfigError, match=rf"^cfg\.toml: {dotted}: 'x' must be "):
        config_from_dict(_with(key.section, key.name, "x"), where="cfg.toml")


def _with(section: str, name: str, value: object) -> dict:
    data = tomllib.loads(default_config_text())
    data.setdefault(section, {})[name] = value
    return data


def test_known_names_are_the_registries() -> None:
    assert registry.SOLVER_REGISTRY.names() == KNOWN_SOLVERS
    assert registry.PREDICTOR_REGISTRY.names() == KNOWN_PREDICTORS
    assert KEYS["solver.name"].choices == KNOWN_SOLVERS
    assert KEYS["predictor.name"].choices == KNOWN_PREDICTORS
    assert KEYS["solver.name"].default == registry.DEFAULT_SOLVER
    assert KEYS["predictor.name"].default == registry.DEFAULT_PREDICTOR


@pytest.mark.parametrize("module", ["gateway.config", "solver.registry"])
def test_importing_the_names_imports_no_implementation(module: str) -> None:
    # The CLI imports the configuration (and so the registries) on every command.
    code = (f"import sys, {module}; print(sorted(m for m in ('numba', 'scipy', 'zenoh', "
            "'solver.production', 'solver.predict', 'solver.paper', 'solver.ml', 'argparse') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"
